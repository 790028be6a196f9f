"""Per-step scores of a transition, all fitted on the same clean rows as the partition.

- `centroid`: the paper's Euclidean distance to the nearest centroid (Algorithm 2).
- `mahalanobis`: the distance to a cluster in its own shape. Clean transitions lie on a thin
  manifold (s' is a function of (s, a); cos/sin pairs lie on circles), so a perturbation that
  leaves it but stays within a centroid's spacing is invisible to the centroid distance and
  large here. Cluster j's covariance is shrunk towards the pooled covariance of its
  neighbourhood (its 8 nearest clusters, itself included), S_j' = (n_j S_j + n0 T_j) /
  (n_j + n0) with n0 = the feature width: neighbours on the same manifold share its thin
  directions, which a global pool would blur. A singleton (S_j = 0) is scored in the shape of
  n0 / (n0 + 1) T_j; a neighbourhood of singletons only falls back to the global pool.
  Eigenvalues are floored at 1e-6 of the mean feature variance so that a direction no clean
  row ever varies in stays finite. The score is the smallest distance over the `candidates`
  Euclidean-nearest clusters, so a row near a cluster boundary is judged by the cluster whose
  shape fits it.
- `dynamics`: a forward model s' - s ~ f(s, a) (an ensemble of small MLPs fitted with torch,
  scored by `rlguard.monitor.kernels`; numpy's forward pass serves the fitting), and the norm of its
  residual in units of the clean residual spread per dimension (of the row's region, with
  cluster scales), its variance widened by the members' disagreement. It tests the
  environment's physics rather than the policy's habits.
- `displacement`: where the environment moves in a few discrete ways (a grid: one cell per step,
  a slip to a neighbour, a bump into a wall), the fit's distinct s' - s are its whole move set,
  and a state dimension whose few values are whole multiples of one spacing (a cell's column)
  has its lattice, visited cells or not. The score is the distance from a row's s' - s to the
  nearest move, with the distances of s and s' from the lattice (in clean standard deviations,
  each difference less a few float32 ulps). Clean rows score 0; a perturbed observation that
  lands on another cell makes a move no step of the environment makes (two cells, a diagonal),
  which a forward model's mean residual cannot tell from a slip, and one between cells is off
  the lattice. Fitted only when the fit rows make at most `MAX_MOVES` distinct moves, from at
  least twice as many distinct (state, action) pairs (continuous dynamics do not repeat, and
  get no displacement score). A frozen observation (a stay, as at a wall) is a move the grid
  makes: `physics` pools this score with `dynamics`, which sees it, and is what a fit deploys.

Every score is computed per row with operations whose result does not depend on the other rows
of a batch (stacked matrix-vector products, fixed-order sums), so one transition scored alone
and inside any batch gives bit-identical values.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from itertools import pairwise
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from rlguard.monitor.errors import PartitionError
from rlguard.monitor.features import TransitionLayout
from rlguard.monitor.kernels import (
    DYNAMICS_BLOCK,
    displacement_rows,
    dynamics_rows,
    mahalanobis_rows,
)
from rlguard.monitor.nearest import CentroidSearch

__all__ = [
    "BASE_SCORES",
    "DEFAULT_SCORES",
    "MAX_MOVES",
    "MAX_STATE_VALUES",
    "POOLED_SCORES",
    "POOLS",
    "ROUNDING",
    "SCORE_NAMES",
    "CentroidScore",
    "DisplacementScore",
    "DynamicsScore",
    "MahalanobisScore",
    "ScoreModel",
    "ScoringBatch",
    "fit_displacement",
    "fit_dynamics",
    "fit_mahalanobis",
    "score_model_from_file",
]

#: The scores whose p-values `combined` pools (see `monitor.detector`).
POOLED_SCORES = ("centroid", "mahalanobis", "dynamics")
#: Scores with a model of their own. `displacement` exists only for discrete moves, so
#: `combined` does not pool it and means the same in every domain.
BASE_SCORES = (*POOLED_SCORES, "displacement")
#: Each pooled score and the base scores whose p-values it pools (Bonferroni). `physics` tests
#: the environment twice: a frozen observation is a move a grid makes (a stay at a wall), which
#: the displacement score alone cannot see and the forward model does.
POOLS: dict[str, tuple[str, ...]] = {"physics": ("dynamics", "displacement"),
                                     "combined": POOLED_SCORES}
SCORE_NAMES = (*BASE_SCORES, *POOLS)
#: The candidate scores of a fit unless told, in the order ties are broken: `displacement` is
#: deployed only within `physics` unless named, and `physics` comes before `dynamics`: where
#: moves are discrete it adds the move set and the lattice, whose clean score is 0, so a tie on
#: the synthetic perturbations (all off the lattice) goes to the detector an attacker who stays
#: on the lattice still meets. Elsewhere `physics` does not exist and the order is unchanged.
DEFAULT_SCORES = ("centroid", "mahalanobis", "physics", "dynamics", "combined")
#: The most distinct moves (s' - s) a fit may make and still get a displacement score.
MAX_MOVES = 256
#: The most values a state dimension may take and still count as discrete (a lattice).
MAX_STATE_VALUES = 64
#: Values closer than this share of a column's magnitude are one value: a few float32 ulps
#: (observations arrive as float32; s' - s of one move differs in its last bits row to row).
ROUNDING = 8 * float(np.finfo(np.float32).eps)
#: Weight of the global residual spread in a cluster's, in rows (`DynamicsScore.localized`).
CLUSTER_PRIOR_ROWS = 10.0
#: Nearest clusters whose residual scales a row is judged by (the most lenient wins).
CLUSTER_CANDIDATES = 3
#: Fewest clean rows a cluster's neighbourhood pools before its spread stands for them.
CLUSTER_HOOD_ROWS = 50


def _fixed_order_sq_norm(v: NDArray[np.float64], *, squared: bool = False) -> NDArray[np.float64]:
    """Sum of squares over the last axis, column by column (batch-independent rounding);
    `squared`: `v` already holds the squares."""
    sq = v if squared else v * v
    acc = sq[..., 0]
    for col in range(1, v.shape[-1]):
        acc = acc + sq[..., col]
    return acc


@dataclass(eq=False)
class ScoringBatch:
    """Rows being scored: raw features, the partition's scaled features, nearest centroid."""

    X: NDArray[np.float64]
    Z: NDArray[np.float64]
    distance: NDArray[np.float64]
    nearest: NDArray[np.int64]
    centroids: NDArray[np.float64]
    layout: TransitionLayout
    cache: dict[str, Any] = field(default_factory=dict)
    #: The exact nearest centroids of each row, nearest first, (n, m), when already searched.
    candidates: NDArray[np.int64] | None = None

    def nearest_clusters(self, m: int) -> NDArray[np.int64]:
        """The m Euclidean-nearest clusters of each row (exact, ties to the lowest index)."""
        if self.candidates is not None and self.candidates.shape[1] >= m:
            return self.candidates[:, :m]
        search = self.cache.get("search")
        if search is None:
            search = self.cache["search"] = CentroidSearch(self.centroids)
        if len(self.Z) == 1:
            found = np.array([search.one(self.Z[0], m)[0]], dtype=np.int64)
        else:
            found = search.many(self.Z, m)[0]
        self.candidates = found
        return found


