"""Split-conformal p-values of per-step scores, episode thresholds, and their error bars.

A `Reference` holds the sorted scores of held-out clean transitions. Up to the largest of them
the p-value of a score s is the conformal one, p = (1 + #{reference >= s}) / (n + 1): no model.
Beyond the clean maximum the tail is extrapolated, p = exp(-(s - max) / scale) / (n + 1), with
the scale of an exponential fitted by maximum likelihood to the excesses of the top
`tail_fraction` of clean scores (peaks over threshold). A transition far beyond every clean one
then gets a p-value far below 1 / (n + 1) instead of being capped there, so one huge jump is
enough evidence on its own.

Shape scores are judged among their peers (Mondrian conformal): a `Reference` may be split into
strata of the transition's distance to its nearest centroid, and a score's p-value is taken
against the clean scores of its own stratum. A clean transition in a region the partition
covers poorly (far from every centroid) has a large shape residual too; compared with clean
rows equally far out, it is ordinary, while a perturbation that leaves the manifold inside a
well-covered region is extreme among its peers. Each stratum's p-value is valid on its own, so
the marginal one is too.

Evidence is e = -log p (about Exp(1) on clean data). Episode-level thresholds are conformal
order statistics of per-episode maxima: with n clean calibration episodes and target rate
alpha, the ceil((1 - alpha)(n + 1))-th smallest maximum bounds the false-halt probability of a
new clean episode by alpha (exchangeable episodes). Below that resolution (n + 1 < 1 / alpha)
no order statistic will do; the threshold is then extrapolated from an exponential fitted to
the excesses of the top fifth of the maxima (at least 5), and never below the largest one, and
the calibration says it did not resolve the target.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rlguard.monitor.errors import MonitorError
from rlguard.monitor.kernels import p_values_rows

__all__ = [
    "DEFAULT_STRATA",
    "Reference",
    "ReferenceTable",
    "TailReference",
    "clopper_pearson",
    "conformal_threshold",
    "episode_maxima",
    "rate_upper_bound",
    "reference_table",
]

#: At most this many order statistics are stored; a larger reference is thinned evenly.
MAX_REFERENCE_POINTS = 16384
DEFAULT_TAIL_FRACTION = 0.01
_MIN_TAIL_POINTS = 20
#: `reference_table`: references as the compiled p-value kernels take them (see there).
ReferenceTable = tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64],
                       NDArray[np.int64], NDArray[np.float64]]
#: Quantiles of the clean centroid distance that bound the strata of a stratified reference.
DEFAULT_STRATA = (0.5, 0.9, 0.99)
#: A stratum keeps at least this many clean rows (edges that would leave fewer are dropped).
MIN_STRATUM_ROWS = 100


@dataclass(frozen=True, eq=False)
class TailReference:
    """Sorted clean scores (possibly thinned) standing for `n` clean transitions."""

    sorted_scores: NDArray[np.float64]
    n: int
    tail_scale: float
    tail_fraction: float

    def __post_init__(self) -> None:
        s = self.sorted_scores
        if s.ndim != 1 or s.size == 0 or not np.isfinite(s).all():
            raise MonitorError("a reference needs a non-empty, finite 1-D array of clean scores")
        if np.any(np.diff(s) < 0):
            raise MonitorError("reference scores must be sorted")
        if self.n < s.size or not (self.tail_scale > 0 and math.isfinite(self.tail_scale)):
            raise MonitorError(f"inconsistent reference (n={self.n}, scale={self.tail_scale})")

    @classmethod
    def fit(
        cls, clean_scores: ArrayLike, tail_fraction: float = DEFAULT_TAIL_FRACTION
    ) -> TailReference:
        s = np.sort(np.asarray(clean_scores, dtype=np.float64).ravel())
        if s.size == 0:
            raise MonitorError("no clean scores to build a reference from")
        if not np.isfinite(s).all():
            raise MonitorError("clean reference scores contain NaN or inf")
        n = int(s.size)
        n_tail = max(_MIN_TAIL_POINTS, math.ceil(tail_fraction * n))
        n_tail = min(n_tail, n)
        excess = s[n - n_tail :] - s[n - n_tail]
        # A flat tail (e.g. every clean score 0) still needs a positive scale: anything above it
        # is then extremely surprising, which is right.
        scale = max(float(excess.mean()), 1e-9 * max(float(abs(s[-1])), 1.0))
        if n > MAX_REFERENCE_POINTS:  # thinned evenly; the minimum and maximum are kept
            idx = np.round(np.linspace(0, n - 1, MAX_REFERENCE_POINTS)).astype(np.int64)
            s = s[idx]
        return cls(np.ascontiguousarray(s), n, scale, n_tail / n)

    @property
    def maximum(self) -> float:
        return float(self.sorted_scores[-1])

    def p_values(self, scores: ArrayLike) -> NDArray[np.float64]:
        """Conformal p-values up to the clean maximum, the exponential tail beyond it."""
        return _p_values(self._kernel_args, scores, None)

    @cached_property
    def _kernel_args(self) -> ReferenceTable:
        return _table([(np.zeros(0), (self,))])

    def evidence(self, scores: ArrayLike) -> NDArray[np.float64]:
        """e = -log p: about Exp(1) on clean transitions, large on surprising ones."""
        return -np.log(self.p_values(scores))

    def to_dict(self) -> dict[str, Any]:
        return {
            "n": int(self.n),
            "tail_scale": float(self.tail_scale),
            "tail_fraction": float(self.tail_fraction),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], sorted_scores: NDArray[np.float64]) -> TailReference:
        return cls(
            np.asarray(sorted_scores, dtype=np.float64),
            int(data["n"]),
            float(data["tail_scale"]),
            float(data["tail_fraction"]),
        )


@dataclass(frozen=True, eq=False)
class Reference:
    """Clean scores in strata of the centroid distance: `edges` split them, one part each.

    No edges: one stratum, the plain conformal p-value.
    """

    edges: NDArray[np.float64]
    parts: tuple[TailReference, ...]

    def __post_init__(self) -> None:
        if len(self.parts) != len(self.edges) + 1:
            msg = f"{len(self.edges)} stratum edges need {len(self.edges) + 1} parts"
            raise MonitorError(msg)
        if np.any(np.diff(self.edges) <= 0) or not np.isfinite(self.edges).all():
            raise MonitorError("stratum edges must be finite and increasing")

    @classmethod
    def fit(
        cls,
        clean_scores: ArrayLike,
        clean_distances: ArrayLike | None = None,
        strata: tuple[float, ...] = (),
    ) -> Reference:
        v = np.asarray(clean_scores, dtype=np.float64).ravel()
        if clean_distances is None or not strata:
            return cls(np.zeros(0), (TailReference.fit(v),))
        d = np.asarray(clean_distances, dtype=np.float64).ravel()
        if d.shape != v.shape:
            msg = f"{v.size} clean scores but {d.size} distances"
            raise MonitorError(msg)
        edges: list[float] = []
        for q in sorted(strata):
            edge = float(np.quantile(d, q))
            low = edges[-1] if edges else -np.inf
            between = int(np.sum((d >= low) & (d < edge)))
            if edge > low and between >= MIN_STRATUM_ROWS and np.sum(d >= edge) >= MIN_STRATUM_ROWS:
                edges.append(edge)
        e = np.asarray(edges, dtype=np.float64)
        which = np.searchsorted(e, d, side="right")
        parts = tuple(TailReference.fit(v[which == i]) for i in range(len(e) + 1))
        return cls(e, parts)

    @property
    def n(self) -> int:
        return sum(p.n for p in self.parts)

    def p_values(self, scores: ArrayLike, distances: ArrayLike | None = None
                 ) -> NDArray[np.float64]:
        if self.edges.size and distances is None:
            raise MonitorError("a stratified reference needs each row's centroid distance")
        return _p_values(self._kernel_args, scores, distances)

    @cached_property
    def _kernel_args(self) -> ReferenceTable:
        return reference_table((self,))

    def evidence(self, scores: ArrayLike, distances: ArrayLike | None = None
                 ) -> NDArray[np.float64]:
        return -np.log(self.p_values(scores, distances))

    def to_dict(self) -> dict[str, Any]:
        return {"edges": [float(x) for x in self.edges],
                "parts": [p.to_dict() for p in self.parts]}

    @classmethod
    def from_dict(cls, data: dict[str, Any], arrays: list[NDArray[np.float64]]) -> Reference:
        parts = data["parts"]
        if len(parts) != len(arrays):
            msg = f"reference has {len(parts)} strata but {len(arrays)} stored score arrays"
            raise MonitorError(msg)
        return cls(np.asarray(data["edges"], dtype=np.float64),
                   tuple(TailReference.from_dict(p, a) for p, a in zip(parts, arrays,
                                                                       strict=True)))


def reference_table(refs: tuple[Reference, ...]) -> ReferenceTable:
    """References end to end, as `rlguard.monitor.kernels.p_value_of` takes them: `slots`
    (references, 3), each one's edges [lo, hi) in `edges` and its first stratum; `edges`;
    every stratum's sorted scores end to end; their offsets (strata + 1); and (2, strata) the
    counts and tail scales. (The monitor's row kernel takes the references a detector pools
    in one table.)"""
    return _table([(r.edges, r.parts) for r in refs])


def _table(strata: list[tuple[NDArray[np.float64], tuple[TailReference, ...]]]
           ) -> ReferenceTable:
    slots, edges, parts = [], [], []
    for ref_edges, ref_parts in strata:
        slots.append((len(edges), len(edges) + ref_edges.size, len(parts)))
        edges += ref_edges.tolist()
        parts += ref_parts
    sizes = [p.sorted_scores.size for p in parts]
    return (np.array(slots, dtype=np.int64), np.array(edges, dtype=np.float64),
            np.concatenate([p.sorted_scores for p in parts]),
            np.r_[0, np.cumsum(sizes)].astype(np.int64),
            np.array([[float(p.n) for p in parts], [p.tail_scale for p in parts]]))


def _p_values(table: ReferenceTable, scores: ArrayLike,
              distances: ArrayLike | None) -> NDArray[np.float64]:
    """Every row's p-value in one compiled pass (`rlguard.monitor.kernels.p_values_rows`)."""
    x = np.asarray(scores, dtype=np.float64)
    flat = np.ascontiguousarray(x.ravel())
    d = (np.zeros(flat.size) if distances is None or not table[1].size
         else np.ascontiguousarray(np.broadcast_to(np.asarray(distances, dtype=np.float64),
                                                   x.shape).ravel()))
    out = np.empty(flat.size)
    p_values_rows(flat, d, *table, out)
    return out.reshape(x.shape)


