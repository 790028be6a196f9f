"""Compiled per-row arithmetic: the exact nearest centroids of one row, the Mahalanobis and
dynamics scores of rows, and all of a detector's base scores of one row in one call.

Every kernel runs the same IEEE operations in the same order for a row whether it is alone or
in a batch (no fast-math: no reassociation, no fused multiply-add), so `score_one` and
`step_scores` agree bit for bit. The direct squared distance is the one `monitor.nearest`
defines (`exact_sq`: differences squared and summed column by column in float64).

Compiled with numba, cached on disk (`cache=True`), so a process pays the compilation once per
machine and later only loads it (see docs/performance.md for the figures).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

__all__ = ["dynamics_rows", "mahalanobis_rows", "nearest_row", "step_row"]

_JIT = {"cache": True, "nogil": True, "boundscheck": False}

#: `step_row` output slots (squared distances and scores, NaN where a score is not asked).
OUT_D2, OUT_MAHALANOBIS, OUT_DYNAMICS = 0, 1, 2


@njit(**_JIT)
def _direct_sq(z: NDArray[np.float64], ct: NDArray[np.float64], acc: NDArray[np.float64]) -> None:
    """acc[j] = sum_c (z[c] - ct[c, j])^2 for every centroid j (ct is (width, k))."""
    w, k = ct.shape
    z0 = z[0]
    for j in range(k):
        d = z0 - ct[0, j]
        acc[j] = d * d
    for c in range(1, w):
        zc = z[c]
        for j in range(k):
            d = zc - ct[c, j]
            acc[j] += d * d


@njit(**_JIT)
def _smallest(acc: NDArray[np.float64], m: int, idx: NDArray[np.int64],
              d2: NDArray[np.float64]) -> None:
    """The m smallest of acc, smallest first, ties to the lowest index (brute force's order)."""
    k = acc.shape[0]
    for i in range(m):
        best = -1
        best_v = 0.0
        for j in range(k):
            taken = False
            for q in range(i):
                if idx[q] == j:
                    taken = True
                    break
            if taken:
                continue
            v = acc[j]
            if best < 0 or v < best_v:
                best = j
                best_v = v
        idx[i] = best
        d2[i] = best_v


@njit(**_JIT)
def nearest_row(z: NDArray[np.float64], ct: NDArray[np.float64], m: int,
                idx: NDArray[np.int64], d2: NDArray[np.float64],
                acc: NDArray[np.float64]) -> None:
    """The m nearest centroids of one row by the direct form over all of them (brute force)."""
    _direct_sq(z, ct, acc)
    _smallest(acc, m, idx, d2)


@njit(**_JIT)
def _mahalanobis_row(z: NDArray[np.float64], cand: NDArray[np.int64], m: int,
                     means: NDArray[np.float64], whiten: NDArray[np.float64]) -> float:
    """min over the m candidates j of |whiten_j (z - mean_j)|, sums in a fixed order."""
    w = z.shape[0]
    best = np.inf
    for q in range(m):
        j = cand[q]
        sq = 0.0
        for r in range(w):
            y = whiten[j, r, 0] * (z[0] - means[j, 0])
            for c in range(1, w):
                y += whiten[j, r, c] * (z[c] - means[j, c])
            sq = y * y if r == 0 else sq + y * y
        if q == 0 or sq < best:
            best = sq
    return math.sqrt(best)


@njit(**_JIT)
def mahalanobis_rows(Z: NDArray[np.float64], cand: NDArray[np.int64], m: int,
                     means: NDArray[np.float64], whiten: NDArray[np.float64],
                     out: NDArray[np.float64]) -> None:
    for i in range(Z.shape[0]):
        out[i] = _mahalanobis_row(Z[i], cand[i], m, means, whiten)


@njit(**_JIT)
def _dynamics_row(x: NDArray[np.float64], n_in: int, n: int, in_mean: NDArray[np.float64],
                  in_std: NDArray[np.float64], out_mean: NDArray[np.float64],
                  out_std: NDArray[np.float64], residual_std: NDArray[np.float64],
                  flat_w: NDArray[np.float64], flat_b: NDArray[np.float64],
                  shapes: NDArray[np.int64], h: NDArray[np.float64],
                  g: NDArray[np.float64]) -> float:
    """The residual norm of the forward model: layers of h @ W + b, tanh between them."""
    for i in range(n_in):
        h[i] = (x[i] - in_mean[i]) / in_std[i]
    layers = shapes.shape[0]
    w_off = 0
    b_off = 0
    for layer in range(layers):
        rows = shapes[layer, 0]
        cols = shapes[layer, 1]
        for c in range(cols):
            g[c] = h[0] * flat_w[w_off + c]
        for r in range(1, rows):
            hr = h[r]
            base = w_off + r * cols
            for c in range(cols):
                g[c] += hr * flat_w[base + c]
        last = layer == layers - 1
        for c in range(cols):
            v = g[c] + flat_b[b_off + c]
            h[c] = v if last else math.tanh(v)
        w_off += rows * cols
        b_off += cols
    sq = 0.0
    for c in range(n):
        target = (x[n_in + c] - x[c] - out_mean[c]) / out_std[c]
        resid = (target - h[c]) / residual_std[c]
        sq = resid * resid if c == 0 else sq + resid * resid
    return math.sqrt(sq)


@njit(**_JIT)
def dynamics_rows(X: NDArray[np.float64], n_in: int, n: int, in_mean: NDArray[np.float64],
                  in_std: NDArray[np.float64], out_mean: NDArray[np.float64],
                  out_std: NDArray[np.float64], residual_std: NDArray[np.float64],
                  flat_w: NDArray[np.float64], flat_b: NDArray[np.float64],
                  shapes: NDArray[np.int64], h: NDArray[np.float64], g: NDArray[np.float64],
                  out: NDArray[np.float64]) -> None:
    for i in range(X.shape[0]):
        out[i] = _dynamics_row(X[i], n_in, n, in_mean, in_std, out_mean, out_std,
                               residual_std, flat_w, flat_b, shapes, h, g)


@njit(**_JIT)
def step_row(x: NDArray[np.float64], mean: NDArray[np.float64], std: NDArray[np.float64],
             scaled: bool, ct: NDArray[np.float64], m: int, idx: NDArray[np.int64],
             d2: NDArray[np.float64], acc: NDArray[np.float64], z: NDArray[np.float64],
             maha: bool, means: NDArray[np.float64], whiten: NDArray[np.float64],
             dyn: bool, n_in: int, n: int, in_mean: NDArray[np.float64],
             in_std: NDArray[np.float64], out_mean: NDArray[np.float64],
             out_std: NDArray[np.float64], residual_std: NDArray[np.float64],
             flat_w: NDArray[np.float64], flat_b: NDArray[np.float64],
             shapes: NDArray[np.int64], h: NDArray[np.float64], g: NDArray[np.float64],
             out: NDArray[np.float64]) -> None:
    """One row's scaling, m nearest centroids and the asked base scores, in one call."""
    for c in range(x.shape[0]):
        z[c] = (x[c] - mean[c]) / std[c] if scaled else x[c]
    nearest_row(z, ct, m, idx, d2, acc)
    out[OUT_D2] = d2[0]
    out[OUT_MAHALANOBIS] = _mahalanobis_row(z, idx, m, means, whiten) if maha else np.nan
    out[OUT_DYNAMICS] = (_dynamics_row(x, n_in, n, in_mean, in_std, out_mean, out_std,
                                       residual_std, flat_w, flat_b, shapes, h, g)
                         if dyn else np.nan)