class ScoreModel(ABC):
    """A fitted per-step score: higher means less like clean transitions."""

    name: ClassVar[str]

    @abstractmethod
    def score(self, batch: ScoringBatch) -> NDArray[np.float64]: ...

    @property
    def clusters_needed(self) -> int:
        """How many nearest clusters of each row the score reads (`ScoringBatch.candidates`)."""
        return 1

    def params(self) -> dict[str, Any]:
        return {}

    def arrays(self) -> dict[str, NDArray[Any]]:
        return {}


class CentroidScore(ScoreModel):
    """Distance to the nearest centroid: the paper's Gamma^C."""

    name = "centroid"

    def score(self, batch: ScoringBatch) -> NDArray[np.float64]:
        return batch.distance


@dataclass(eq=False)
class MahalanobisScore(ScoreModel):
    """Distance to the best-fitting of the nearest clusters, each in its own (shrunk) shape."""

    means: NDArray[np.float64]
    whiten: NDArray[np.float64]  # (k, w, w): x -> whiten_j @ (x - mean_j) has unit covariance
    candidates: int = 3
    name: ClassVar[str] = "mahalanobis"

    def __post_init__(self) -> None:
        k, w = self.means.shape
        if self.whiten.shape != (k, w, w):
            msg = f"whitening matrices of shape {self.whiten.shape}, expected {(k, w, w)}"
            raise PartitionError(msg)
        if not (np.isfinite(self.means).all() and np.isfinite(self.whiten).all()):
            raise PartitionError("mahalanobis model contains NaN or inf")
        if self.candidates < 1:
            raise PartitionError("mahalanobis needs at least one candidate cluster")
        self.means = np.ascontiguousarray(self.means, dtype=np.float64)
        self.whiten = np.ascontiguousarray(self.whiten, dtype=np.float64)

    @property
    def clusters_needed(self) -> int:
        return self.candidates

    def score(self, batch: ScoringBatch) -> NDArray[np.float64]:
        m = min(self.candidates, self.means.shape[0])
        cand = np.ascontiguousarray(batch.nearest_clusters(m)[:, :m])
        out = np.empty(len(batch.Z), dtype=np.float64)
        mahalanobis_rows(np.ascontiguousarray(batch.Z), cand, m, self.means, self.whiten, out)
        return out

    def params(self) -> dict[str, Any]:
        return {"candidates": int(self.candidates)}

    def arrays(self) -> dict[str, NDArray[Any]]:
        return {"means": self.means.astype(np.float32), "whiten": self.whiten.astype(np.float32)}


