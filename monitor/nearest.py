"""Exact nearest centroids: cheap candidates from the expanded form, settled by the direct form.

The answer is defined by the direct squared distance `_exact_sq(z, c) = sum((z - c)^2)`, summed
column by column in float64: the m nearest centroids of a row are the m smallest of it, ties to
the lowest index (what a brute-force search returns). That depends on nothing but the row, so
one row and the same row inside any batch give bit-identical results.

Candidates come from the expanded form `a_j = |c_j|^2 - 2 z.c_j` (|z|^2 is the same for every
centroid of a row and is left out). With `T` a bound on |a_j + |z|^2 - _exact_sq(z, c_j)|, every
one of the m nearest satisfies a_j <= a_(m) + 2 T (a_(m) the m-th smallest a). So when the
(m+1)-th smallest a lies beyond a_(m) + 2 T, the m smallest a are the m nearest, and get their
direct distances; otherwise (a near tie: ~0.7% of real Acrobot rows at k = 1024) the row is
searched by brute force (`rlguard.monitor.kernels.settle_candidates`). Batches compute `a` with one
float32 GEMM, `[z, 1, 0...]` times `[[-2 c^T], [|c|^2], [0...]]` (half the memory traffic of
float64, no pass for the norms, depth padded to 16 for sgemm's sake); the bound for
it is `_f32_tolerance` below. One row is searched by the direct form over every centroid
(compiled: `rlguard.monitor.kernels`), which is brute force itself.

float32 bound, u = 2^-24, w = the width, |z| and |c| Euclidean norms: rounding z, -2c and |c|^2
to float32 moves each of the w + 1 products by at most (2u + u^2) of its size; their sum, in any
order, with or without FMA, errs by at most gamma_{w+1} (1 + u)^2 times the sum of their sizes,
gamma_n = n u / (1 - n u), and that sum is at most 2|z||c| + |c|^2 <= |z|^2 + 2|c|^2. So
|a_j - exact| < 1.01 (gamma_{w+1} + 6u)(|z|^2 + 2 max|c|^2), and the direct form's own float64
rounding adds at most 2 (w + 2) 2^-53 times as much. Values beyond 1e15 could overflow float32:
such rows go the float64 way; an absolute term covers products that underflow.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from rlguard.monitor.kernels import nearest_row, settle_candidates

__all__ = ["CentroidSearch", "exact_sq", "nearest_centroid"]

# float64 candidate tolerance on squared distance: ~1e5 times the rounding of the expanded form.
_REL_TOL_F64 = 1e-9
_ABS_TOL_F64 = 1e-300
_U32 = 2.0**-24
_U64 = 2.0**-53
_F32_SAFE = 1e15  # |value| up to this: float32 products and sums of < 1e8 terms stay finite
_CHUNK_ROWS = 512  # a (512 x 1024) float32 block is 2 MB: stays in cache between passes


def _f32_tolerance(width: int) -> float:
    """T / (|z|^2 + 2 max|c|^2) for the float32 expanded form (see the module docstring)."""
    terms = width + 1
    gamma = terms * _U32 / (1.0 - terms * _U32)
    return 1.01 * (gamma + 6.0 * _U32) + 2.0 * (width + 2) * _U64


def _checked_m(m: int, k: int) -> int:
    """How many nearest to find: at least one (the kernels index the m-th), at most k."""
    if m < 1:
        msg = f"the number of nearest centroids must be >= 1, got {m}"
        raise ValueError(msg)
    return min(m, k)


def exact_sq(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Row-wise squared distance, summed column by column in a fixed order."""
    diff = a - b
    acc = diff[:, 0] * diff[:, 0]
    for col in range(1, diff.shape[1]):
        acc += diff[:, col] * diff[:, col]
    return acc


