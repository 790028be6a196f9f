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

#: `step_row` output slots: the scores (NaN where not asked), then the m squared distances.
OUT_MAHALANOBIS, OUT_DYNAMICS, OUT_D2 = 0, 1, 2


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
    """The m smallest of acc, smallest first, ties to the lowest index (brute force's order):
    one pass, each value inserted after the equal ones already kept."""
    filled = 0
    for j in range(acc.shape[0]):
        v = acc[j]
        if filled == m and not v < d2[m - 1]:
            continue
        q = filled if filled < m else m - 1
        while q > 0 and v < d2[q - 1]:
            d2[q] = d2[q - 1]
            idx[q] = idx[q - 1]
            q -= 1
        d2[q] = v
        idx[q] = j
        if filled < m:
            filled += 1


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


#: Rows the dynamics kernel takes at a time: its inner loops run across them (SIMD), each
#: row's own operations staying in the order a single row has.
DYNAMICS_BLOCK = 32


@njit(**_JIT)
def _dynamics_block(X: NDArray[np.float64], start: int, count: int,
                    params: NDArray[np.float64], layout: NDArray[np.int64],
                    H: NDArray[np.float64], G: NDArray[np.float64],
                    out: NDArray[np.float64]) -> None:
    """The residual norm of the forward model for rows start..start+count of X: layers of
    h @ W + b, tanh between them. H and G are (widest layer, >= count) work arrays.

    `params` and `layout` are `DynamicsScore.kernel_args()`: [in_mean, in_std, out_mean,
    out_std, residual_std, W_0 (row-major), b_0, W_1, b_1, ...] and [n_in, n, layers,
    rows_0, cols_0, rows_1, cols_1, ...]. For each row: h_c = sum_r h_r W_rc summed from
    r = 0 up, then + b_c, then tanh (not after the last layer).
    """
    n_in = layout[0]
    n = layout[1]
    layers = layout[2]
    for i in range(n_in):
        mean = params[i]
        std = params[n_in + i]
        for b in range(count):
            H[i, b] = (X[start + b, i] - mean) / std
    off = 2 * n_in + 3 * n
    for layer in range(layers):
        rows = layout[3 + 2 * layer]
        cols = layout[4 + 2 * layer]
        for c in range(cols):
            w0 = params[off + c]
            for b in range(count):
                G[c, b] = H[0, b] * w0
            for r in range(1, rows):
                w = params[off + r * cols + c]
                for b in range(count):
                    G[c, b] += H[r, b] * w
        off += rows * cols
        last = layer == layers - 1
        for c in range(cols):
            bias = params[off + c]
            for b in range(count):
                v = G[c, b] + bias
                H[c, b] = v if last else math.tanh(v)
        off += cols
    o = 2 * n_in
    for b in range(count):
        x = X[start + b]
        sq = 0.0
        for c in range(n):
            target = (x[n_in + c] - x[c] - params[o + c]) / params[o + n + c]
            resid = (target - H[c, b]) / params[o + 2 * n + c]
            sq = resid * resid if c == 0 else sq + resid * resid
        out[start + b] = math.sqrt(sq)


@njit(**_JIT)
def dynamics_rows(X: NDArray[np.float64], params: NDArray[np.float64],
                  layout: NDArray[np.int64], H: NDArray[np.float64], G: NDArray[np.float64],
                  out: NDArray[np.float64]) -> None:
    """`_dynamics_block` over every row, DYNAMICS_BLOCK at a time (H, G: (widest, block))."""
    block = H.shape[1]
    for start in range(0, X.shape[0], block):
        _dynamics_block(X, start, min(block, X.shape[0] - start), params, layout, H, G, out)


@njit(**_JIT)
def step_row(x: NDArray[np.float64], scale: NDArray[np.float64], ct: NDArray[np.float64],
             means: NDArray[np.float64], whiten: NDArray[np.float64],
             dyn_params: NDArray[np.float64], dyn_layout: NDArray[np.int64],
             flags: NDArray[np.int64], work: NDArray[np.float64], idx: NDArray[np.int64],
             out: NDArray[np.float64]) -> None:
    """One row's scaling, m nearest centroids and the asked base scores, in one call.

    `scale` is (2, width): mean and std; `flags` [m, scaled, mahalanobis, dynamics]; `work`
    holds k + width + 2 x the widest dynamics layer; `out` (OUT_D2 + m) gets the scores and
    the m squared distances, `idx` the m nearest.
    """
    w, k = ct.shape
    m = flags[0]
    acc = work[:k]
    z = work[k : k + w]
    for c in range(w):
        z[c] = (x[c] - scale[0, c]) / scale[1, c] if flags[1] else x[c]
    nearest_row(z, ct, m, idx, out[OUT_D2 : OUT_D2 + m], acc)
    out[OUT_MAHALANOBIS] = _mahalanobis_row(z, idx, m, means, whiten) if flags[2] else np.nan
    if flags[3]:
        half = (work.shape[0] - k - w) // 2
        H = work[k + w : k + w + half].reshape((half, 1))
        G = work[k + w + half : k + w + 2 * half].reshape((half, 1))
        _dynamics_block(x.reshape((1, w)), 0, 1, dyn_params, dyn_layout, H, G,
                        out[OUT_DYNAMICS : OUT_DYNAMICS + 1])
    else:
        out[OUT_DYNAMICS] = np.nan