@dataclass(eq=False)
class DisplacementScore(ScoreModel):
    """How far a row is from the environment's lattice: its s' - s from the nearest move the
    fit saw, and each evenly spaced state dimension of s and s' from its lattice."""

    moves: NDArray[np.float64]  # (M, n): s' - s
    #: (2n,): the fit's std of each s' - s column, then of each state dimension
    scale: NDArray[np.float64]
    #: (2n,): each column's rounding tolerance in its own units (float32 observations)
    tolerance: NDArray[np.float64]
    state_dim: int
    #: The action's width in a row (the row's columns: s, a, s'[, r])
    action_width: int
    #: (2, n): each state dimension's lattice origin and spacing (spacing 0: not a lattice)
    lattice: NDArray[np.float64]
    name: ClassVar[str] = "displacement"

    def __post_init__(self) -> None:
        self.moves = np.ascontiguousarray(self.moves, dtype=np.float64)
        self.scale = np.ascontiguousarray(self.scale, dtype=np.float64)
        self.tolerance = np.ascontiguousarray(self.tolerance, dtype=np.float64)
        self.lattice = np.ascontiguousarray(self.lattice, dtype=np.float64)
        n = self.state_dim
        if (self.moves.ndim != 2 or self.moves.shape[0] < 1 or self.moves.shape[1] != n
                or self.scale.shape != (2 * n,) or self.tolerance.shape != (2 * n,)
                or self.lattice.shape != (2, n) or self.action_width < 1):
            msg = (f"displacement moves {self.moves.shape}, scale {self.scale.shape}, "
                   f"tolerance {self.tolerance.shape} and lattice {self.lattice.shape} do not "
                   f"fit a state of {n} dimensions")
            raise PartitionError(msg)
        arrays = (self.moves, self.scale, self.tolerance, self.lattice)
        if not (all(np.isfinite(a).all() for a in arrays) and (self.scale > 0).all()
                and (self.tolerance >= 0).all() and (self.lattice[1] >= 0).all()):
            raise PartitionError("displacement model contains NaN, inf or a zero scale")

    def kernel_args(self) -> tuple[Any, ...]:
        """The arguments of `rlguard.monitor.kernels.displacement_row` after the row."""
        return (self.moves, self.scale, self.tolerance, self.state_dim, self.action_width,
                self.lattice)

    def score(self, batch: ScoringBatch) -> NDArray[np.float64]:
        X = np.ascontiguousarray(batch.X, dtype=np.float64)
        out = np.empty(len(X), dtype=np.float64)
        displacement_rows(X, *self.kernel_args(), out)
        return out

    def params(self) -> dict[str, Any]:
        return {"state_dim": int(self.state_dim), "action_width": int(self.action_width)}

    def arrays(self) -> dict[str, NDArray[Any]]:
        return {"moves": self.moves, "scale": self.scale, "tolerance": self.tolerance,
                "lattice": self.lattice}


def _distinct(a: NDArray[np.float64], tol: NDArray[np.float64]) -> NDArray[np.float64]:
    """The distinct rows of `a`, rows within about `tol` (per column) of each other one (a
    move's or a cell's rounding variants), each kept as the first seen."""
    keys = np.round(a / np.where(tol > 0, 2 * tol, 1.0))
    _, first = np.unique(keys, axis=0, return_index=True)
    return a[np.sort(first)]


def _lattice_of(values: NDArray[np.float64], tol: float) -> tuple[float, float]:
    """(origin, spacing) when the distinct values are whole multiples of one spacing from the
    smallest (the cells of a grid, visited or not), else (0, 0). The spacing is the range over
    its whole number of steps, so its error does not grow away from the cells seen."""
    v = np.sort(values)
    if len(v) < 2:
        return 0.0, 0.0
    span = float(v[-1] - v[0])
    steps = round(span / float(np.min(np.diff(v))))
    step = span / steps
    q = (v - v[0]) / step
    if np.max(np.abs(q - np.round(q))) * step > 2 * tol:
        return 0.0, 0.0
    return float(v[0]), step


