"""Lloyd's k-means from k-means++ seeds: the clustering behind every partition.

scikit-learn's `kmeans_plusplus` picks the seeds (the ones its `KMeans` starts from with the
same `random_state`). The iterations are ours, because the assignment is where the time goes:
each block of rows is assigned by one float32 GEMM of `[z, 1]` against `[[-2 c^T], [|c|^2]]`
(the candidate form of `monitor.nearest`, without its exact re-check: an assignment that a
rounding tie flips moves the inertia by nothing measurable, and the partition re-assigns every
row exactly afterwards), and the centres are updated by weighted bincounts. scikit-learn runs
the same iteration in float64 through a chunked Cython loop, 2-3x slower at k = 1024 on one
thread (docs/performance.md).

Blocks are assigned by one thread per core, BLAS held to one thread each: OpenBLAS's own
threads on these small products run 10x slower on a shared 2-core box, not faster.

It stops as scikit-learn's Lloyd does: when no label changes, or when the centres' squared
shifts sum to at most 1e-4 of the mean feature variance. A cluster left empty is moved onto the
row farthest from its own centre, as scikit-learn relocates them.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numpy.typing import NDArray

__all__ = ["kmeans"]

_BLOCK_ROWS = 512  # a (512 x 1024) float32 block of candidates is 2 MB
_F32_SAFE = 1e15  # beyond this, float32 products could overflow: assign in float64
_TOL = 1e-4


def kmeans(
    X: NDArray[np.float64],
    k: int,
    *,
    weights: NDArray[np.float64] | None = None,
    seed: int = 0,
    n_init: int = 1,
    max_iter: int = 300,
    threads: int | None = None,
) -> tuple[NDArray[np.float64], float, int]:
    """(centroids, weighted inertia as the assignment saw it, iterations) of the best of
    `n_init` runs, each from its own k-means++ seeds (`seed`, `seed + 1`, ...); `threads`
    assign blocks at once (default: one per core)."""
    if not 1 <= k <= len(X):
        msg = f"k-means needs 1 <= k <= rows, got k={k} for {len(X)} rows"
        raise ValueError(msg)
    from threadpoolctl import threadpool_limits

    w = np.ones(len(X)) if weights is None else np.asarray(weights, dtype=np.float64)
    best: tuple[NDArray[np.float64], float, int] | None = None
    workers = max(1, min(threads or _cores(), len(X) // _BLOCK_ROWS))
    with ThreadPoolExecutor(workers) as pool, threadpool_limits(limits=1, user_api="blas"):
        for run in range(max(1, n_init)):
            result = _lloyd(X, w, _seeds(X, w, k, seed + run), max_iter, pool, workers)
            if best is None or result[1] < best[1]:
                best = result
    assert best is not None
    return best


def _cores() -> int:
    """Cores this process may run on (the affinity mask where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _seeds(X: NDArray[np.float64], w: NDArray[np.float64], k: int, seed: int
           ) -> NDArray[np.float64]:
    from sklearn.cluster import kmeans_plusplus  # the import costs ~0.5 s; only fitting needs it

    centers, _ = kmeans_plusplus(X, k, sample_weight=w, random_state=seed)
    return np.asarray(centers, dtype=np.float64)


def _assign(X_aug: NDArray[np.floating], C: NDArray[np.float64], labels: NDArray[np.int64],
            cost: NDArray[np.float64], pool: ThreadPoolExecutor, workers: int) -> None:
    """labels[i] = argmin_j |c_j|^2 - 2 x_i.c_j and cost[i] the value (|x_i|^2 left out)."""
    B = np.vstack([-2.0 * C.T, np.einsum("ij,ij->i", C, C)[None, :]]).astype(X_aug.dtype)
    rows = np.arange(min(_BLOCK_ROWS, len(X_aug)))

    def blocks(first: int) -> None:
        for start in range(first * _BLOCK_ROWS, len(X_aug), workers * _BLOCK_ROWS):
            block = X_aug[start : start + _BLOCK_ROWS] @ B
            j = block.argmin(axis=1)
            labels[start : start + len(j)] = j
            cost[start : start + len(j)] = block[rows[: len(j)], j]

    for done in pool.map(blocks, range(workers)):
        del done


def _lloyd(X: NDArray[np.float64], w: NDArray[np.float64], C: NDArray[np.float64],
           max_iter: int, pool: ThreadPoolExecutor, workers: int
           ) -> tuple[NDArray[np.float64], float, int]:
    n, width = X.shape
    k = len(C)
    dtype = np.float32 if np.abs(X).max() <= _F32_SAFE else np.float64
    X_aug = np.empty((n, width + 1), dtype=dtype)
    X_aug[:, :width] = X
    X_aug[:, width] = 1.0
    x_sq = np.einsum("ij,ij->i", X, X)
    weighted = X * w[:, None]
    tol = _TOL * float(np.mean(np.var(X, axis=0)))
    labels = np.empty(n, dtype=np.int64)
    previous = np.full(n, -1, dtype=np.int64)
    cost = np.empty(n, dtype=np.float64)
    iterations = 0
    while iterations < max_iter:
        iterations += 1
        _assign(X_aug, C, labels, cost, pool, workers)
        mass = np.bincount(labels, weights=w, minlength=k)
        sums = np.column_stack([np.bincount(labels, weights=weighted[:, c], minlength=k)
                                for c in range(width)])
        empty = np.flatnonzero(mass == 0)
        if empty.size:  # the rows farthest from their centres become the empty clusters' centres
            far = np.argsort(-(cost + x_sq), kind="stable")[: empty.size]
            for j, i in zip(empty, far, strict=False):
                mass[labels[i]] -= w[i]
                sums[labels[i]] -= weighted[i]
                mass[j], sums[j] = w[i], weighted[i]
        new = np.where(mass[:, None] > 0, sums / np.where(mass > 0, mass, 1.0)[:, None], C)
        shift = float(np.sum((new - C) ** 2))
        C = new
        if np.array_equal(labels, previous) or shift <= tol:
            break
        previous, labels = labels, previous
    _assign(X_aug, C, labels, cost, pool, workers)
    inertia = float(np.dot(w, np.maximum(cost + x_sq, 0.0)))
    return C, inertia, iterations