class CentroidSearch:
    """The exact m nearest centroids of rows, with everything per-partition computed once."""

    def __init__(self, centroids: NDArray[np.float64]) -> None:
        self.centroids = np.ascontiguousarray(centroids, dtype=np.float64)
        self.k, self.width = self.centroids.shape
        self.c_norm2 = np.einsum("ij,ij->i", self.centroids, self.centroids)
        self.c_max = float(self.c_norm2.max())
        #: (width, k): the one-row kernel reads each column of every centroid contiguously.
        self.ct = np.ascontiguousarray(self.centroids.T)
        self._neg2_c = -2.0 * self.centroids  # scaling by -2 is exact
        self._neg2_ct = self._neg2_c.T
        self.f32 = bool(np.abs(self.centroids).max() <= _F32_SAFE)
        # [z, 1] @ [[-2 c^T], [|c|^2]]: the norms ride in the GEMM, no extra pass over (n, k).
        # Padded with zero rows to a multiple of 8 (exact: 0 * 0 adds nothing): OpenBLAS's
        # sgemm runs 25% faster at depth 16 than at 15.
        depth = -(-(self.width + 1) // 8) * 8
        self._aug32 = np.zeros((depth, self.k), dtype=np.float32)
        self._aug32[: self.width] = self._neg2_ct
        self._aug32[self.width] = self.c_norm2
        self._tol32 = _f32_tolerance(self.width)
        self._abs32 = (self.width + 4) * 1e-27

    # -- one row ---------------------------------------------------------------------------

    def one(self, z: NDArray[np.float64], m: int = 1) -> tuple[list[int], list[float]]:
        """The m nearest of one row, nearest first, and their squared distances.

        The direct form over every centroid, compiled (`rlguard.monitor.kernels.nearest_row`): at
        k = 1024 it costs less than the expanded form's candidates plus their re-check.
        """
        m = _checked_m(m, self.k)
        idx = np.empty(m, dtype=np.int64)
        d2 = np.empty(m, dtype=np.float64)
        nearest_row(np.ascontiguousarray(z, dtype=np.float64), self.ct, m, idx, d2,
                    np.empty(self.k, dtype=np.float64))
        return idx.tolist(), d2.tolist()

    # -- batches ---------------------------------------------------------------------------

    def many(self, Z: NDArray[np.float64], m: int = 1
             ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """(n, m) nearest indices, nearest first, and their (n, m) squared distances."""
        n = Z.shape[0]
        m = _checked_m(m, self.k)
        idx = np.empty((n, m), dtype=np.int64)
        d2 = np.empty((n, m), dtype=np.float64)
        if n == 0:
            return idx, d2
        if not self.f32:
            safe = np.zeros(n, dtype=bool)
        elif np.abs(Z).max() <= _F32_SAFE:  # the usual case: one reduction, not one a row
            safe = np.ones(n, dtype=bool)
        else:
            safe = np.abs(Z).max(axis=1) <= _F32_SAFE
        for start in range(0, n, _CHUNK_ROWS):
            stop = min(start + _CHUNK_ROWS, n)
            z = Z[start:stop]
            ok = safe[start:stop]
            if ok.all():
                self._chunk(z, m, True, idx[start:stop], d2[start:stop])
                continue
            for use32, rows in ((True, np.flatnonzero(ok)), (False, np.flatnonzero(~ok))):
                if rows.size:
                    i_part = np.empty((rows.size, m), dtype=np.int64)
                    d_part = np.empty((rows.size, m), dtype=np.float64)
                    self._chunk(z[rows], m, use32, i_part, d_part)
                    idx[start + rows] = i_part
                    d2[start + rows] = d_part
        return idx, d2

    def expanded32(self, z: NDArray[np.float64]) -> NDArray[np.float32]:
        """(n, k) float32 `|c_j|^2 - 2 z.c_j`: one GEMM of `[z, 1, 0...]` by the padded block."""
        z_aug = np.zeros((len(z), self._aug32.shape[0]), dtype=np.float32)
        z_aug[:, : self.width] = z
        z_aug[:, self.width] = 1.0
        return z_aug @ self._aug32

    def _chunk(self, z: NDArray[np.float64], m: int, use32: bool,
               idx_out: NDArray[np.int64], d2_out: NDArray[np.float64]) -> None:
        zz = np.einsum("ij,ij->i", z, z)
        if use32:
            approx = self.expanded32(z)
            tol = 2.0 * (self._tol32 * (zz + 2.0 * self.c_max) + self._abs32)
        else:
            approx = z @ self._neg2_ct
            approx += self.c_norm2
            tol = 2.0 * (_REL_TOL_F64 * (zz + self.c_max) + _ABS_TOL_F64)
        # Flat indices into the (rows, k) block (a fresh C array: the view writes through):
        # cheaper than 2-D fancy indexing.
        base = np.arange(len(z)) * approx.shape[1]
        flat = approx.reshape(-1)
        # The m smallest by repeated min passes (numpy's SIMD argmin: a compiled scan of the
        # row is 9x slower), then the runner-up after them; the kernel settles the rest.
        picked = np.empty((len(z), m), dtype=np.int64)
        values = np.empty((len(z), m), dtype=approx.dtype)
        for i in range(m):
            picked[:, i] = approx.argmin(axis=1)
            at = base + picked[:, i]
            values[:, i] = flat[at]
            flat[at] = np.inf
        # The value at argmin, not min: the same value (NaN too: argmin points at the first
        # NaN, min returns one), and numpy's argmin along a row is twice as fast as its min.
        runner_up = (flat[base + approx.argmin(axis=1)] if m < self.k
                     else np.full(len(z), np.inf, dtype=approx.dtype))
        settle_candidates(picked, values, runner_up, z, self.ct, tol, idx_out, d2_out,
                          np.empty(self.k, dtype=np.float64))


def nearest_centroid(
    Z: NDArray[np.float64], centroids: NDArray[np.float64], c_norm2: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Distance to, and index of, the nearest centroid for each row of Z (exact, see above).

    For a one-off search (fitting); a partition keeps its own `CentroidSearch`. `c_norm2` is
    accepted for the callers' convenience and recomputed identically.
    """
    del c_norm2
    search = CentroidSearch(centroids)
    if Z.shape[0] == 1:
        j, d2 = search.one(Z[0])
        return np.array([math.sqrt(d2[0])]), np.array(j, dtype=np.int64)
    idx, d2 = search.many(Z)
    return np.sqrt(d2[:, 0]), idx[:, 0]
