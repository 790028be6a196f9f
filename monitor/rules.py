"""Alarm rules: map (distance, nearest cluster) to (threshold, alarm), alarm = distance > threshold.

`paper` is eq. 6 (the nearest cluster's mean member distance, Algorithm 2 line 9); `calibrated`
is one global threshold set on held-out clean data for a target false-alarm rate. The
per-cluster quantile and mean + c * std rules are fitted on clean (distance, nearest) pairs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from monitor.errors import PartitionError

if TYPE_CHECKING:
    from monitor.partition import Partition

__all__ = [
    "RULE_NAMES",
    "AlarmRule",
    "GlobalThresholdRule",
    "PaperRadiusRule",
    "PerClusterRule",
    "calibrate_episode_threshold",
    "calibrate_global_threshold",
    "mean_std_rule",
    "per_cluster_quantile_rule",
    "rule_from_partition",
]

RULE_NAMES = ("paper", "calibrated", "mean-std")


class AlarmRule(Protocol):
    """What a detector needs from a rule."""

    name: str

    def apply(
        self, distance: NDArray[np.float64], nearest: NDArray[np.int64]
    ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]: ...


@dataclass(frozen=True, eq=False)
class PerClusterRule:
    """A threshold per cluster: alarm when d > thresholds[nearest]."""

    thresholds: NDArray[np.float64]
    name: str = "per-cluster"

    def apply(
        self, distance: NDArray[np.float64], nearest: NDArray[np.int64]
    ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        thr = self.thresholds[np.asarray(nearest, dtype=np.int64)]
        return thr, np.asarray(distance) > thr


@dataclass(frozen=True, eq=False)
class PaperRadiusRule:
    """Eq. 6 / Algorithm 2: alarm when d > beta_j, the mean member distance of cluster j."""

    radii: NDArray[np.float64]
    name: str = "paper"

    def __post_init__(self) -> None:
        object.__setattr__(self, "radii", np.asarray(self.radii, dtype=np.float64))

    def apply(
        self, distance: NDArray[np.float64], nearest: NDArray[np.int64]
    ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        thr = self.radii[np.asarray(nearest, dtype=np.int64)]
        return thr, np.asarray(distance) > thr


@dataclass(frozen=True)
class GlobalThresholdRule:
    """One threshold for every cluster (the ROC sweep of Section 6.4 varies exactly this)."""

    threshold: float
    name: str = "calibrated"

    def apply(
        self, distance: NDArray[np.float64], nearest: NDArray[np.int64]
    ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        d = np.asarray(distance, dtype=np.float64)
        thr = np.full(d.shape, self.threshold, dtype=np.float64)
        return thr, d > thr


def _check_rate(target: float) -> float:
    t = float(target)
    if not (0.0 <= t < 1.0) or math.isnan(t):
        msg = f"target false-alarm rate must be in [0, 1), got {target}"
        raise PartitionError(msg)
    return t


def calibrate_global_threshold(clean_distances: ArrayLike, target_fpr: float) -> float:
    """Smallest order statistic t of the clean distances with mean(d > t) <= target_fpr.

    With n clean values at most floor(target * n) may exceed t; below 1/n the threshold is the
    clean maximum (the holdout cannot resolve a smaller rate).
    """
    t = _check_rate(target_fpr)
    d = np.sort(np.asarray(clean_distances, dtype=np.float64).ravel())
    if d.size == 0:
        raise PartitionError("cannot calibrate a threshold on zero clean distances")
    if not np.isfinite(d).all():
        raise PartitionError("clean distances contain NaN or inf")
    allowed = math.floor(t * d.size + 1e-9)
    return float(d[d.size - 1 - allowed])


def calibrate_episode_threshold(
    clean_distances: ArrayLike, episodes: ArrayLike, target_rate: float
) -> float:
    """Threshold such that at most `target_rate` of clean episodes hold a distance above it.

    An episode is halted iff its maximum exceeds the threshold, so this is the global rule
    calibrated on per-episode maxima.
    """
    d = np.asarray(clean_distances, dtype=np.float64).ravel()
    ep = np.asarray(episodes).ravel()
    if ep.shape != d.shape:
        msg = f"{d.size} distances but {ep.size} episode indices"
        raise PartitionError(msg)
    return calibrate_global_threshold(episode_maxima(d, ep), target_rate)


def episode_maxima(values: NDArray[np.float64], episodes: ArrayLike) -> NDArray[np.float64]:
    """Maximum of `values` within each episode (episodes in order of first appearance)."""
    ep = np.asarray(episodes).ravel()
    if values.size == 0:
        return np.zeros(0)
    _, first, inverse = np.unique(ep, return_index=True, return_inverse=True)
    out = np.full(len(first), -np.inf)
    np.maximum.at(out, inverse, values)
    return out[np.argsort(np.argsort(first))]


def per_cluster_quantile_rule(
    clean_distances: ArrayLike,
    clean_nearest: ArrayLike,
    n_clusters: int,
    q: float,
    *,
    fallback: float | None = None,
) -> PerClusterRule:
    """Threshold of cluster j = the q-quantile of the clean distances assigned to j.

    Clusters with no clean member get `fallback` (default: the global q-quantile).
    """
    if not 0.0 < q <= 1.0:
        msg = f"quantile must be in (0, 1], got {q}"
        raise PartitionError(msg)
    d = np.asarray(clean_distances, dtype=np.float64).ravel()
    j = np.asarray(clean_nearest, dtype=np.int64).ravel()
    glob = float(np.quantile(d, q)) if fallback is None else float(fallback)
    thr = np.full(int(n_clusters), glob, dtype=np.float64)
    order = np.argsort(j, kind="stable")
    js, ds = j[order], d[order]
    bounds = np.searchsorted(js, np.arange(int(n_clusters) + 1))
    for c in range(int(n_clusters)):
        lo, hi = bounds[c], bounds[c + 1]
        if hi > lo:
            thr[c] = float(np.quantile(ds[lo:hi], q))
    return PerClusterRule(thresholds=thr, name=f"quantile-{q:g}")


def mean_std_rule(partition: Partition, c: float = 3.0) -> PerClusterRule:
    """Threshold of cluster j = beta_j + c * std_j of its members' distances."""
    if partition.radii_std is None:
        raise PartitionError("this partition carries no per-cluster std of member distances")
    thr = partition.radii + float(c) * partition.radii_std
    return PerClusterRule(thresholds=thr, name=f"mean+{c:g}std")


def rule_from_partition(
    partition: Partition, name: str
) -> PaperRadiusRule | PerClusterRule | GlobalThresholdRule:
    """The rule a partition file fully determines: `paper`, `calibrated` or `mean-std`."""
    if name == "paper":
        return PaperRadiusRule(partition.radii)
    if name == "calibrated":
        if partition.calibration is None:
            msg = (
                f"partition {partition.partition_id} has no calibrated threshold; "
                "refit with a clean holdout (rlguard fit --holdout-fraction) or use rule 'paper'"
            )
            raise PartitionError(msg)
        return GlobalThresholdRule(partition.calibration.threshold, name="calibrated")
    if name == "mean-std":
        return mean_std_rule(partition)
    msg = f"unknown rule {name!r}: choose one of {', '.join(RULE_NAMES)}"
    raise PartitionError(msg)
