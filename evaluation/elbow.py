"""The elbow analysis of Section 6.5 (Fig. 6, Table 4): k-means distortion vs k over restarts.

Distortion is the k-means inertia: the sum over training rows of the squared distance to the
nearest centroid (scikit-learn's `inertia_`), averaged over random initialisations.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from rlguard.monitor.errors import PartitionError
from rlguard.monitor.partition import run_kmeans

__all__ = ["DEFAULT_ELBOW_KS", "ElbowPoint", "elbow"]

DEFAULT_ELBOW_KS = (8, 16, 32, 64, 128, 256, 512, 1024)


@dataclass(frozen=True)
class ElbowPoint:
    """Distortion at one k: mean and std over `runs` initialisations (the std is ddof=0)."""

    k: int
    mean: float
    std: float
    runs: tuple[float, ...]
    n_distinct: int

    def to_dict(self) -> dict[str, object]:
        return {
            "k": self.k,
            "distortion_mean": self.mean,
            "distortion_std": self.std,
            "runs": list(self.runs),
            "n_distinct": self.n_distinct,
        }


def elbow(
    X: ArrayLike,
    ks: Iterable[int] = DEFAULT_ELBOW_KS,
    *,
    runs: int = 10,
    seed: int = 0,
    max_iter: int = 300,
    on_run: Callable[[int, int], None] | None = None,
) -> list[ElbowPoint]:
    """Distortion vs k, `runs` random initialisations each (seeds seed, seed+1, ...).

    For k at or above the number of distinct rows the distortion is exactly 0 (a centroid per
    distinct row) and no k-means is run.
    """
    arr = np.asarray(X, dtype=np.float64)
    if arr.ndim != 2 or len(arr) == 0:
        msg = f"elbow needs a non-empty (N, width) matrix, got shape {arr.shape}"
        raise PartitionError(msg)
    if runs < 1:
        msg = f"runs must be >= 1, got {runs}"
        raise PartitionError(msg)
    out = []
    for k in ks:
        values = []
        n_distinct = 0
        for r in range(runs):
            _, n_distinct, inertia = run_kmeans(arr, int(k), seed=seed + r, max_iter=max_iter)
            values.append(inertia)
            if on_run is not None:
                on_run(int(k), r)
            if int(k) >= n_distinct:  # deterministic: every run would give 0
                values = [0.0] * runs
                if on_run is not None:
                    for rr in range(r + 1, runs):
                        on_run(int(k), rr)
                break
        out.append(
            ElbowPoint(
                k=int(k),
                mean=float(np.mean(values)),
                std=float(np.std(values)),
                runs=tuple(values),
                n_distinct=n_distinct,
            )
        )
    return out