def fit_displacement(X: NDArray[np.float64], layout: TransitionLayout
                     ) -> DisplacementScore | None:
    """The fit rows' moves (s' - s, whatever the action: a slip makes any move under any
    action, and a move never seen under one action halts nobody) and each state dimension's
    lattice, or None where the moves do not repeat (continuous dynamics): at most `MAX_MOVES`
    moves, each made from two distinct (state, action) pairs on average. A dimension is on a
    lattice when it takes at most `MAX_STATE_VALUES` values, each seen twice on average, all
    whole multiples of one spacing.
    Values closer than `ROUNDING` of a column's magnitude are one (float32 observations)."""
    if layout.kind != "transition" or len(X) == 0:
        return None
    n, na = layout.state_dim, action_columns(layout)
    shifts = X[:, n + na : 2 * n + na] - X[:, :n]
    states = np.vstack([X[:, :n], X[:, n + na : 2 * n + na]])
    if not (np.isfinite(X[:, : 2 * n + na]).all()):
        return None
    std = np.concatenate([shifts.std(axis=0), states.std(axis=0)])
    scale = np.where(std > 1e-12, std, 1.0)
    state_tol = ROUNDING * np.max(np.abs(states), axis=0)
    action_tol = ROUNDING * np.max(np.abs(X[:, n : n + na]), axis=0)
    tol = np.concatenate([2 * state_tol, state_tol])
    moves = _distinct(shifts, tol[:n])
    if len(moves) > MAX_MOVES:
        return None
    origins = _distinct(np.hstack([X[:, :n], X[:, n : n + na]]),
                        np.concatenate([state_tol, action_tol]))
    if len(origins) < 2 * len(moves):  # continuous moves replayed, not a lattice's moves
        return None
    lattice = np.zeros((2, n))
    for c in range(n):
        values = _distinct(states[:, c : c + 1], state_tol[c : c + 1])[:, 0]
        if len(values) <= MAX_STATE_VALUES and 2 * len(values) <= len(states):
            lattice[:, c] = _lattice_of(values, float(state_tol[c]))
    return DisplacementScore(moves=moves, scale=scale, tolerance=tol, state_dim=n,
                             action_width=na, lattice=lattice)


def fit_mahalanobis(
    Z: NDArray[np.float64],
    nearest: NDArray[np.int64],
    centroids: NDArray[np.float64],
    *,
    candidates: int = 3,
    neighbours: int = 8,
    shrink_weight: float | None = None,
) -> MahalanobisScore:
    """Per-cluster means and covariances shrunk towards their neighbourhood's (scaled space)."""
    n, w = Z.shape
    k = len(centroids)
    counts = np.bincount(nearest, minlength=k).astype(np.float64)
    means = np.zeros((k, w))
    np.add.at(means, nearest, Z)
    means /= np.maximum(counts, 1.0)[:, None]
    dev = Z - means[nearest]
    scatter = np.zeros((k, w, w))
    np.add.at(scatter, nearest, dev[:, :, None] * dev[:, None, :])
    # The shrinkage target of cluster j pools the scatter of its nearest clusters (itself
    # included): neighbours on the same manifold share its thin directions, where a global
    # pool would blur them.
    q = min(neighbours, k)
    near = _clusters_by_distance(centroids)[:, :q]
    target = scatter[near].sum(axis=1) / np.maximum(counts[near].sum(axis=1), 1.0)[:, None, None]
    pooled = scatter.sum(axis=0) / n
    empty_hood = counts[near].sum(axis=1) <= q  # only singletons around: the global pool
    target[empty_hood] = pooled
    n0 = float(w) if shrink_weight is None else float(shrink_weight)
    cov = (scatter + n0 * target) / (counts + n0)[:, None, None]
    floor = 1e-6 * max(float(np.trace(np.cov(Z, rowvar=False).reshape(w, w))) / w, 1e-12)
    evals, evecs = np.linalg.eigh(cov)
    evals = np.maximum(evals, floor)
    whiten = np.transpose(evecs, (0, 2, 1)) / np.sqrt(evals)[:, :, None]
    # Stored in float32 (half the file); rounded now so the fitted model scores like the loaded.
    return MahalanobisScore(
        means=_f32(means), whiten=np.ascontiguousarray(_f32(whiten)), candidates=candidates
    )


def _f32(a: NDArray[np.float64]) -> NDArray[np.float64]:
    return a.astype(np.float32).astype(np.float64)


def _clusters_by_distance(centroids: NDArray[np.float64]) -> NDArray[np.int64]:
    """Row j: cluster j, then every other cluster by centroid distance, nearest first (ties
    to the lower index)."""
    c2 = _fixed_order_sq_norm(centroids)
    d2 = c2[:, None] + c2[None, :] - 2.0 * centroids @ centroids.T
    np.fill_diagonal(d2, -np.inf)  # a cluster is always first in its own neighbourhood
    return np.argsort(d2, axis=1, kind="stable")


