"""Sequential change detectors over the distance stream Gamma^C (eq. 7).

Each distance d_t is first turned into a score x_t using clean reference distances (held out,
not the fitting set, whose distances are biased low):

- `score="zscore"` (default): x_t = (d_t - mu0) / sigma0. Keeps the magnitude: an attacked
  transition far beyond every clean one counts for that much.
- `score="pvalue"`: x_t = -log p_t, p_t = (1 + #{clean >= d_t}) / (n + 1), the empirical tail
  probability: robust to heavy clean tails, but capped at log(n + 1), so a huge jump counts no
  more than the largest clean distance (measured on the authors' CartPole files it detects far
  less than z-scores; kept for comparison).

`mean0` is the mean score on the clean reference. Detectors reset at every episode start; an
alarm halts the episode. `update(d)` serves a live stream, `run(d, episodes)` a recorded one with
the very same arithmetic (it calls `update`).

- CUSUM (Page 1954): S_t = max(0, S_{t-1} + x_t - mean0 - drift), alarm when S_t > h.
- Page-Hinkley: m_t = m_{t-1} + x_t - xbar_t - delta with xbar_t the episode's running mean
  (started from mean0 with `prior_weight` pseudo-observations, so a change right at the start
  of an episode is not absorbed into the mean), M_t = min(0, M_{t-1}, m_t), alarm when
  m_t - M_t > lambda. Unlike CUSUM its reference adapts within the episode.

The default allowance (drift / delta = 5 clean std) targets large jumps: clean Gamma^C is
autocorrelated (a clean episode can stay for many steps in a sparsely clustered region), so a
small allowance lets clean excursions accumulate and forces a high threshold.

Thresholds are calibrated on clean episodes for a target false-halt rate: an episode halts iff
the maximum of its statistic exceeds h, so h is an order statistic of the per-episode maxima.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from monitor.errors import MonitorError
from monitor.rules import calibrate_global_threshold, episode_maxima

__all__ = [
    "SEQUENTIAL_NAMES",
    "CusumDetector",
    "PageHinkleyDetector",
    "SequentialDetector",
    "reference_stats",
    "zscore_detector",
]

_SIGMA_FLOOR = 1e-12  # clean distances can all be 0 (grid): any positive distance is then news
Score = Literal["pvalue", "zscore"]


def reference_stats(clean_distances: ArrayLike) -> tuple[float, float]:
    """(mean, std) of clean distances, std floored so that a constant stream still works."""
    d = np.asarray(clean_distances, dtype=np.float64).ravel()
    if d.size == 0:
        raise MonitorError("no clean distances to take the reference from")
    return float(d.mean()), max(float(d.std()), _SIGMA_FLOOR)


@dataclass
class SequentialDetector(ABC):
    """Common part: score transform, threshold, per-episode reset, stream = batch.

    The clean reference is either the distances themselves (`reference`) or, for z-scores,
    only their mean and std (`reference_mean`, `reference_std`: what a partition file stores).
    """

    reference: NDArray[np.float64] | None = None
    score: Score = "zscore"
    threshold: float = math.inf
    name: str = "sequential"
    reference_mean: float | None = None
    reference_std: float | None = None
    statistic: float = field(default=0.0, init=False)
    mu0: float = field(default=0.0, init=False)
    sigma0: float = field(default=1.0, init=False)
    mean0: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
        if self.score not in ("pvalue", "zscore"):
            msg = f"score must be 'pvalue' or 'zscore', got {self.score!r}"
            raise MonitorError(msg)
        if self.reference is not None:
            ref = np.sort(np.asarray(self.reference, dtype=np.float64).ravel())
            if ref.size == 0 or not np.isfinite(ref).all():
                raise MonitorError("the clean reference must be non-empty and finite")
            self.reference = ref
            self.mu0, self.sigma0 = reference_stats(ref)
            self.mean0 = 0.0
            self.mean0 = float(np.mean([self.transform(v) for v in ref.tolist()]))
        elif self.score == "zscore" and None not in (self.reference_mean, self.reference_std):
            self.mu0 = float(self.reference_mean)  # type: ignore[arg-type]
            self.sigma0 = max(float(self.reference_std), _SIGMA_FLOOR)  # type: ignore[arg-type]
            self.mean0 = 0.0  # the z-scores of the reference average to 0 by construction
        else:
            msg = ("a detector needs the clean reference distances, or for z-scores their mean "
                   "and std")
            raise MonitorError(msg)
        self.reset()

    def transform(self, d: float) -> float:
        """The score x of one distance."""
        if self.score == "zscore":
            return (float(d) - self.mu0) / self.sigma0
        assert self.reference is not None  # p-values always keep their reference
        n = self.reference.size
        at_least = n - int(np.searchsorted(self.reference, d, side="left"))
        return -math.log((1 + at_least) / (n + 1))

    def reset(self) -> None:
        self.statistic = 0.0

    @abstractmethod
    def _step(self, x: float) -> float:
        """The statistic after one more score x (the detector's recursion)."""

    def update(self, d: float) -> bool:
        """Feed one distance; True when the statistic crosses the threshold (alarm)."""
        self.statistic = self._step(self.transform(d))
        return self.statistic > self.threshold

    def run(
        self, distances: ArrayLike, episodes: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """Statistic and alarm per row of a recorded stream, reset at each new episode.

        The statistic is not restarted after an alarm: the first alarm of an episode is the one
        that halts it, and later values are reported for plotting only.
        """
        d = np.asarray(distances, dtype=np.float64).ravel()
        ep = np.asarray(episodes).ravel()
        if ep.shape != d.shape:
            msg = f"{d.size} distances but {ep.size} episode indices"
            raise MonitorError(msg)
        stat = np.empty(d.size, dtype=np.float64)
        alarm = np.empty(d.size, dtype=bool)
        prev = None
        for i, (di, ei) in enumerate(zip(d.tolist(), ep.tolist(), strict=True)):
            if ei != prev:
                self.reset()
                prev = ei
            alarm[i] = self.update(di)
            stat[i] = self.statistic
        self.reset()
        return stat, alarm

    def calibrate(
        self, clean_distances: ArrayLike, clean_episodes: ArrayLike, target_rate: float
    ) -> SequentialDetector:
        """Set the threshold so that at most `target_rate` of these clean episodes halt."""
        self.threshold = math.inf
        stat, _ = self.run(clean_distances, clean_episodes)
        self.threshold = calibrate_global_threshold(
            episode_maxima(stat, clean_episodes), target_rate
        )
        return self


@dataclass
class CusumDetector(SequentialDetector):
    """One-sided CUSUM; `drift` in score units above the clean mean score."""

    drift: float = 5.0
    name: str = "cusum"

    def _step(self, x: float) -> float:
        return max(0.0, self.statistic + x - self.mean0 - self.drift)

    @classmethod
    def from_clean(
        cls,
        clean_distances: ArrayLike,
        clean_episodes: ArrayLike,
        target_rate: float,
        *,
        drift: float = 5.0,
        score: Score = "zscore",
    ) -> CusumDetector:
        det = cls(reference=np.asarray(clean_distances), score=score, drift=drift)
        det.calibrate(clean_distances, clean_episodes, target_rate)
        return det


@dataclass
class PageHinkleyDetector(SequentialDetector):
    """Page-Hinkley with an adaptive running mean; `delta` in score units."""

    delta: float = 5.0
    prior_weight: float = 20.0
    name: str = "page-hinkley"
    _n: int = field(default=0, init=False, repr=False)
    _sum_x: float = field(default=0.0, init=False, repr=False)
    _m: float = field(default=0.0, init=False, repr=False)
    _min_m: float = field(default=0.0, init=False, repr=False)

    def reset(self) -> None:
        self.statistic = 0.0
        self._n = 0
        self._sum_x = 0.0
        self._m = 0.0
        self._min_m = 0.0

    def _step(self, x: float) -> float:
        self._n += 1
        self._sum_x += x
        mean = (self.prior_weight * self.mean0 + self._sum_x) / (self.prior_weight + self._n)
        self._m += x - mean - self.delta
        self._min_m = min(self._min_m, self._m)
        return self._m - self._min_m

    @classmethod
    def from_clean(
        cls,
        clean_distances: ArrayLike,
        clean_episodes: ArrayLike,
        target_rate: float,
        *,
        delta: float = 5.0,
        prior_weight: float = 20.0,
        score: Score = "zscore",
    ) -> PageHinkleyDetector:
        det = cls(
            reference=np.asarray(clean_distances),
            score=score,
            delta=delta,
            prior_weight=prior_weight,
        )
        det.calibrate(clean_distances, clean_episodes, target_rate)
        return det


SEQUENTIAL_NAMES = ("cusum", "page-hinkley")


def zscore_detector(
    name: str,
    mu0: float,
    sigma0: float,
    allowance: float,
    *,
    threshold: float = math.inf,
    prior_weight: float = 20.0,
) -> SequentialDetector:
    """A z-score detector from the clean reference's mean and std (what a partition stores)."""
    stats = {"reference_mean": mu0, "reference_std": sigma0, "threshold": threshold}
    if name == "cusum":
        return CusumDetector(drift=allowance, **stats)
    if name == "page-hinkley":
        return PageHinkleyDetector(delta=allowance, prior_weight=prior_weight, **stats)
    msg = f"unknown sequential detector {name!r}: choose one of {', '.join(SEQUENTIAL_NAMES)}"
    raise MonitorError(msg)
