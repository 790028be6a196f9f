"""monitor.kmeans: Lloyd's iterations against scikit-learn's, weights, empty clusters, overflow."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from sklearn.cluster import KMeans

from monitor.kmeans import _lloyd, kmeans
from monitor.partition import run_kmeans


def _blobs(n_per: int, centers: np.ndarray, spread: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.vstack([c + spread * rng.normal(size=(n_per, centers.shape[1])) for c in centers])


def test_inertia_matches_scikit_learn_from_the_same_seeds() -> None:
    """Same k-means++ seeds, same stopping rule: the same local optimum, to float32 ties."""
    X = np.random.default_rng(3).normal(size=(3000, 6))
    ours, inertia, _ = kmeans(X, 64, seed=0, max_iter=100)
    sk = KMeans(n_clusters=64, n_init=1, max_iter=100, random_state=0,
                algorithm="lloyd").fit(X)
    assert inertia == pytest.approx(sk.inertia_, rel=1e-3)
    # The same centres up to order: each of ours has one of scikit-learn's within rounding.
    gap = np.sqrt(((ours[:, None, :] - sk.cluster_centers_[None]) ** 2).sum(-1)).min(axis=1)
    assert np.median(gap) < 1e-6


def test_separated_blobs_end_on_their_means() -> None:
    centers = np.array([[0.0, 0.0], [50.0, 0.0], [0.0, 50.0], [50.0, 50.0]])
    X = _blobs(200, centers, 1.0, seed=1)
    C, _, _ = kmeans(X, 4, seed=0)
    order = np.lexsort((C[:, 1], C[:, 0]))
    means = np.array([X[i * 200:(i + 1) * 200].mean(axis=0) for i in range(4)])
    np.testing.assert_allclose(C[order], means[np.lexsort((means[:, 1], means[:, 0]))],
                               atol=1e-9)


def test_weights_are_multiplicities() -> None:
    """k-means on distinct rows weighted by their counts = k-means on the repeated rows."""
    rng = np.random.default_rng(5)
    uniq = rng.normal(size=(400, 3))
    counts = rng.integers(1, 6, size=400)
    repeated = np.repeat(uniq, counts, axis=0)
    _, inertia_weighted, _ = kmeans(uniq, 16, weights=counts.astype(float), seed=2)
    C, inertia_repeated, _ = kmeans(repeated, 16, seed=2)
    # Different seeds are drawn from differently laid-out rows: equal within a percent or two.
    assert inertia_weighted == pytest.approx(inertia_repeated, rel=0.03)
    # And the weighted inertia is what those centres cost on the repeated rows.
    Cw, inertia_w, _ = kmeans(uniq, 16, weights=counts.astype(float), seed=2)
    d2 = ((repeated[:, None, :] - Cw[None]) ** 2).sum(-1).min(axis=1)
    assert inertia_w == pytest.approx(d2.sum(), rel=1e-5)
    del C


def test_an_empty_cluster_moves_to_the_farthest_row() -> None:
    X = np.vstack([np.zeros((50, 2)), np.full((50, 2), 10.0), [[100.0, 100.0]]])
    X[:50] += np.random.default_rng(0).normal(scale=0.1, size=(50, 2))
    # One seed nowhere near any row: it gets no member in the first assignment.
    seeds = np.array([[0.0, 0.0], [10.0, 10.0], [-1e4, -1e4]])
    with ThreadPoolExecutor(1) as pool:
        C, inertia, _ = _lloyd(X, np.ones(len(X)), seeds, 50, pool, 1)
    assert np.any(np.all(np.isclose(C, [100.0, 100.0]), axis=1))  # the outlier has its own
    d2 = ((X[:, None, :] - C[None]) ** 2).sum(-1).min(axis=1)
    assert inertia == pytest.approx(d2.sum(), rel=1e-6)


def test_huge_values_are_assigned_in_float64() -> None:
    """float32 would overflow |c|^2 at 1e20: the assignment must still split the two groups."""
    X = np.vstack([np.full((20, 2), 1e20), np.full((20, 2), 3e20)])
    X += np.random.default_rng(0).normal(scale=1e17, size=X.shape)
    C, inertia, _ = kmeans(X, 2, seed=0)
    assert np.isfinite(inertia)
    np.testing.assert_allclose(np.sort(C[:, 0]), [X[:20, 0].mean(), X[20:, 0].mean()], rtol=1e-9)


def test_bad_k_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="1 <= k <= rows"):
        kmeans(np.zeros((3, 2)), 4)


def test_run_kmeans_inertia_is_the_exact_one() -> None:
    """run_kmeans reports the float64 direct inertia of its centres on the given rows."""
    X = _blobs(100, np.array([[0.0, 0.0, 0.0], [5.0, 5.0, 5.0]]), 1.0, seed=4)
    C, n_distinct, inertia = run_kmeans(X, 8, seed=0)
    assert n_distinct == len(X)
    d2 = ((X[:, None, :] - C[None]) ** 2).sum(-1).min(axis=1)
    assert inertia == pytest.approx(d2.sum(), rel=1e-12)