def _hood_spread(
    total: NDArray[np.float64], counts: NDArray[np.float64], centroids: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Per cluster, the mean squared residual of its neighbourhood: itself and its nearest
    clusters, widened one at a time until they hold `CLUSTER_HOOD_ROWS` rows (every cluster
    where all together hold fewer). `total`: each cluster's summed squared residuals
    (k, state_dim); `counts`: its rows (k,)."""
    order = _clusters_by_distance(centroids)
    rows = np.cumsum(counts[order], axis=1)
    last = np.minimum((rows < CLUSTER_HOOD_ROWS).sum(axis=1), len(order) - 1)
    out = np.empty_like(total)
    for j, (hood, n) in enumerate(zip(order, rows[np.arange(len(order)), last], strict=True)):
        out[j] = total[hood[: last[j] + 1]].sum(axis=0) / max(float(n), 1.0)
    return out


@dataclass(eq=False)
class DynamicsScore(ScoreModel):
    """Residual of a forward model f(s, a) -> s' - s, in clean residual units per dimension.

    The model is an ensemble of M MLPs (weights stacked (M, in, out), biases (M, out); one
    member is 2-D weights). Its prediction is the members' mean, and their disagreement (the
    variance across members) is added to each residual's variance: where the members were fit
    on transitions they agree, and where none was seen (a state no fitting behaviour reached)
    they part, so a clean transition there is not mistaken for an attack.

    With `cluster_scale` (k, state_dim), each residual is also divided by the clean residual
    spread of a nearby cluster: how well the model predicts varies across the state space
    (contacts, walls, chaotic regions), and one global scale would let the hardest region set
    the threshold everywhere. The score is the smallest over the row's `candidates` nearest
    clusters, so a row on the border of a hard region is judged by the more lenient side.
    """

    weights: list[NDArray[np.float64]]
    biases: list[NDArray[np.float64]]
    in_mean: NDArray[np.float64]
    in_std: NDArray[np.float64]
    out_mean: NDArray[np.float64]
    out_std: NDArray[np.float64]
    residual_std: NDArray[np.float64]
    state_dim: int
    name: ClassVar[str] = "dynamics"
    fit_info: dict[str, Any] = field(default_factory=dict)
    cluster_scale: NDArray[np.float64] | None = None
    candidates: int = 1

    def __post_init__(self) -> None:
        if self.candidates < 1:
            raise PartitionError("dynamics needs at least one candidate cluster")
        if len(self.weights) != len(self.biases) or not self.weights:
            raise PartitionError("dynamics model needs as many weight matrices as biases")
        arrays = [*self.weights, *self.biases, self.in_mean, self.in_std, self.out_mean,
                  self.out_std, self.residual_std]
        if self.cluster_scale is not None:
            arrays.append(self.cluster_scale)
            if self.cluster_scale.ndim != 2 or self.cluster_scale.shape[1] != self.state_dim:
                msg = (f"dynamics cluster scales have shape {self.cluster_scale.shape}, "
                       f"expected (k, {self.state_dim})")
                raise PartitionError(msg)
            if not (self.cluster_scale > 0).all():
                raise PartitionError("dynamics cluster scales must be positive")
        if not all(np.isfinite(a).all() for a in arrays):
            raise PartitionError("dynamics model contains NaN or inf")
        weights = [np.asarray(wt, dtype=np.float64) for wt in self.weights]
        weights = [wt[None] if wt.ndim == 2 else wt for wt in weights]
        biases = [np.asarray(b, dtype=np.float64) for b in self.biases]
        biases = [b[None] if b.ndim == 1 else b[:, 0, :] if b.ndim == 3 else b for b in biases]
        members = weights[0].shape[0]
        shapes_fit = all(
            wt.ndim == 3 and wt.shape[0] == members and b.shape == (members, wt.shape[2])
            for wt, b in zip(weights, biases, strict=True)
        ) and all(a.shape[2] == b.shape[1] for a, b in pairwise(weights))
        if not shapes_fit:
            raise PartitionError("dynamics model layers do not chain (M, in, out) to (M, out)")
        if weights[-1].shape[2] != self.state_dim or self.residual_std.shape != (
            self.state_dim,
        ):
            raise PartitionError("dynamics model output does not match the state dimension")
        # The compiled forward pass trusts these shapes: a stored model must agree with itself.
        n_in, n = weights[0].shape[1], self.state_dim
        sizes = [np.shape(self.in_mean), np.shape(self.in_std), np.shape(self.out_mean),
                 np.shape(self.out_std)]
        if sizes != [(n_in,), (n_in,), (n,), (n,)]:
            raise PartitionError("dynamics model layers, biases and standardisers disagree")
        self.weights = [np.ascontiguousarray(wt) for wt in weights]
        self.biases = [np.ascontiguousarray(b[:, None, :]) for b in biases]  # (M, 1, out)
        self._kernel_args: tuple[NDArray[np.float64], NDArray[np.int64],
                                 NDArray[np.float64]] | None = None

    @property
    def clusters_needed(self) -> int:
        return 1 if self.cluster_scale is None else self.candidates

    @property
    def n_inputs(self) -> int:
        return int(self.weights[0].shape[1])

    @property
    def members(self) -> int:
        return int(self.weights[0].shape[0])

    def predict_members(self, inputs: NDArray[np.float64]) -> NDArray[np.float64]:
        """Every member's output (scaled s' - s) for raw (s, a) rows, (n, M, state_dim).

        One stacked product a layer, each row and member its own vector-matrix product, so a
        row's values do not depend on the batch it came in."""
        h = ((inputs - self.in_mean) / self.in_std)[:, None, None, :]  # (n, 1, 1, in)
        last = len(self.weights) - 1
        for i, (wt, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = h @ wt + b  # (n, M, 1, out)
            if i < last:
                h = np.tanh(h)
        return h[:, :, 0, :]

    def predict_scaled(self, inputs: NDArray[np.float64]) -> NDArray[np.float64]:
        """The ensemble's prediction (scaled s' - s) for raw (s, a) rows: the members' mean."""
        return self._mean(self.predict_members(inputs))

    @staticmethod
    def _mean(members: NDArray[np.float64]) -> NDArray[np.float64]:
        acc = members[:, 0, :]
        for j in range(1, members.shape[1]):  # fixed order: batch-independent rounding
            acc = acc + members[:, j, :]
        return acc / members.shape[1]

    def _residuals_and_spread(
        self, X: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        n, n_in = self.state_dim, self.n_inputs
        target = (X[:, n_in : n_in + n] - X[:, :n] - self.out_mean) / self.out_std
        members = self.predict_members(X[:, :n_in])
        mean = self._mean(members)
        resid = (target - mean) / self.residual_std
        if self.members == 1:
            return resid, np.zeros_like(resid)
        dev = members - mean[:, None, :]
        spread = self._mean(dev * dev) * (self.members / (self.members - 1))
        return resid, spread / (self.residual_std * self.residual_std)

    def kernel_args(self) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
        """The model as `rlguard.monitor.kernels` takes it: (params, layout, cluster_sq).

        params: in_mean, in_std, out_mean, out_std, residual_std, then each member's layers'
        weights (row-major) and biases; layout: n_in, n, layers, members, then each layer's
        (rows, cols); cluster_sq: the squared cluster scales (k, n), or (1, n) zeros unused
        without them.
        """
        if self._kernel_args is None:
            parts = [self.in_mean, self.in_std, self.out_mean, self.out_std, self.residual_std]
            for j in range(self.members):
                for wt, b in zip(self.weights, self.biases, strict=True):
                    parts += [wt[j].ravel(), b[j, 0]]
            layout = [self.n_inputs, self.state_dim, len(self.weights), self.members]
            for wt in self.weights:
                layout += list(wt.shape[1:])
            scale = (np.zeros((1, self.state_dim)) if self.cluster_scale is None
                     else self.cluster_scale * self.cluster_scale)
            self._kernel_args = (
                np.concatenate([np.asarray(a, dtype=np.float64).ravel() for a in parts]),
                np.array(layout, dtype=np.int64), np.ascontiguousarray(scale, dtype=np.float64))
        return self._kernel_args

    def scale_candidates(self, k: int) -> int:
        """Nearest clusters (of k) whose scales a row is judged by; 0: the global scale."""
        return 0 if self.cluster_scale is None else min(self.candidates, k)

    @property
    def widest(self) -> int:
        """Work buffer length for the kernels: the widest layer's input or output."""
        return max(self.n_inputs, *(wt.shape[2] for wt in self.weights))

    def score(self, batch: ScoringBatch) -> NDArray[np.float64]:
        rows = len(batch.X)
        m = self.scale_candidates(len(batch.centroids))
        cand = np.ascontiguousarray(batch.nearest[:, None] if m <= 1
                                    else batch.nearest_clusters(m)[:, :m], dtype=np.int64)
        out = np.empty(rows, dtype=np.float64)
        block = (self.widest, DYNAMICS_BLOCK)
        dynamics_rows(np.ascontiguousarray(batch.X), *self.kernel_args(), cand, m,
                      np.empty(block), np.empty(block),
                      np.empty((self.members + 2, self.state_dim, DYNAMICS_BLOCK)), out)
        return out

    def residuals(self, X: NDArray[np.float64]) -> NDArray[np.float64]:
        """Residuals of rows in global residual units, (n, state_dim) (no cluster scale)."""
        return self._residuals_and_spread(X)[0]

    def spread(self, X: NDArray[np.float64]) -> NDArray[np.float64]:
        """The members' disagreement per row and dimension, in squared residual units."""
        return self._residuals_and_spread(X)[1]

    def localized(self, X: NDArray[np.float64], nearest: NDArray[np.int64], k: int,
                  prior_rows: float = CLUSTER_PRIOR_ROWS,
                  candidates: int = CLUSTER_CANDIDATES,
                  centroids: NDArray[np.float64] | None = None) -> DynamicsScore:
        """This model with per-cluster residual scales from clean rows and their clusters.

        A cluster's mean squared residual per dimension is shrunk towards a prior as if the
        prior were `prior_rows` more rows of the cluster, so a small or empty cluster takes the
        prior's spread rather than a noisy one. The prior is the global spread or, with
        `centroids`, its neighbourhood's where that is wider: the cluster and its nearest
        clusters pooled until they hold `CLUSTER_HOOD_ROWS` rows. A rare cluster in a region
        the model predicts badly (MountainCar's wall, where the velocity is reset) then borrows
        its neighbours' spread instead of the easy regions', while a rare cluster among easy
        neighbours is never judged more tightly than the global spread: its few rows are too
        few to say that a new agent's residuals there will be as small.
        """
        r2 = self.residuals(X) ** 2
        total = np.zeros((k, self.state_dim))
        np.add.at(total, nearest, r2)
        counts = np.bincount(nearest, minlength=k).astype(np.float64)
        pooled = r2.mean(axis=0)
        prior = np.broadcast_to(pooled, total.shape)
        if centroids is not None:
            prior = np.maximum(_hood_spread(total, counts, centroids), pooled)
        scale = np.sqrt((total + prior_rows * prior) / (counts[:, None] + prior_rows))
        return replace(self, cluster_scale=np.maximum(scale, 1e-6), candidates=candidates)

    def params(self) -> dict[str, Any]:
        return {"layers": len(self.weights), "members": self.members,
                "state_dim": int(self.state_dim),
                "fit": self.fit_info, "cluster_scale": self.cluster_scale is not None,
                "candidates": int(self.candidates)}

    def arrays(self) -> dict[str, NDArray[Any]]:
        out: dict[str, NDArray[Any]] = {
            "in_mean": self.in_mean, "in_std": self.in_std, "out_mean": self.out_mean,
            "out_std": self.out_std, "residual_std": self.residual_std,
        }
        if self.cluster_scale is not None:
            out["cluster_scale"] = self.cluster_scale
        for i, (wt, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            out[f"w{i}"] = wt
            out[f"b{i}"] = b[:, 0, :]
        return out


def action_columns(layout: TransitionLayout) -> int:
    """How many columns the action takes in a transition row."""
    return layout.width - 2 * layout.state_dim - (1 if layout.include_reward else 0)


def fit_dynamics(
    X: NDArray[np.float64],
    episodes: NDArray[np.int64],
    layout: TransitionLayout,
    *,
    seed: int,
    members: int = 5,
    hidden: int = 64,
    max_epochs: int = 200,
    batch_size: int = 256,
    lr: float = 2e-3,
    patience: int = 12,
    lr_patience: int = 3,
    max_seconds: float = 300.0,
    member_share: float = 0.8,
    on_epoch: Callable[[int, int, float], None] | None = None,
) -> DynamicsScore:
    """Fit an ensemble of `members` MLPs on 90% of the episodes; early stopping and residual
    spread on the other 10%.

    The members are trained side by side as one batched network: each starts from its own
    initial weights and sees its own random `member_share` of the training episodes, in its
    own order, so they agree where transitions were seen and part where none were. The
    learning rate drops (x0.3) when the held-out error stalls for `lr_patience` epochs: a
    deterministic env's residual floor is the optimiser's noise at a fixed rate, and a tighter
    floor is what lets the score see small perturbations. Each member keeps its own best epoch.
    `on_epoch(epoch, max_epochs, held-out mse)` is told after every epoch (a progress bar).
    """
    import torch  # only fitting needs torch; scoring is numpy

    if layout.kind != "transition":
        raise PartitionError("a dynamics model needs transition rows (s, a, s')")
    if members < 1 or not 0 < member_share <= 1:
        msg = (f"an ensemble needs members >= 1 and 0 < member_share <= 1, got {members} "
               f"and {member_share}")
        raise PartitionError(msg)
    n = layout.state_dim
    n_in = n + action_columns(layout)
    inputs = X[:, :n_in]
    delta = X[:, n_in : n_in + n] - X[:, :n]
    ids = np.unique(episodes)
    rng = np.random.default_rng(seed)
    held = np.isin(episodes, rng.permutation(ids)[: max(1, len(ids) // 10)])
    if held.all() or not held.any():
        held = np.zeros(len(X), dtype=bool)
        held[rng.permutation(len(X))[: max(1, len(X) // 10)]] = True
    in_mean, in_std = _standardiser(inputs[~held])
    out_mean, out_std = _standardiser(delta[~held])
    xs = (inputs - in_mean) / in_std
    ys = (delta - out_mean) / out_std

    # Each member's rows: a random share of the training episodes, all members equally many.
    train_rows = np.flatnonzero(~held)
    train_eps = np.unique(episodes[train_rows])
    own = []
    for _ in range(members):
        chosen = rng.permutation(train_eps)[: max(1, round(member_share * len(train_eps)))]
        own.append(train_rows[np.isin(episodes[train_rows], chosen)])
    size = min(len(r) for r in own)
    own = [rng.permutation(r)[:size] for r in own]

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a small MLP: threads only add contention
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    sizes = [n_in, hidden, hidden, n]
    params: list[torch.nn.Parameter] = []
    for fan_in, fan_out in pairwise(sizes):  # torch.nn.Linear's initialisation, per member
        bound = 1.0 / math.sqrt(fan_in)
        params.append(torch.nn.Parameter(torch.empty(members, fan_in, fan_out).uniform_(
            -bound, bound, generator=gen)))
        params.append(torch.nn.Parameter(torch.empty(members, 1, fan_out).uniform_(
            -bound, bound, generator=gen)))

    def forward(x: torch.Tensor) -> torch.Tensor:  # (M, B, n_in) -> (M, B, n)
        h = x
        for i in range(0, len(params), 2):
            h = torch.baddbmm(params[i + 1], h, params[i])
            if i + 2 < len(params):
                h = torch.tanh(h)
        return h

    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.3, patience=lr_patience)
    x_all = torch.from_numpy(xs.astype(np.float32))
    y_all = torch.from_numpy(ys.astype(np.float32))
    rows = torch.from_numpy(np.stack(own))  # (M, size)
    x_va = x_all[torch.from_numpy(np.flatnonzero(held))].expand(members, -1, -1)
    y_va = y_all[torch.from_numpy(np.flatnonzero(held))].expand(members, -1, -1)
    best_val = np.full(members, np.inf)
    best = [p.detach().clone() for p in params]
    best_mean, stale, epochs, t0 = math.inf, 0, 0, time.perf_counter()
    for epochs in range(1, max_epochs + 1):
        order = torch.stack([torch.randperm(size, generator=gen) for _ in range(members)])
        batches = torch.gather(rows, 1, order)
        for i in range(0, size, batch_size):
            idx = batches[:, i : i + batch_size]
            loss = ((forward(x_all[idx]) - y_all[idx]) ** 2).mean(dim=(1, 2)).sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            val = ((forward(x_va) - y_va) ** 2).mean(dim=(1, 2)).numpy().astype(np.float64)
            improved = val < best_val * (1 - 1e-4)
            for p, b in zip(params, best, strict=True):
                b[torch.from_numpy(improved)] = p.detach()[torch.from_numpy(improved)]
            best_val = np.where(improved, val, best_val)
        mean_val = float(val.mean())
        if on_epoch is not None:
            on_epoch(epochs, max_epochs, mean_val)
        sched.step(mean_val)
        if mean_val < best_mean * (1 - 1e-4):
            best_mean, stale = mean_val, 0
        else:
            stale += 1
        if stale >= patience or time.perf_counter() - t0 > max_seconds:
            break
    torch.set_num_threads(threads)
    weights = [b.numpy().astype(np.float64) for b in best[0::2]]
    biases = [b.numpy()[:, 0, :].astype(np.float64) for b in best[1::2]]
    model = DynamicsScore(weights, biases, in_mean, in_std, out_mean, out_std,
                          np.ones(n), n)
    resid = ys[held] - model.predict_scaled(inputs[held])
    # The floor keeps a dimension the model predicts perfectly (a deterministic grid) finite.
    residual_std = np.maximum(np.sqrt(np.mean(resid * resid, axis=0)), 1e-3)
    fit_info = {"epochs": epochs, "val_mse": [round(float(v), 8) for v in best_val],
                "hidden": hidden, "members": members,
                "seconds": round(time.perf_counter() - t0, 2), "seed": int(seed)}
    return DynamicsScore(weights, biases, in_mean, in_std, out_mean, out_std, residual_std, n,
                         fit_info=fit_info)


def _standardiser(a: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    mean = a.mean(axis=0)
    std = a.std(axis=0)
    return mean, np.where(std > 1e-12, std, 1.0)


def score_model_from_file(
    name: str, params: dict[str, Any], arrays: dict[str, NDArray[Any]]
) -> ScoreModel:
    """Rebuild a stored score model (the inverse of `params()` + `arrays()`)."""
    try:
        if name == "centroid":
            return CentroidScore()
        if name == "mahalanobis":
            return MahalanobisScore(
                means=arrays["means"].astype(np.float64),
                whiten=arrays["whiten"].astype(np.float64),
                candidates=int(params["candidates"]),
            )
        if name == "displacement":
            return DisplacementScore(moves=arrays["moves"], scale=arrays["scale"],
                                     tolerance=arrays["tolerance"],
                                     state_dim=int(params["state_dim"]),
                                     action_width=int(params["action_width"]),
                                     lattice=arrays["lattice"])
        if name == "dynamics":
            layers = int(params["layers"])
            return DynamicsScore(
                weights=[arrays[f"w{i}"].astype(np.float64) for i in range(layers)],
                biases=[arrays[f"b{i}"].astype(np.float64) for i in range(layers)],
                in_mean=arrays["in_mean"], in_std=arrays["in_std"],
                out_mean=arrays["out_mean"], out_std=arrays["out_std"],
                residual_std=arrays["residual_std"], state_dim=int(params["state_dim"]),
                fit_info=dict(params.get("fit", {})),
                cluster_scale=(arrays["cluster_scale"].astype(np.float64)
                               if params.get("cluster_scale") else None),
                candidates=int(params.get("candidates", 1)),
            )
    except (KeyError, TypeError, ValueError) as exc:
        msg = f"stored {name!r} score is incomplete ({exc!r})"
        raise PartitionError(msg) from exc
    msg = f"unknown score {name!r}: this rlguard knows {', '.join(BASE_SCORES)}"
    raise PartitionError(msg)
