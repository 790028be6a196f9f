"""faiss-cpu against our search and k-means (issue 10 asked to try it): not a dependency.

Two steps, because faiss is not installed in the project's environment:

    .venv/bin/python benchmarks/faiss_trial.py --dump rows.npz
    python3.11 -m venv /tmp/faiss && /tmp/faiss/bin/pip install faiss-cpu scikit-learn
    /tmp/faiss/bin/python benchmarks/faiss_trial.py --rows rows.npz

The first writes the benchmark's rows (25k real clean Acrobot transitions, scaled), the shipped
partition's centroids, our exact 3 nearest of every row and our timings; the second times
faiss's `IndexFlatL2` (m = 1, 2, 3) and its k-means on one thread, and counts the rows whose
nearest centroids differ from the exact ones. Results: docs/performance.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROWS, K, ITERATIONS = 25_000, 1024, 35


def best(fn: Callable[[], Any], repeats: int = 5) -> tuple[float, Any]:
    out, t_best = None, float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        t_best = min(t_best, time.perf_counter() - t0)
    return t_best, out


def dump(path: Path) -> None:
    """In the project's environment: rows, centroids, exact answers and our own timings."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from run import clean_rows
    from threadpoolctl import threadpool_limits

    from rlguard.monitor.partition import Partition, run_kmeans
    from rlguard.services.demo import shipped_partition

    partition = Partition.load(shipped_partition("acrobot"))
    Z = partition.transform(clean_rows(partition, ROWS, seed=0))
    X = np.random.default_rng(3).normal(size=(ROWS, 14))
    run_kmeans(X[:2048], 8, seed=0)  # scikit-learn's import (~0.5 s) is not the fit's time
    with threadpool_limits(limits=1):
        ours = {m: best(lambda m=m: partition.search.many(Z, m))[0] for m in (1, 3)}
        t_fit = best(lambda: run_kmeans(X, K, seed=0, max_iter=ITERATIONS), 1)[0]
    idx, _ = partition.search.many(Z, 3)
    np.savez(path, Z=Z, C=partition.centroids, idx=idx, X=X, ours_1=ours[1], ours_3=ours[3],
             ours_fit=t_fit)
    print(f"ours, one thread: m=1 {ROWS / ours[1]:,.0f} rows/s, m=3 {ROWS / ours[3]:,.0f} "
          f"rows/s (exact); k-means (run_kmeans: scikit-learn, float32) {t_fit:.2f} s -> {path}")


def trial(path: Path) -> None:
    """In a scratch environment with faiss-cpu: the same rows through faiss, one thread."""
    import faiss  # type: ignore[import-not-found]
    from sklearn.cluster import kmeans_plusplus

    data = np.load(path)
    Z, C, exact, X = data["Z"], data["C"], data["idx"], data["X"]
    faiss.omp_set_num_threads(1)
    index = faiss.IndexFlatL2(C.shape[1])
    index.add(np.ascontiguousarray(C, dtype=np.float32))
    Z32 = np.ascontiguousarray(Z, dtype=np.float32)
    for m in (1, 2, 3):
        t, (_, ids) = best(lambda m=m: index.search(Z32, m))
        differ = int(np.sum(np.any(ids[:, : min(m, 3)] != exact[:, : min(m, 3)], axis=1)))
        print(f"faiss IndexFlatL2 m={m}: {ROWS / t:,.0f} rows/s, {differ} rows differ from "
              f"the exact {m} nearest")
    print(f"ours (from --dump): m=1 {ROWS / float(data['ours_1']):,.0f} rows/s, m=3 "
          f"{ROWS / float(data['ours_3']):,.0f} rows/s")

    def inertia(centroids: np.ndarray) -> float:
        c = centroids.astype(np.float64)
        return float(sum(((X[s:s + 2000, None, :] - c[None]) ** 2).sum(-1).min(1).sum()
                         for s in range(0, len(X), 2000)))

    t0 = time.perf_counter()
    seeds, _ = kmeans_plusplus(X, K, random_state=0)
    t_seeds = time.perf_counter() - t0
    for label, init in (("its own random seeds", None), ("k-means++ seeds", seeds)):
        km = faiss.Kmeans(X.shape[1], K, niter=ITERATIONS, seed=0, verbose=False,
                          max_points_per_centroid=10**6)
        t0 = time.perf_counter()
        km.train(X.astype(np.float32),
                 init_centroids=None if init is None else init.astype(np.float32))
        t = time.perf_counter() - t0
        print(f"faiss k-means from {label}: {t:.2f} s of Lloyd, "
              f"inertia {inertia(km.centroids):,.0f}")
    print(f"k-means++ seeds (scikit-learn): {t_seeds:.2f} s; run_kmeans in all "
          f"(--dump): {float(data['ours_fit']):.2f} s")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--dump", type=Path, help="write the rows (project environment)")
    group.add_argument("--rows", type=Path, help="time faiss on them (faiss environment)")
    args = parser.parse_args()
    if args.dump is not None:
        dump(args.dump)
    else:
        trial(args.rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
