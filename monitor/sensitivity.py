"""What a detector can miss: the smallest persistent offset and drift per state dimension it
catches within a few steps, on clean episodes, in clean-std units (no attack data, no victim).

An attacker who knows the monitor keeps its perturbation below what the detector sees; the
largest such perturbation bounds the damage it can do undetected. Two families bracket the
slow, dynamics-consistent attacks (docs/attacks.md):

- offset c: from transition `onset` on, s and s' both carry c sigma_d e_d: the offset in place,
  as an attacker who ramped into it unseen leaves it (the jump into it is a drift of one step,
  measured by the drift; the transition before the onset is left clean);
- drift c: the perceived state is s + c (o - onset) sigma_d e_d at observation o >= onset, a
  ramp of c clean std a step.

A magnitude is caught when the detector alarms within `horizon` transitions of the onset in at
least `coverage` of the clean episodes that had not alarmed before it. `catch_limits` reports,
per dimension, the smallest caught magnitude of a geometric grid (None: none caught), found by
bisection (detection grows with the magnitude). Rows are scored with `Detector.score_episodes`,
the monitor's own arithmetic.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rlguard.monitor.errors import MonitorError

if TYPE_CHECKING:
    from rlguard.monitor.detector import Detector
    from rlguard.monitor.partition import Partition

__all__ = ["CATCH_GRID", "CatchLimits", "admissible", "catch_limits", "minimax_choice",
           "minimax_detector"]

CATCH_GRID: tuple[float, ...] = tuple(float(v) for v in np.geomspace(0.001, 50.0, 48))
Kind = Literal["offset", "drift"]


@dataclass(frozen=True)
class CatchLimits:
    """Per state dimension, the smallest offset and drift (clean std, std a step) caught."""

    detector: str
    offset: tuple[float | None, ...]
    drift: tuple[float | None, ...]
    horizon: int
    onset: int
    coverage: float
    episodes: int  # clean episodes used (long enough, no alarm before the onset)

    def worst(self, kind: Kind) -> float:
        """The largest limit over dimensions (inf when one is never caught)."""
        values = self.offset if kind == "offset" else self.drift
        return max((np.inf if v is None else v) for v in values)

    def to_dict(self) -> dict[str, Any]:
        return {"detector": self.detector, "offset": list(self.offset), "drift": list(self.drift),
                "horizon": self.horizon, "onset": self.onset, "coverage": self.coverage,
                "episodes": self.episodes}

    def lines(self) -> list[str]:
        """The printed table: one line a kind, one column a dimension."""
        def fmt(v: float | None) -> str:
            return "    never" if v is None else f"{v:9.3g}"
        head = f"smallest caught within {self.horizon} steps ({self.coverage:.0%} of " \
               f"{self.episodes} clean episodes), clean std, {self.detector}:"
        return [head,
                "  dimension    " + " ".join(f"{d:9d}" for d in range(len(self.offset))),
                "  offset       " + " ".join(fmt(v) for v in self.offset),
                "  drift/step   " + " ".join(fmt(v) for v in self.drift)]


def _columns(detector: Detector) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(s columns, s' columns) of the detector's layout."""
    lay = detector.partition.layout
    n = lay.state_dim
    if lay.kind == "state":
        return np.array([], dtype=np.int64), np.arange(n)
    m = lay.width - 2 * n - int(lay.include_reward)
    return np.arange(n), np.arange(n) + n + m


