"""Compiled per-row arithmetic: the exact nearest centroids of one row, the Mahalanobis and
dynamics scores of rows, and all of a detector's base scores of one row in one call.

Every kernel runs the same IEEE operations in the same order for a row whether it is alone or
in a batch (no fast-math: no reassociation, no fused multiply-add), so `score_one` and
`step_scores` agree bit for bit. The direct squared distance is the one `rlguard.monitor.nearest`
defines (`exact_sq`: differences squared and summed column by column in float64).

Compiled with numba, cached on disk (`cache=True`), so a process pays the compilation once per
machine and later only loads it (see docs/performance.md for the figures).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

__all__ = [
    "displacement_row",
    "displacement_rows",
    "dynamics_rows",
    "mahalanobis_rows",
    "nearest_row",
    "p_value_of",
    "p_values_rows",
    "settle_candidates",
    "step_row",
]

_JIT = {"cache": True, "nogil": True, "boundscheck": False}

#: `step_row` output slots: the base scores (NaN where not asked), the detector's p-value,
#: then the m squared distances.
OUT_CENTROID, OUT_MAHALANOBIS, OUT_DYNAMICS, OUT_DISPLACEMENT, OUT_P, OUT_D2 = range(6)
#: The smallest p-value given (`rlguard.monitor.conformal`): -log p stays finite.
P_FLOOR = 1e-300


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
def _insert_sorted(v: float, j: int, q: int, idx: NDArray[np.int64],
                   d2: NDArray[np.float64]) -> None:
    """Put (v, j) at slot q or before it, after the equal values already there."""
    while q > 0 and v < d2[q - 1]:
        d2[q] = d2[q - 1]
        idx[q] = idx[q - 1]
        q -= 1
    d2[q] = v
    idx[q] = j


@njit(**_JIT)
def _smallest(acc: NDArray[np.floating], m: int, idx: NDArray[np.int64],
              d2: NDArray[np.float64]) -> None:
    """The m smallest of acc, smallest first, ties to the lowest index (brute force's order):
    one pass, each value inserted after the equal ones already kept (NaN never displaces)."""
    k = acc.shape[0]
    first = min(m, k)
    for j in range(first):
        _insert_sorted(acc[j], j, j, idx, d2)
    worst = d2[first - 1]
    for j in range(first, k):
        v = acc[j]
        if v < worst:  # rare after the first few: the loop is a load and a compare
            _insert_sorted(v, j, m - 1, idx, d2)
            worst = d2[m - 1]


@njit(**_JIT)
def nearest_row(z: NDArray[np.float64], ct: NDArray[np.float64], m: int,
                idx: NDArray[np.int64], d2: NDArray[np.float64],
                acc: NDArray[np.float64]) -> None:
    """The m nearest centroids of one row by the direct form over all of them (brute force)."""
    _direct_sq(z, ct, acc)
    _smallest(acc, m, idx, d2)


@njit(**_JIT)
def _direct_one(z: NDArray[np.float64], ct: NDArray[np.float64], j: int) -> float:
    """`_direct_sq` of one centroid: the same operations in the same order."""
    d = z[0] - ct[0, j]
    acc = d * d
    for c in range(1, ct.shape[0]):
        d = z[c] - ct[c, j]
        acc += d * d
    return acc


@njit(**_JIT)
def settle_candidates(picked: NDArray[np.int64], values: NDArray[np.floating],
                      runner_up: NDArray[np.floating], Z: NDArray[np.float64],
                      ct: NDArray[np.float64], tol: NDArray[np.float64],
                      idx_out: NDArray[np.int64], d2_out: NDArray[np.float64],
                      acc: NDArray[np.float64]) -> int:
    """The exact m nearest of each row of Z from the m smallest expanded-form values.

    `picked` and `values` (n, m) are a row's m smallest expanded-form values and their
    centroids, `runner_up` the next value (inf when m = k). When it lies beyond the m-th value
    plus the row's rounding bound `tol`, the m picked are the m nearest (monitor.nearest); they
    get their direct distances and brute force's order (distance, then index). Otherwise (a
    near tie, or NaN) the row is searched by brute force. Returns the rows searched so.
    """
    n, m = picked.shape
    brute = 0
    for i in range(n):
        z = Z[i]
        if not runner_up[i] > values[i, m - 1] + tol[i]:
            _direct_sq(z, ct, acc)
            _smallest(acc, m, idx_out[i], d2_out[i])
            brute += 1
            continue
        for q in range(m):  # insertion by (direct distance, index): m is small
            j = picked[i, q]
            v = _direct_one(z, ct, j)
            p = q
            while p > 0 and (v < d2_out[i, p - 1] or (v == d2_out[i, p - 1]
                                                      and j < idx_out[i, p - 1])):
                d2_out[i, p] = d2_out[i, p - 1]
                idx_out[i, p] = idx_out[i, p - 1]
                p -= 1
            d2_out[i, p] = v
            idx_out[i, p] = j
    return brute


@njit(**_JIT)
def p_value_of(v: float, d: float, ref: int, slots: NDArray[np.int64],
               edges: NDArray[np.float64], scores: NDArray[np.float64],
               starts: NDArray[np.int64], strata: NDArray[np.float64]) -> float:
    """`rlguard.monitor.conformal.Reference.p_values` of score v at centroid distance d, by
    reference `ref` of a `conformal.reference_table` (slots, edges, scores, starts, strata).

    The stratum is the number of the reference's edges <= d; its sorted scores are
    `scores[starts[s]:starts[s + 1]]`, standing for `strata[0, s]` clean ones. Up to their
    maximum the conformal p-value, beyond it the exponential tail of scale `strata[1, s]`,
    both clipped to [P_FLOOR, 1] (libm's exp).
    """
    first, lo, hi = slots[ref, 0], slots[ref, 0], slots[ref, 1]
    while lo < hi:  # bisect_right: NaN goes to the last stratum, as numpy's searchsorted
        mid = (lo + hi) // 2
        if d < edges[mid]:
            hi = mid
        else:
            lo = mid + 1
    s = slots[ref, 2] + lo - first
    a, b = starts[s], starts[s + 1]
    n = strata[0, s]
    top = scores[b - 1]
    if v > top:
        p = math.exp(-(v - top) / strata[1, s]) / (n + 1.0)
    else:
        m = b - a
        left, right = a, b  # bisect_left: the first reference score >= v
        while left < right:
            mid = (left + right) // 2
            if scores[mid] < v:
                left = mid + 1
            else:
                right = mid
        p = (1.0 + n * ((m - (left - a)) / m)) / (n + 1.0)
    return min(max(p, P_FLOOR), 1.0)


@njit(**_JIT)
def p_values_rows(x: NDArray[np.float64], d: NDArray[np.float64], slots: NDArray[np.int64],
                  edges: NDArray[np.float64], scores: NDArray[np.float64],
                  starts: NDArray[np.int64], strata: NDArray[np.float64],
                  out: NDArray[np.float64]) -> None:
    """`p_value_of` each score x at distance d by the table's first reference."""
    for i in range(x.shape[0]):
        out[i] = p_value_of(x[i], d[i], 0, slots, edges, scores, starts, strata)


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
def displacement_row(x: NDArray[np.float64], moves: NDArray[np.float64],
                     scale: NDArray[np.float64], tol: NDArray[np.float64], n: int, na: int,
                     lattice: NDArray[np.float64]) -> float:
    """How far a row is from the environment's lattice, in `scale` units, each column's
    difference less its rounding tolerance `tol` (raw units) first, at least 0.

    The squared distance from s' - s to the nearest of `moves` (squares summed dimension by
    dimension), plus, for each state dimension c on a lattice (origin lattice[0, c], spacing
    lattice[1, c] > 0), the squared distances of s_c and s'_c to the nearest lattice point.
    `scale` and `tol` hold the s' - s columns, then each state dimension; `na` is the action's
    width in the row."""
    best = np.inf
    for j in range(moves.shape[0]):
        acc = 0.0
        for c in range(n):
            d = (x[n + na + c] - x[c]) - moves[j, c]
            v = max(0.0, abs(d) - tol[c]) / scale[c]
            acc += v * v
        best = min(best, acc)
    for c in range(n):
        step = lattice[1, c]
        if step > 0.0:
            for col in (c, n + na + c):
                q = (x[col] - lattice[0, c]) / step
                v = max(0.0, abs(q - np.round(q)) * step - tol[n + c]) / scale[n + c]
                best += v * v
    return math.sqrt(best)


@njit(**_JIT)
def displacement_rows(X: NDArray[np.float64], moves: NDArray[np.float64],
                      scale: NDArray[np.float64], tol: NDArray[np.float64], n: int, na: int,
                      lattice: NDArray[np.float64], out: NDArray[np.float64]) -> None:
    for i in range(X.shape[0]):
        out[i] = displacement_row(X[i], moves, scale, tol, n, na, lattice)


#: Rows the dynamics kernel takes at a time: its inner loops run across them (SIMD), each
#: row's own operations staying in the order a single row has. 256, not 32: the inner loops
#: run 4 times longer between the weight loads (25k-row batches ~30% faster; one 64-row block
#: of the node is one pass either way).
DYNAMICS_BLOCK = 256

# -- tanh ---------------------------------------------------------------------------------------
# libm's tanh is a call per value (numba has no vector tanh without Intel's SVML): 5 members'
# hidden layers make 640 calls a row, most of a dynamics step. `_tanh` is plain arithmetic
# instead, so a layer's values go through it in SIMD lanes: within 4 ulp of libm's (3.3e-16
# at most, measured over 10^6 values from 1e-300 to 25; tests/unit/test_monitor_kernels.py),
# NaN kept, +-0 kept, the same value for a row alone and in a batch.
#   tanh(a) = -(e^(-2a) - 1) / (e^(-2a) + 1), a = |x| (at most 20: tanh is 1 in float64 from
#   19.06), e^y - 1 = 2^k (p - 1) + (2^k - 1) for y = k ln2 + r, |r| <= ln2 / 2 (Cody-Waite
#   reduction, fdlibm's split of ln2), p - 1 by its Taylor series to r^13 (error < 2e-16).
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.44269504088896338700e00
_ROUND = 6755399441055744.0  # 1.5 x 2^52: (y + _ROUND) - _ROUND rounds y to an integer
_C1, _C2, _C3, _C4, _C5, _C6, _C7 = (1.0, 1.0 / 2, 1.0 / 6, 1.0 / 24, 1.0 / 120, 1.0 / 720,
                                     1.0 / 5040)
_C8, _C9, _C10, _C11, _C12, _C13 = (1.0 / 40320, 1.0 / 362880, 1.0 / 3628800, 1.0 / 39916800,
                                    1.0 / 479001600, 1.0 / 6227020800)
# The helpers divide only by em1 + 2 >= 1: numpy's error model (no zero check, which would
# stop the loops from vectorising).
_TANH_JIT = {**_JIT, "error_model": "numpy"}


@njit(inline="always", **_TANH_JIT)
def _tanh(v: float) -> float:
    a = abs(v)
    a = a if a <= 20.0 else 20.0  # NaN too: every lane stays finite, NaN is put back below
    y = -2.0 * a
    kf = (y * _INV_LN2 + _ROUND) - _ROUND
    r = (y - kf * _LN2_HI) - kf * _LN2_LO
    pm1 = r * (_C1 + r * (_C2 + r * (_C3 + r * (_C4 + r * (_C5 + r * (_C6 + r * (
        _C7 + r * (_C8 + r * (_C9 + r * (_C10 + r * (_C11 + r * (_C12 + r * _C13))))))))))))
    k = np.int64(-kf)  # 0 .. 58: 2^-k from its bits, exactly
    s = ((0.5 if k & 1 else 1.0) * (0.25 if k & 2 else 1.0) * (0.0625 if k & 4 else 1.0)
         * (2.0**-8 if k & 8 else 1.0) * (2.0**-16 if k & 16 else 1.0)
         * (2.0**-32 if k & 32 else 1.0))
    em1 = s * pm1 + (s - 1.0)
    z = (0.0 - em1) / (em1 + 2.0)
    return math.copysign(z, v) if v == v else v


@njit(**_TANH_JIT)
def tanh_into(h: NDArray[np.float64], g: NDArray[np.float64], bias: NDArray[np.float64],
              cols: int) -> None:
    """h[c] = tanh(g[c] + bias[c]) for c < cols (one row's hidden layer)."""
    for c in range(cols):
        h[c] = _tanh(g[c] + bias[c])


@njit(**_TANH_JIT)
def _tanh_block(H: NDArray[np.float64], G: NDArray[np.float64], bias: NDArray[np.float64],
                cols: int, count: int) -> None:
    """H[c, b] = tanh(G[c, b] + bias[c]) for c < cols, b < count (a block's hidden layer)."""
    for c in range(cols):
        bc = bias[c]
        for b in range(count):
            H[c, b] = _tanh(G[c, b] + bc)


@njit(**_JIT)
def _forward_block(X: NDArray[np.float64], start: int, count: int,
                   params: NDArray[np.float64], layout: NDArray[np.int64], off: int,
                   H: NDArray[np.float64], G: NDArray[np.float64]) -> None:
    """One member's layers (its weights from params[off]) for rows start..start+count of X;
    the output is left in H[:n, :count]. For each row: h_c = sum_r h_r W_rc summed from r = 0
    up, then + b_c, then tanh (`_tanh`; not after the last layer)."""
    n_in = layout[0]
    layers = layout[2]
    for i in range(n_in):
        mean = params[i]
        std = params[n_in + i]
        for b in range(count):
            H[i, b] = (X[start + b, i] - mean) / std
    for layer in range(layers):
        rows = layout[4 + 2 * layer]
        cols = layout[5 + 2 * layer]
        W = params[off : off + rows * cols].reshape((rows, cols))
        bias = params[off + rows * cols : off + rows * cols + cols]
        off += rows * cols + cols
        # Four outputs by four inputs a pass over the block's rows: each pass loads 4 input
        # rows and updates 4 output rows with 16 weights held in registers, a sixteenth of
        # the passes (and of their loop set-up, most of a 64-row block's time) of one input
        # for one output. Every output's sum keeps its order (r = 0, 1, 2, ...).
        c = 0
        while c + 3 < cols:
            g0, g1, g2, g3 = G[c], G[c + 1], G[c + 2], G[c + 3]
            w = W[0]
            a0, a1, a2, a3 = w[c], w[c + 1], w[c + 2], w[c + 3]
            h = H[0]
            for b in range(count):
                x = h[b]
                g0[b] = x * a0
                g1[b] = x * a1
                g2[b] = x * a2
                g3[b] = x * a3
            r = 1
            while r + 3 < rows:
                p, q, s, t = W[r], W[r + 1], W[r + 2], W[r + 3]
                p0, p1, p2, p3 = p[c], p[c + 1], p[c + 2], p[c + 3]
                q0, q1, q2, q3 = q[c], q[c + 1], q[c + 2], q[c + 3]
                s0, s1, s2, s3 = s[c], s[c + 1], s[c + 2], s[c + 3]
                t0, t1, t2, t3 = t[c], t[c + 1], t[c + 2], t[c + 3]
                h1, h2, h3, h4 = H[r], H[r + 1], H[r + 2], H[r + 3]
                for b in range(count):
                    x1, x2, x3, x4 = h1[b], h2[b], h3[b], h4[b]
                    g0[b] = (((g0[b] + x1 * p0) + x2 * q0) + x3 * s0) + x4 * t0
                    g1[b] = (((g1[b] + x1 * p1) + x2 * q1) + x3 * s1) + x4 * t1
                    g2[b] = (((g2[b] + x1 * p2) + x2 * q2) + x3 * s2) + x4 * t2
                    g3[b] = (((g3[b] + x1 * p3) + x2 * q3) + x3 * s3) + x4 * t3
                r += 4
            while r < rows:
                p = W[r]
                p0, p1, p2, p3 = p[c], p[c + 1], p[c + 2], p[c + 3]
                h = H[r]
                for b in range(count):
                    x = h[b]
                    g0[b] += x * p0
                    g1[b] += x * p1
                    g2[b] += x * p2
                    g3[b] += x * p3
                r += 1
            c += 4
        while c < cols:  # the last few outputs (an output layer of 6): one at a time
            g0 = G[c]
            a0 = W[0, c]
            h = H[0]
            for b in range(count):
                g0[b] = h[b] * a0
            r = 1
            while r + 3 < rows:
                p0, q0, s0, t0 = W[r, c], W[r + 1, c], W[r + 2, c], W[r + 3, c]
                h1, h2, h3, h4 = H[r], H[r + 1], H[r + 2], H[r + 3]
                for b in range(count):
                    g0[b] = (((g0[b] + h1[b] * p0) + h2[b] * q0) + h3[b] * s0) + h4[b] * t0
                r += 4
            while r < rows:
                p0 = W[r, c]
                h = H[r]
                for b in range(count):
                    g0[b] += h[b] * p0
                r += 1
            c += 1
        if layer == layers - 1:
            for c in range(cols):
                bc = bias[c]
                for b in range(count):
                    H[c, b] = G[c, b] + bc
        else:
            _tanh_block(H, G, bias, cols, count)


@njit(**_JIT)
def _forward_one(x: NDArray[np.float64], params: NDArray[np.float64],
                 layout: NDArray[np.int64], off: int, h: NDArray[np.float64],
                 g: NDArray[np.float64]) -> NDArray[np.float64]:
    """`_forward_block` for one row, the same operations per output, the loop over outputs
    innermost (SIMD across a layer's outputs rather than across rows). Returns h[:n]."""
    n_in = layout[0]
    layers = layout[2]
    for i in range(n_in):
        h[i] = (x[i] - params[i]) / params[n_in + i]
    for layer in range(layers):
        rows = layout[4 + 2 * layer]
        cols = layout[5 + 2 * layer]
        W = params[off : off + rows * cols].reshape((rows, cols))  # views: no index wrap-around
        bias = params[off + rows * cols : off + rows * cols + cols]
        off += rows * cols + cols
        h0 = h[0]
        w0 = W[0]
        for c in range(cols):
            g[c] = h0 * w0[c]
        # Four inputs a pass over the outputs: each output's sum keeps its order (r = 1, 2,
        # 3, ...), with a quarter of the passes' overhead (the loop over c is the SIMD one).
        r = 1
        while r + 3 < rows:
            h1, h2, h3, h4 = h[r], h[r + 1], h[r + 2], h[r + 3]
            w1, w2, w3, w4 = W[r], W[r + 1], W[r + 2], W[r + 3]
            for c in range(cols):
                g[c] = (((g[c] + h1 * w1[c]) + h2 * w2[c]) + h3 * w3[c]) + h4 * w4[c]
            r += 4
        while r < rows:
            hr = h[r]
            wr = W[r]
            for c in range(cols):
                g[c] += hr * wr[c]
            r += 1
        if layer == layers - 1:
            for c in range(cols):
                h[c] = g[c] + bias[c]
        else:
            tanh_into(h, g, bias, cols)
    return h[: layout[1]]


@njit(**_JIT)
def _dynamics_score(x: NDArray[np.float64], P: NDArray[np.float64], b: int,
                    params: NDArray[np.float64], layout: NDArray[np.int64],
                    cluster_sq: NDArray[np.float64], cand: NDArray[np.int64],
                    m: int) -> float:
    """One row's score from its members' outputs P[j, :, b] (P has members + 2 planes; the
    last two take the squared residuals and the spread).

    mean_c = (sum_j P_jc, j = 0 up) / M; r_c = (target_c - mean_c) / residual_std_c;
    spread_c = (sum_j (P_jc - mean_c)^2) / M * (M / (M - 1)) / residual_std_c^2 (0 for one
    member); score = sqrt(sum_c r_c^2 / (1 + spread_c)), or with cluster scales the min over
    the m candidates j of sum_c r_c^2 / (scale_jc^2 + spread_c) under the root.
    """
    n_in = layout[0]
    n = layout[1]
    members = layout[3]
    o = 2 * n_in
    for c in range(n):
        acc = P[0, c, b]
        for j in range(1, members):
            acc = acc + P[j, c, b]
        mean = acc / members
        rs = params[o + 2 * n + c]
        target = (x[n_in + c] - x[c] - params[o + c]) / params[o + n + c]
        resid = (target - mean) / rs
        P[members, c, b] = resid * resid
        if members == 1:
            P[members + 1, c, b] = 0.0
        else:
            dev = P[0, c, b] - mean
            acc = dev * dev
            for j in range(1, members):
                dev = P[j, c, b] - mean
                acc = acc + dev * dev
            P[members + 1, c, b] = acc / members * (members / (members - 1)) / (rs * rs)
    if m == 0:
        sq = 0.0
        for c in range(n):
            v = P[members, c, b] / (1.0 + P[members + 1, c, b])
            sq = v if c == 0 else sq + v
        return math.sqrt(sq)
    best = np.inf
    for q in range(m):
        j = cand[q]
        sq = 0.0
        for c in range(n):
            v = P[members, c, b] / (cluster_sq[j, c] + P[members + 1, c, b])
            sq = v if c == 0 else sq + v
        if q == 0 or sq < best:
            best = sq
    return math.sqrt(best)


@njit(**_JIT)
def dynamics_rows(X: NDArray[np.float64], params: NDArray[np.float64],
                  layout: NDArray[np.int64], cluster_sq: NDArray[np.float64],
                  cand: NDArray[np.int64], m: int, H: NDArray[np.float64],
                  G: NDArray[np.float64], P: NDArray[np.float64],
                  out: NDArray[np.float64]) -> None:
    """The dynamics score of every row of X, DYNAMICS_BLOCK rows at a time.

    `params`, `layout` and `cluster_sq` are `DynamicsScore.kernel_args()`: params [in_mean,
    in_std, out_mean, out_std, residual_std, then per member W_0 (row-major), b_0, W_1, b_1,
    ...], layout [n_in, n, layers, members, rows_0, cols_0, rows_1, cols_1, ...], cluster_sq
    the squared cluster scales (k, n). `cand` (rows, >= m) holds each row's nearest clusters,
    m of them read (0: the global scale). H, G: (widest layer, block); P: (members + 2, n,
    block).
    """
    block = H.shape[1]
    n_in = layout[0]
    n = layout[1]
    members = layout[3]
    stride = (params.shape[0] - 2 * n_in - 3 * n) // members
    for start in range(0, X.shape[0], block):
        count = min(block, X.shape[0] - start)
        for j in range(members):
            _forward_block(X, start, count, params, layout, 2 * n_in + 3 * n + j * stride, H, G)
            for c in range(n):
                for b in range(count):
                    P[j, c, b] = H[c, b]
        for b in range(count):
            out[start + b] = _dynamics_score(X[start + b], P, b, params, layout, cluster_sq,
                                             cand[start + b], m)


@njit(**_JIT)
def step_row(x: NDArray[np.float64], scale: NDArray[np.float64], ct: NDArray[np.float64],
             means: NDArray[np.float64], whiten: NDArray[np.float64],
             dyn_params: NDArray[np.float64], dyn_layout: NDArray[np.int64],
             cluster_sq: NDArray[np.float64], moves: NDArray[np.float64],
             shift_scale: NDArray[np.float64], shift_tol: NDArray[np.float64],
             lattice: NDArray[np.float64], ref_slots: NDArray[np.int64],
             ref_edges: NDArray[np.float64], ref_scores: NDArray[np.float64],
             ref_starts: NDArray[np.int64], ref_strata: NDArray[np.float64],
             flags: NDArray[np.int64], work: NDArray[np.float64], P: NDArray[np.float64],
             idx: NDArray[np.int64], out: NDArray[np.float64]) -> None:
    """One row's scaling, m nearest centroids, the asked base scores and the detector's
    p-value, in one call (a call's dispatch costs more than a p-value or the displacement).

    `scale` is (2, width): mean and std; `flags` [m, scaled, Mahalanobis candidates (0: not
    asked), dynamics asked, dynamics cluster candidates (0: the global scale), displacement
    asked, its state width n and action width na, then the out slot of each score the
    detector pools], each candidate count at most m; `moves`, `shift_scale`, `shift_tol` and
    `lattice` are `displacement_row`'s; the `ref_` arrays a `conformal.reference_table` of the
    pooled scores' references, in the order of their slots; `work` holds k + width + 2 x the
    widest dynamics layer, P (members + 2, n, 1); `out` (OUT_D2 + m) gets the scores, the
    p-value (NaN when a score or the distance is not finite) and the m squared distances,
    `idx` the m nearest. The p-value of several scores is Bonferroni's, min(1, count x the
    smallest).
    """
    w, k = ct.shape
    m = flags[0]
    acc = work[:k]
    z = work[k : k + w]
    for c in range(w):
        z[c] = (x[c] - scale[0, c]) / scale[1, c] if flags[1] else x[c]
    nearest_row(z, ct, m, idx, out[OUT_D2 : OUT_D2 + m], acc)
    out[OUT_MAHALANOBIS] = (_mahalanobis_row(z, idx, flags[2], means, whiten) if flags[2]
                            else np.nan)
    if flags[3]:
        half = (work.shape[0] - k - w) // 2
        h = work[k + w : k + w + half]
        g = work[k + w + half : k + w + 2 * half]
        n_in = dyn_layout[0]
        n = dyn_layout[1]
        members = dyn_layout[3]
        stride = (dyn_params.shape[0] - 2 * n_in - 3 * n) // members
        for j in range(members):
            y = _forward_one(x, dyn_params, dyn_layout, 2 * n_in + 3 * n + j * stride, h, g)
            for c in range(n):
                P[j, c, 0] = y[c]
        out[OUT_DYNAMICS] = _dynamics_score(x, P, 0, dyn_params, dyn_layout, cluster_sq, idx,
                                            flags[4])
    else:
        out[OUT_DYNAMICS] = np.nan
    out[OUT_DISPLACEMENT] = (displacement_row(x, moves, shift_scale, shift_tol, flags[6],
                                              flags[7], lattice) if flags[5] else np.nan)
    dist = math.sqrt(out[OUT_D2])
    out[OUT_CENTROID] = dist
    pooled = ref_slots.shape[0]
    finite = math.isfinite(dist)
    p = 1.0
    for ref in range(pooled):
        v = out[flags[8 + ref]]
        finite = finite and math.isfinite(v)
        p_ref = p_value_of(v, dist, ref, ref_slots, ref_edges, ref_scores, ref_starts,
                           ref_strata)
        p = p_ref if ref == 0 else min(p, p_ref)
    if pooled > 1:
        p = min(1.0, pooled * p)
    out[OUT_P] = p if finite else np.nan
