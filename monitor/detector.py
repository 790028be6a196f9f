"""`Detector`: a partition plus an alarm rule, for a live stream or a recorded batch alike.

`score_one` and `score_batch` share one code path, so the same rows give identical verdicts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from monitor.errors import DetectorInputError
from monitor.partition import Partition
from monitor.rules import AlarmRule
from monitor.sequential import SequentialDetector

__all__ = [
    "BatchVerdict",
    "Detector",
    "DetectorInputError",
    "SequentialMonitor",
    "SequentialVerdict",
    "Verdict",
]


@dataclass(frozen=True)
class Verdict:
    """One transition's score: distance to the nearest centroid, its threshold, the alarm."""

    distance: float
    nearest: int
    threshold: float
    alarm: bool


@dataclass(frozen=True, eq=False)
class BatchVerdict:
    """The same four fields as arrays, one entry per row."""

    distance: NDArray[np.float64]
    nearest: NDArray[np.int64]
    threshold: NDArray[np.float64]
    alarm: NDArray[np.bool_]

    def __len__(self) -> int:
        return len(self.distance)

    def __getitem__(self, i: int) -> Verdict:
        return Verdict(
            float(self.distance[i]),
            int(self.nearest[i]),
            float(self.threshold[i]),
            bool(self.alarm[i]),
        )


class Detector:
    """Scores transitions (feature rows in the partition's layout) against a partition."""

    def __init__(self, partition: Partition, rule: AlarmRule) -> None:
        self.partition = partition
        self.rule = rule
        self.width = partition.layout.width

    def _check(self, X: ArrayLike, ndim: int) -> NDArray[np.float64]:
        try:
            arr = np.asarray(X, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            msg = f"transition is not numeric ({exc})"
            raise DetectorInputError(msg) from exc
        if arr.ndim != ndim or arr.shape[-1] != self.width:
            what = "one row" if ndim == 1 else "a (N, width) batch"
            msg = f"expected {what} of width {self.width}, got shape {arr.shape}"
            raise DetectorInputError(msg)
        if not np.isfinite(arr).all():
            bad = np.argwhere(~np.isfinite(np.atleast_2d(arr)))[0].tolist()
            msg = f"transition contains NaN or inf (row {bad[0]}, column {bad[1]})"
            raise DetectorInputError(msg)
        return arr

    def _nearest(self, arr: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        with np.errstate(over="ignore"):
            dist, nearest = self.partition.score_batch(arr)
        if not np.isfinite(dist).all():
            row = int(np.argmax(~np.isfinite(dist)))
            msg = f"distance overflows for row {row}: its values are too large to score"
            raise DetectorInputError(msg)
        return dist, nearest

    def score_batch(self, X: ArrayLike) -> BatchVerdict:
        dist, nearest = self._nearest(self._check(X, 2))
        thr, alarm = self.rule.apply(dist, nearest)
        return BatchVerdict(dist, nearest, thr, alarm)

    def score_one(self, x: ArrayLike) -> Verdict:
        dist, nearest = self._nearest(self._check(x, 1)[None, :])
        thr, alarm = self.rule.apply(dist, nearest)
        return Verdict(float(dist[0]), int(nearest[0]), float(thr[0]), bool(alarm[0]))


@dataclass(frozen=True)
class SequentialVerdict:
    """One transition under a sequential detector: its distance and the detector's statistic."""

    distance: float
    nearest: int
    statistic: float
    threshold: float
    alarm: bool


class SequentialMonitor:
    """A partition plus a sequential detector (CUSUM, Page-Hinkley) over Gamma^C.

    `score_one` feeds one transition of the current episode (call `reset` at each new
    episode); `score_episodes` replays a recorded stream with the same arithmetic.
    """

    def __init__(self, partition: Partition, detector: SequentialDetector) -> None:
        self._check = Detector(partition, _NoRule())._check
        self.partition = partition
        self.detector = detector

    def reset(self) -> None:
        self.detector.reset()

    def score_one(self, x: ArrayLike) -> SequentialVerdict:
        arr = self._check(x, 1)
        dist, nearest = self.partition.score_batch(arr[None, :])
        alarm = self.detector.update(float(dist[0]))
        return SequentialVerdict(
            float(dist[0]),
            int(nearest[0]),
            self.detector.statistic,
            self.detector.threshold,
            alarm,
        )

    def score_episodes(
        self, X: ArrayLike, episodes: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
        """(distance, statistic, alarm) per row, the detector reset at each new episode."""
        arr = self._check(X, 2)
        dist, _ = self.partition.score_batch(arr)
        stat, alarm = self.detector.run(dist, episodes)
        return dist, stat, alarm


class _NoRule:
    name = "none"

    def apply(
        self, distance: NDArray[np.float64], nearest: NDArray[np.int64]
    ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        d = np.asarray(distance)
        return np.full(d.shape, np.inf), np.zeros(d.shape, dtype=bool)