def catch_limits(
    detector: Detector,
    X: ArrayLike,
    episodes: ArrayLike,
    *,
    horizon: int = 10,
    onset: int = 5,
    coverage: float = 0.9,
    grid: tuple[float, ...] = CATCH_GRID,
    sigma: ArrayLike | None = None,
) -> CatchLimits:
    """The smallest offset and drift per state dimension `detector` catches (module docstring).

    `X`, `episodes`: clean rows in the partition's layout and their episode ids, in stream
    order. `sigma`: the clean per-dimension state std (default: the std of the rows' s').
    """
    if horizon < 1 or onset < 0 or not 0.0 < coverage <= 1.0:
        msg = f"need horizon >= 1, onset >= 0, 0 < coverage <= 1; got {horizon}, {onset}, " \
              f"{coverage}"
        raise MonitorError(msg)
    rows = detector.check(X, 2)
    ep = np.asarray(episodes).ravel()
    if ep.shape != (len(rows),):
        raise MonitorError(f"{len(rows)} rows but {ep.size} episode ids")
    s_cols, sn_cols = _columns(detector)
    n = len(sn_cols)
    std = rows[:, sn_cols].std(axis=0) if sigma is None else np.asarray(sigma, float).ravel()
    if std.shape != (n,):
        raise MonitorError(f"sigma must have {n} values, got {std.shape}")
    # Each episode's first onset + horizon rows, kept if it is long enough and clean before.
    starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]])
    ends = np.r_[starts[1:], len(ep)]
    pieces, ids, pos = [], [], []
    for i, (a, b) in enumerate(zip(starts.tolist(), ends.tolist(), strict=True)):
        if b - a <= onset:
            continue
        take = min(b - a, onset + horizon)
        pieces.append(rows[a:a + take])
        ids.append(np.full(take, i))
        pos.append(np.arange(take))
    if not pieces:
        raise MonitorError(f"no clean episode longer than the onset ({onset} steps)")
    base = np.vstack(pieces)
    eid = np.concatenate(ids)
    step = np.concatenate(pos)
    before = detector.score_episodes(base, eid).alarm & (step < onset)
    keep = ~np.isin(eid, np.unique(eid[before]))
    base, eid, step = base[keep], eid[keep], step[keep]
    n_eps = int(np.unique(eid).size)
    if n_eps == 0:
        raise MonitorError("every clean episode alarmed before the onset")
    window = step >= onset

    def shift(kind: Kind, obs_index: NDArray[np.int64]) -> NDArray[np.float64]:
        after = obs_index >= onset
        return np.where(after, 1.0 if kind == "offset" else obs_index - onset, 0.0)

    shift_s = {k: shift(k, step) for k in ("offset", "drift")}
    shift_sn = {"offset": shift_s["offset"], "drift": shift("drift", step + 1)}

    def caught(kind: Kind, dim: int, c: float) -> bool:
        Xp = base.copy()
        Xp[:, sn_cols[dim]] += c * std[dim] * shift_sn[kind]
        if len(s_cols):
            Xp[:, s_cols[dim]] += c * std[dim] * shift_s[kind]
        alarm = detector.score_episodes(Xp, eid).alarm & window
        return np.unique(eid[alarm]).size >= coverage * n_eps

    def smallest(kind: Kind, dim: int) -> float | None:
        lo, hi = -1, len(grid) - 1  # invariant: grid[hi] caught (checked), grid[lo] not
        if not caught(kind, dim, grid[hi]):
            return None
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if caught(kind, dim, grid[mid]):
                hi = mid
            else:
                lo = mid
        return float(grid[hi])

    return CatchLimits(
        detector=detector.name,
        offset=tuple(smallest("offset", d) for d in range(n)),
        drift=tuple(smallest("drift", d) for d in range(n)),
        horizon=horizon, onset=onset, coverage=coverage, episodes=n_eps,
    )


def minimax_detector(
    detectors: list[Detector], X: ArrayLike, episodes: ArrayLike, **options: Any
) -> tuple[str, dict[str, CatchLimits]]:
    """Among calibrated detectors (each already at its false-halt target), the one whose worst
    case is smallest: the largest offset (then drift) any dimension can carry uncaught. For the
    fit's choice (fh, #16); `options` go to `catch_limits`."""
    if not detectors:
        raise MonitorError("minimax_detector needs at least one detector")
    limits: dict[str, CatchLimits] = {}
    for d in detectors:
        try:
            limits[d.name] = catch_limits(d, X, episodes, **options)
        except MonitorError:  # it alarms on every clean episode before any attack: not a pick
            continue
    if not limits:
        raise MonitorError("every detector alarmed on every clean episode before the onset")
    # min keeps the first of equals: callers put their preferred detector first.
    best = min(limits, key=lambda k: (limits[k].worst("offset"), limits[k].worst("drift")))
    return best, limits


def admissible(partition: Partition) -> list[str]:
    """The fit's candidates whose threshold holds out of sample by the fit's own test
    (`monitor.fitting.choice_key`: random halvings, and a left-out behaviour for a mixture, at
    most twice the target rate), the deployed one first, then in the fit's order: a minimax
    choice among them cannot raise the clean false halts the fit promised."""
    from rlguard.monitor.fitting import choice_key

    table = partition.selection.get("candidates", {})
    target = float(partition.selection.get("target_rate", 0.0))
    names = [n for n, row in table.items() if n in partition.detector_names
             and choice_key(row, target)[:2] == (0.0, False)]
    # Ties in the minimax keep the first: the deployed one, then the fit's own order (for a
    # mixture the shorter rule memory, then the shorter synthetic delay, the lower
    # out-of-sample rate), not the table's.
    return sorted(names, key=lambda n: (n != partition.deployed,
                                        choice_key(table[n], target)))


def minimax_choice(partition: Partition, X: ArrayLike, episodes: ArrayLike, **options: Any
                   ) -> tuple[str | None, dict[str, CatchLimits]]:
    """`minimax_detector` over `admissible(partition)` on clean rows `X` (None: no candidate
    is admissible); ties keep the deployed detector."""
    from rlguard.monitor.detector import Detector

    names = admissible(partition)
    if not names:
        return None, {}
    return minimax_detector([Detector(partition, n) for n in names], X, episodes, **options)
