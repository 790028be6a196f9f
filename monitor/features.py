"""Transition features: the column layout `s..., a..., s'..., r` and optional standardisation."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rlguard.monitor.errors import PartitionError

if TYPE_CHECKING:
    from rlguard.protocol.batch import TransitionBatch

FeatureKind = Literal["transition", "state"]


@dataclass(frozen=True)
class TransitionLayout:
    """Names the feature columns a partition was fitted on.

    `kind="transition"` is the paper's detector: columns
    `s_0..s_{n-1}, a_0..a_{m-1}, s'_0..s'_{n-1}[, r]` with m = `action_dim` (1 for a discrete
    action index, the components of a Box action otherwise).
    `kind="state"` is the state-only baseline of Section 6.2: the perceived state `s'` alone.
    """

    state_dim: int
    include_reward: bool = True
    kind: FeatureKind = "transition"
    action_dim: int = 1

    def __post_init__(self) -> None:
        if int(self.state_dim) < 1:
            msg = f"state_dim must be >= 1, got {self.state_dim}"
            raise PartitionError(msg)
        if int(self.action_dim) < 1:
            msg = f"action_dim must be >= 1, got {self.action_dim}"
            raise PartitionError(msg)
        if self.kind not in ("transition", "state"):
            msg = f"layout kind must be 'transition' or 'state', got {self.kind!r}"
            raise PartitionError(msg)

    @property
    def width(self) -> int:
        if self.kind == "state":
            return self.state_dim
        return 2 * self.state_dim + self.action_dim + (1 if self.include_reward else 0)

    def vectorize(
        self, s: ArrayLike, a: ArrayLike, s_next: ArrayLike, r: ArrayLike
    ) -> NDArray[np.float64]:
        """One transition (1-D `s`) -> a row; a batch (2-D `s`, shape (N, n)) -> (N, width).

        `a` is a scalar or `action_dim` components for one transition, (N,) or (N, action_dim)
        for a batch.
        """
        s_arr = np.asarray(s, dtype=np.float64)
        single = s_arr.ndim <= 1
        s2 = np.atleast_2d(s_arr)
        sn2 = np.atleast_2d(np.asarray(s_next, dtype=np.float64))
        n_rows = s2.shape[0]
        if s2.shape[1] != self.state_dim or sn2.shape != s2.shape:
            msg = (
                f"states of shape {s2.shape} and {sn2.shape} do not match the layout's "
                f"state_dim {self.state_dim}"
            )
            raise PartitionError(msg)
        if self.kind == "state":
            out = sn2.copy()
        else:
            a_arr = np.asarray(a, dtype=np.float64)
            if a_arr.size != n_rows * self.action_dim:
                msg = (f"actions of shape {a_arr.shape} do not match the layout's action_dim "
                       f"{self.action_dim} for {n_rows} transition(s)")
                raise PartitionError(msg)
            cols = [s2, a_arr.reshape(n_rows, self.action_dim), sn2]
            if self.include_reward:
                r_col = np.asarray(r, dtype=np.float64).reshape(-1, 1)
                cols.append(np.broadcast_to(r_col, (n_rows, 1)))
            out = np.hstack(cols)
        return out[0] if single else out

    def row(self, s: list[float], a: float | list[float], s_next: list[float], r: float
            ) -> NDArray[np.float64]:
        """One transition's row from plain values: `vectorize`'s row, without its array work.

        `a` is a discrete index or a Box action's components (as many as `action_dim`).
        """
        if len(s) != self.state_dim or len(s_next) != self.state_dim:
            msg = (f"states of {len(s)} and {len(s_next)} components do not match the "
                   f"layout's state_dim {self.state_dim}")
            raise PartitionError(msg)
        if self.kind == "state":
            return np.array(s_next, dtype=np.float64)
        action = list(a) if isinstance(a, list | tuple) else [a]
        if len(action) != self.action_dim:
            msg = f"an action of {len(action)} components, the layout has {self.action_dim}"
            raise PartitionError(msg)
        values = [*s, *action, *s_next, r] if self.include_reward else [*s, *action, *s_next]
        return np.array(values, dtype=np.float64)

    def from_batch(self, batch: TransitionBatch) -> NDArray[np.float64]:
        """The (N, width) feature matrix of a recorded batch."""
        return self.vectorize(batch.s, batch.a, batch.s_next, batch.r)

    def to_dict(self) -> dict[str, Any]:
        return {
            "state_dim": int(self.state_dim),
            "include_reward": bool(self.include_reward),
            "kind": self.kind,
            "action_dim": int(self.action_dim),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TransitionLayout:
        try:
            return cls(
                state_dim=int(data["state_dim"]),
                include_reward=bool(data["include_reward"]),
                kind=data.get("kind", "transition"),
                action_dim=int(data.get("action_dim", 1)),  # files before continuous actions
            )
        except (KeyError, TypeError, ValueError) as exc:
            msg = f"unreadable layout record {data!r} ({exc})"
            raise PartitionError(msg) from exc

    def describe(self) -> str:
        if self.kind == "state":
            return f"state-only n={self.state_dim} (width {self.width})"
        reward = "with reward" if self.include_reward else "without reward"
        action = "" if self.action_dim == 1 else f" m={self.action_dim}"
        return f"transition n={self.state_dim}{action} {reward} (width {self.width})"


@dataclass(frozen=True, eq=False)
class Scaling:
    """Per-dimension standardisation `(x - mean) / std`, fitted on clean rows."""

    mean: NDArray[np.float64]
    std: NDArray[np.float64]

    def __post_init__(self) -> None:
        if self.mean.shape != self.std.shape or self.mean.ndim != 1:
            msg = f"scaling mean {self.mean.shape} and std {self.std.shape} must be equal 1-D"
            raise PartitionError(msg)
        if not (np.isfinite(self.mean).all() and np.isfinite(self.std).all()):
            raise PartitionError("scaling mean/std contain NaN or inf")
        if (self.std <= 0).any():
            raise PartitionError("scaling std must be positive")

    @classmethod
    def fit(cls, X: NDArray[np.float64]) -> Scaling:
        mean = X.mean(axis=0)
        std = X.std(axis=0)
        # A constant column (e.g. the reward of a clean CartPole file) would divide by zero.
        std = np.where(std > 0, std, 1.0)
        return cls(mean=mean.astype(np.float64), std=std.astype(np.float64))

    def apply(self, X: NDArray[np.float64]) -> NDArray[np.float64]:
        return (X - self.mean) / self.std


def resolve_scaling(scaling: Scaling | str | None, X: NDArray[np.float64]) -> Scaling | None:
    """`None`/"raw" -> no scaling; "standard" -> fitted on X; a `Scaling` is used as given."""
    if scaling is None or scaling == "raw":
        return None
    if isinstance(scaling, Scaling):
        return scaling
    if scaling == "standard":
        return Scaling.fit(X)
    msg = f"unknown scaling {scaling!r}: use 'raw' or 'standard'"
    raise PartitionError(msg)
