"""The exact m-nearest search: brute force's answer, ties to the lowest index, any batch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rlguard.monitor.nearest import CentroidSearch, _f32_tolerance, exact_sq
from rlguard.monitor.partition import Partition

PARTITIONS = Path(__file__).resolve().parents[2] / "monitor" / "partitions"


def _brute(search: CentroidSearch, Z: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Every centroid's direct distance; the m smallest, ties to the lowest index."""
    d2 = np.stack([exact_sq(Z, np.broadcast_to(c, Z.shape)) for c in search.centroids], axis=1)
    order = np.lexsort((np.broadcast_to(np.arange(search.k), d2.shape), d2), axis=1)[:, :m]
    return order, np.take_along_axis(d2, order, axis=1)


def _hard_rows(p: Partition, rng: np.random.Generator) -> np.ndarray:
    """Clean-like rows, exact centroids, midpoints of centroid pairs (exact ties), far rows."""
    c = p.centroids
    near = c[rng.integers(0, p.k, 300)] + 0.05 * rng.normal(size=(300, c.shape[1]))
    exact = c[rng.integers(0, p.k, 100)]
    a, b = c[rng.integers(0, p.k, 200)], c[rng.integers(0, p.k, 200)]
    mids = 0.5 * (a + b)
    far = 50.0 * rng.normal(size=(50, c.shape[1]))
    huge = 1e16 * rng.normal(size=(10, c.shape[1]))  # beyond float32's safe range
    return np.vstack([near, exact, mids, far, huge])


@pytest.mark.parametrize("domain", ["acrobot", "grid", "cartpole"])
@pytest.mark.parametrize("m", [1, 3])
def test_batch_and_one_row_equal_brute_force_on_shipped_partitions(domain: str, m: int) -> None:
    p = Partition.load(PARTITIONS / f"{domain}.npz")
    Z = _hard_rows(p, np.random.default_rng(0))
    want_idx, want_d2 = _brute(p.search, Z, min(m, p.k))
    idx, d2 = p.search.many(Z, m)
    np.testing.assert_array_equal(idx, want_idx)
    np.testing.assert_array_equal(d2, want_d2)
    # Without the huge rows every row is float32-safe (the batch's one-reduction check).
    safe_idx, safe_d2 = p.search.many(Z[:-10], m)
    np.testing.assert_array_equal(safe_idx, want_idx[:-10])
    np.testing.assert_array_equal(safe_d2, want_d2[:-10])
    for i in range(0, len(Z), 7):
        j_one, d2_one = p.search.one(Z[i], m)
        assert j_one == idx[i].tolist()
        assert d2_one == d2[i].tolist()


def test_ties_go_to_the_lowest_index() -> None:
    # Integer centroids: the midpoints and lattice points are equidistant from several.
    grid = np.array([[x, y] for x in range(6) for y in range(6)], dtype=np.float64)
    search = CentroidSearch(grid[::-1].copy())  # index order differs from lexicographic order
    Z = np.array([[0.5, 0.5], [2.5, 3.0], [1.0, 1.0], [4.5, 4.5], [2.5, 2.5]])
    idx, _ = search.many(Z, 4)
    want, _ = _brute(search, Z, 4)
    np.testing.assert_array_equal(idx, want)
    # The four corners around (0.5, 0.5) are tied; the lowest indices come first.
    corners = {int(np.flatnonzero((search.centroids == c).all(axis=1))[0])
               for c in ([0, 0], [0, 1], [1, 0], [1, 1])}
    assert idx[0].tolist() == sorted(corners)


def test_float32_bound_covers_the_observed_error() -> None:
    """The proven bound is above every error of the float32 expanded form seen on hard data."""
    p = Partition.load(PARTITIONS / "acrobot.npz")
    s = p.search
    Z = _hard_rows(p, np.random.default_rng(1))[:-10]  # the float32 rows only
    approx = s.expanded32(Z).astype(np.float64)
    exact = np.stack([exact_sq(Z, np.broadcast_to(c, Z.shape)) for c in s.centroids], axis=1)
    err = np.abs(approx + np.einsum("ij,ij->i", Z, Z)[:, None] - exact)
    bound = _f32_tolerance(s.width) * (np.einsum("ij,ij->i", Z, Z) + 2 * s.c_max)
    assert (err.max(axis=1) < bound).all()
    assert err.max() > 0  # float32 does round: the test would see a bound too small


def test_asking_for_no_nearest_centroid_is_a_clear_error() -> None:
    """m = 0 would index the m-th of nothing in the compiled kernels: refused up front."""
    s = Partition.load(PARTITIONS / "grid.npz").search
    with pytest.raises(ValueError, match="must be >= 1, got 0"):
        s.one(s.centroids[0], 0)
    with pytest.raises(ValueError, match="must be >= 1, got 0"):
        s.many(s.centroids[:3], 0)