def episode_maxima(values: ArrayLike, episodes: ArrayLike) -> NDArray[np.float64]:
    """Maximum of `values` within each episode (episodes in order of first appearance)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    ep = np.asarray(episodes).ravel()
    if ep.shape != v.shape:
        msg = f"{v.size} values but {ep.size} episode indices"
        raise MonitorError(msg)
    if v.size == 0:
        return np.zeros(0)
    _, first, inverse = np.unique(ep, return_index=True, return_inverse=True)
    out = np.full(len(first), -np.inf)
    np.maximum.at(out, inverse, v)
    return out[np.argsort(first)]  # unique() sorts the ids; back to first appearance


def conformal_threshold(maxima: ArrayLike, alpha: float, *,
                        tail_confidence: float | None = None) -> tuple[float, bool]:
    """(threshold, resolved): P(new clean maximum > threshold) <= alpha when resolved.

    Unresolved (too few episodes for alpha): the tail-model extrapolation, at least the largest;
    with `tail_confidence`, from the upper confidence bound of the tail's scale rather than its
    estimate (a deployed threshold: the estimate from a dozen maxima falls short half the time).
    """
    a = float(alpha)
    if not 0.0 < a < 1.0 or math.isnan(a):
        msg = f"target false-halt rate must be in (0, 1), got {alpha}"
        raise MonitorError(msg)
    if tail_confidence is not None and not 0.0 < tail_confidence < 1.0:
        raise MonitorError(f"tail confidence must be in (0, 1), got {tail_confidence}")
    m = np.sort(np.asarray(maxima, dtype=np.float64).ravel())
    if m.size == 0:
        raise MonitorError("cannot calibrate a threshold on zero clean episodes")
    if not np.isfinite(m).all():
        raise MonitorError("clean statistics contain NaN or inf")
    rank = math.ceil((1.0 - a) * (m.size + 1))  # 1-based
    if rank > m.size:
        return _tail_threshold(m, a, tail_confidence), False
    return float(m[rank - 1]), True


def _tail_threshold(m: NDArray[np.float64], alpha: float,
                    confidence: float | None = None) -> float:
    """u + beta * log(k / (n alpha)): where an exponential tail above the k-th largest puts
    the exceedance probability at alpha. `confidence`: beta at its one-sided upper bound (the
    k excesses' sum is Gamma(k, beta): 2 sum / beta ~ chi-squared with 2k degrees)."""
    n = m.size
    k = min(n, max(5, n // 5))
    if k < 2:
        return float(m[-1])
    u = float(m[n - k])
    beta = float(np.mean(m[n - k :] - u))
    if confidence is not None:
        from scipy.stats import chi2  # scipy comes with scikit-learn

        beta *= 2 * k / float(chi2.ppf(1.0 - confidence, 2 * k))
    return max(float(m[-1]), u + beta * math.log(k / (n * alpha)))


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact binomial confidence interval for k successes in n trials."""
    from scipy.stats import beta  # scipy comes with scikit-learn

    if n <= 0:
        return (0.0, 1.0)
    a = (1.0 - confidence) / 2.0
    lo = 0.0 if k == 0 else float(beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1.0 - a, k + 1, n - k))
    return lo, hi


def rate_upper_bound(halted: int, episodes: int, confidence: float = 0.95) -> float:
    """One-sided upper confidence bound on the false-halt rate of a threshold set on
    `episodes` clean episodes of which `halted` exceed it.

    A threshold at the r-th smallest of n clean maxima leaves a new clean episode above it with
    a probability distributed as Beta(n + 1 - r, r) over calibration sets (exchangeable
    episodes), which is the Clopper-Pearson bound for n - r = `halted` of n: so the bound holds
    for the deployed threshold itself, not only on average over fits. Episodes that chose the
    detector must not be among the n (the choice would bias them).
    """
    if episodes <= 0:
        return 1.0
    return clopper_pearson(halted, episodes, 1.0 - 2.0 * (1.0 - confidence))[1]
