"""Scoring cost of the monitor's per-transition and batch paths, against scikit-learn's predict.

Prints transitions/s for each path and the ratio to the baseline measured in the same run.
Run: `.venv/bin/python benchmarks/bench_scoring.py [--k 1024] [--rows 25000]`.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
from sklearn.cluster import KMeans

from monitor.detector import Detector
from monitor.features import TransitionLayout
from monitor.partition import fit_partition
from monitor.rules import PaperRadiusRule


def rate(fn: Callable[[], object], n_items: int, repeats: int = 3) -> float:
    """Best-of-`repeats` items per second (the least disturbed run on a shared machine)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return n_items / best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--k", type=int, default=1024)
    parser.add_argument("--rows", type=int, default=25_000)
    parser.add_argument("--single", type=int, default=2_000, help="rows, one at a time")
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    layout = TransitionLayout(state_dim=6)  # Acrobot's width: 14 columns
    X = rng.normal(size=(args.rows, layout.width))
    t0 = time.perf_counter()
    partition = fit_partition(X, args.k, seed=0, env_id="bench", layout=layout, max_iter=50)
    print(f"fit k={partition.k} on {args.rows} x {layout.width}: {time.perf_counter() - t0:.1f} s")
    detector = Detector(partition, PaperRadiusRule(partition.radii))
    kmeans = KMeans(n_clusters=partition.k, n_init=1, max_iter=1).fit(partition.centroids)
    kmeans.cluster_centers_ = partition.centroids.copy()

    queries = rng.normal(size=(args.rows, layout.width))
    few = queries[: args.single]

    base_one = rate(lambda: [kmeans.predict(row[None, :]) for row in few], len(few))
    ours_one = rate(lambda: [detector.score_one(row) for row in few], len(few))
    base_batch = rate(lambda: kmeans.predict(queries), len(queries))
    ours_batch = rate(lambda: detector.score_batch(queries), len(queries))

    print(f"one at a time   sklearn predict {base_one:12,.0f} /s   "
          f"Detector.score_one {ours_one:12,.0f} /s   ratio {ours_one / base_one:6.1f}x")
    print(f"batch of {len(queries):<6} sklearn predict {base_batch:12,.0f} /s   "
          f"Detector.score_batch {ours_batch:10,.0f} /s   ratio {ours_batch / base_batch:6.1f}x")
    same = np.array_equal(kmeans.predict(queries), detector.score_batch(queries).nearest)
    print(f"nearest clusters identical to sklearn: {same}")


if __name__ == "__main__":
    main()
