"""Per-step scores: Mahalanobis with neighbourhood shrinkage, the dynamics residual, storage."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from rlguard.monitor.errors import PartitionError
from rlguard.monitor.features import TransitionLayout
from rlguard.monitor.partition import fit_partition
from rlguard.monitor.scores import (
    DynamicsScore,
    MahalanobisScore,
    ScoringBatch,
    fit_dynamics,
    fit_mahalanobis,
    score_model_from_file,
)
from tests.hand_models import A_MATRIX, LAYOUT, NOISE, PUSH, linear_dynamics, rotation_episodes


def _batch(Z: np.ndarray, centroids: np.ndarray, X: np.ndarray | None = None) -> ScoringBatch:
    """A scoring batch; the Mahalanobis score reads Z and the centroids, dynamics reads X."""
    n = len(Z)
    layout = TransitionLayout(1, include_reward=False, kind="state") if X is None else LAYOUT
    return ScoringBatch(Z if X is None else X, Z, np.zeros(n), np.zeros(n, dtype=np.int64),
                        centroids, layout)


def _hand_model() -> tuple[np.ndarray, list[np.ndarray]]:
    """Five clusters in 3-D with hand-chosen, very different shapes."""
    means = np.array([[0.0, 0, 0], [4, 0, 0], [0, 4, 0], [4, 4, 1], [8, 1, -2]])
    covs = [
        np.diag([1.0, 0.01, 0.01]),
        np.array([[2.0, 1.5, 0], [1.5, 2.0, 0], [0, 0, 0.1]]),
        np.diag([0.05, 3.0, 0.5]),
        np.eye(3),
        np.array([[1.0, 0, 0.9], [0, 0.2, 0], [0.9, 0, 1.0]]),
    ]
    return means, covs


def _direct(z: np.ndarray, means: np.ndarray, covs: list[np.ndarray], cand: list[int]) -> float:
    """sqrt((z - mu)^T S^-1 (z - mu)), smallest over the candidate clusters."""
    return min(
        float(np.sqrt((z - means[j]) @ np.linalg.inv(covs[j]) @ (z - means[j]))) for j in cand
    )


@pytest.mark.parametrize("candidates", [1, 3, 5])
def test_mahalanobis_equals_direct_computation(candidates: int) -> None:
    """Whitening by the inverse Cholesky factor: the score is the textbook distance, the
    minimum over the `candidates` Euclidean-nearest centroids."""
    means, covs = _hand_model()
    whiten = np.stack([np.linalg.inv(np.linalg.cholesky(c)) for c in covs])
    model = MahalanobisScore(means=means, whiten=whiten, candidates=candidates)
    centroids = means + 0.3  # candidates are chosen by the partition's centroids
    Z = np.random.default_rng(0).uniform(-2, 10, size=(300, 3))
    got = model.score(_batch(Z, centroids))
    for z, g in zip(Z, got, strict=True):
        near = np.argsort(np.linalg.norm(centroids - z, axis=1), kind="stable")[:candidates]
        assert g == pytest.approx(_direct(z, means, covs, near.tolist()), rel=1e-10)
    # More candidates can only find a better-fitting cluster.
    if candidates > 1:
        one = MahalanobisScore(means=means, whiten=whiten, candidates=1).score(_batch(Z, centroids))
        assert (got <= one).all() and (got < one).any()


def _three_clusters() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two clusters of 50 with different shapes and one singleton, in 2-D."""
    rng = np.random.default_rng(1)
    a = rng.normal(size=(50, 2)) * [1.0, 0.1]
    b = rng.normal(size=(50, 2)) @ np.array([[0.5, 0.4], [0.0, 0.3]]) + [10.0, 0.0]
    Z = np.vstack([a, b, [[0.0, 10.0]]])
    labels = np.r_[np.zeros(50), np.ones(50), [2]].astype(np.int64)
    centroids = np.array([a.mean(0), b.mean(0), [0.0, 10.0]])
    return Z, labels, centroids


def _pooled(Z: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Within-cluster scatter of the two big clusters over all 101 rows."""
    own = [np.cov(Z[labels == j], rowvar=False, bias=True) for j in (0, 1)]
    return (50 * own[0] + 50 * own[1]) / 101


def _covariances(model: MahalanobisScore) -> np.ndarray:
    """The (floored) covariance each whitening matrix stands for: inv(W^T W)."""
    return np.linalg.inv(np.transpose(model.whiten, (0, 2, 1)) @ model.whiten)


def test_shrinkage_by_hand() -> None:
    """S_j' = (n_j S_j + n0 T_j) / (n_j + n0), n0 = width = 2. With one neighbour T_j is the
    cluster's own ML covariance (so S_j' = S_j), and the singleton, whose neighbourhood holds no
    scatter, takes the pooled within-cluster covariance as T; with the default 8 neighbours
    (all 3 clusters here) every T_j is the pooled covariance."""
    Z, labels, centroids = _three_clusters()
    own = [np.cov(Z[labels == j], rowvar=False, bias=True) for j in (0, 1)]
    pooled = _pooled(Z, labels)
    near1 = fit_mahalanobis(Z, labels, centroids, neighbours=1)
    cov1 = _covariances(near1)
    np.testing.assert_allclose(cov1[0], own[0], rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(cov1[1], own[1], rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(cov1[2], 2 / 3 * pooled, rtol=1e-5, atol=1e-8)
    wide = _covariances(fit_mahalanobis(Z, labels, centroids))
    for j in (0, 1):
        np.testing.assert_allclose(wide[j], (50 * own[j] + 2 * pooled) / 52, rtol=1e-5,
                                   atol=1e-8)
    np.testing.assert_allclose(wide[2], 2 / 3 * pooled, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(near1.means, centroids, rtol=1e-6, atol=1e-6)


def test_singleton_is_scored_in_the_shrinkage_target_shape() -> None:
    """The singleton has no shape of its own: a step from it is measured in the pooled shape,
    where y (std ~0.36) is thinner than x (std ~0.79)."""
    Z, labels, centroids = _three_clusters()
    model = fit_mahalanobis(Z, labels, centroids, candidates=1)
    rows = np.array([[0.5, 10.0], [0.0, 10.5]])
    along_x, along_y = model.score(_batch(rows, centroids))
    precision = np.linalg.inv(2 / 3 * _pooled(Z, labels))  # the singleton's shape, by hand
    np.testing.assert_allclose([along_x, along_y],
                               0.5 * np.sqrt(np.diag(precision)), rtol=1e-4)
    assert along_y > 2 * along_x


def test_thin_direction_stays_finite() -> None:
    """Clean rows on a line: the unseen direction is floored, large but finite."""
    t = np.linspace(0, 1, 40)
    Z = np.column_stack([t, 2 * t])
    model = fit_mahalanobis(Z, np.zeros(40, dtype=np.int64), Z.mean(0, keepdims=True))
    on, off = model.score(_batch(np.array([[0.3, 0.6], [0.3, 0.7]]), Z.mean(0, keepdims=True)))
    assert np.isfinite(off) and off > 100 * on


def _rotation_partition():  # type: ignore[no-untyped-def]
    X, episodes = rotation_episodes(12, 40, seed=3)
    p = fit_partition(X, 12, seed=0, env_id="rotation", layout=LAYOUT, scaling="standard")
    Z = p.transform(X)
    _, nearest = p.nearest(Z)
    return p, X, episodes, fit_mahalanobis(Z, nearest, p.centroids)


def test_mahalanobis_is_batch_independent() -> None:
    """Each row alone, inside the whole batch (past one 2048-row chunk) and inside shuffled
    sub-batches of odd sizes: bit-identical scores."""
    p, X, _, model = _rotation_partition()
    rng = np.random.default_rng(5)
    Y = np.vstack([X, X + rng.normal(0, 0.3, X.shape), rng.normal(0, 2, (1700, X.shape[1]))])
    Z = p.transform(Y)
    full = model.score(_batch(Z, p.centroids))
    alone = np.array([model.score(_batch(Z[i : i + 1], p.centroids))[0] for i in range(len(Z))])
    assert full.tobytes() == alone.tobytes()
    order = rng.permutation(len(Z))
    for part in np.array_split(order, [7, 300, 301, 2500]):
        assert model.score(_batch(Z[part], p.centroids)).tobytes() == full[part].tobytes()


def test_mahalanobis_rejects_bad_models() -> None:
    means, _ = _hand_model()
    good = np.stack([np.eye(3)] * 5)
    with pytest.raises(PartitionError, match="whitening matrices of shape"):
        MahalanobisScore(means=means, whiten=good[:4])
    bad = good.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(PartitionError, match="NaN or inf"):
        MahalanobisScore(means=means, whiten=bad)
    with pytest.raises(PartitionError, match="at least one candidate"):
        MahalanobisScore(means=means, whiten=good, candidates=0)


def _exact_model() -> DynamicsScore:
    """The toy system's own forward model as one linear layer, residual in noise units."""
    weights = np.vstack([(A_MATRIX - np.eye(2)).T, PUSH[None, :]])  # (s0, s1, a) -> s' - s
    zeros, ones = np.zeros(3), np.ones(3)
    return DynamicsScore([weights], [np.zeros(2)], zeros, ones, np.zeros(2), np.ones(2),
                         np.full(2, NOISE), 2)


def test_linear_dynamics_equals_the_closed_form() -> None:
    """Score = |s' - A s - b a| / noise std: the norm of the standardised physics residual."""
    X, _ = rotation_episodes(3, 30, seed=0)
    got = _exact_model().score(_batch(X, np.zeros((1, 6)), X))
    s, a, s_next = X[:, :2], X[:, 2], X[:, 3:5]
    expected = np.linalg.norm(s_next - s @ A_MATRIX.T - a[:, None] * PUSH, axis=1) / NOISE
    np.testing.assert_allclose(got, expected, rtol=1e-9)
    assert 0.8 < got.mean() < 1.7  # |N(0, I_2)| has mean 1.25
    pushed = X.copy()
    pushed[:, 3] += 0.2  # s' off by 20 noise sigmas
    assert (_exact_model().score(_batch(pushed, np.zeros((1, 6)), pushed)) > 10).all()


def _mlp_model(rng: np.random.Generator, members: int = 1) -> DynamicsScore:
    def layer(fan_in: int, fan_out: int) -> tuple[np.ndarray, np.ndarray]:
        w, b = rng.normal(size=(members, fan_in, fan_out)), rng.normal(size=(members, fan_out))
        return (w[0], b[0]) if members == 1 else (w, b)

    (w1, b1), (w2, b2), (w3, b3) = layer(3, 8), layer(8, 8), layer(8, 2)
    return DynamicsScore([w1, w2, w3], [b1, b2, b3], rng.normal(size=3), rng.uniform(0.5, 2, 3),
                         rng.normal(size=2), rng.uniform(0.5, 2, 2), rng.uniform(0.1, 1, 2), 2)


def test_mlp_dynamics_equals_numpy_forward_pass() -> None:
    """tanh hidden layers, linear output, standardised input and output; one member."""
    rng = np.random.default_rng(2)
    m = _mlp_model(rng)
    X, _ = rotation_episodes(2, 25, seed=1)
    w, b = [wt[0] for wt in m.weights], [bias[0, 0] for bias in m.biases]
    xs = (X[:, :3] - m.in_mean) / m.in_std
    pred = np.tanh(np.tanh(xs @ w[0] + b[0]) @ w[1] + b[1]) @ w[2] + b[2]
    target = (X[:, 3:5] - X[:, :2] - m.out_mean) / m.out_std
    expected = np.linalg.norm((target - pred) / m.residual_std, axis=1)
    np.testing.assert_allclose(m.score(_batch(X, np.zeros((1, 6)), X)), expected, rtol=1e-10)
    assert (m.spread(X) == 0).all()


def test_ensemble_scores_by_hand() -> None:
    """Prediction = the members' mean; each residual's variance grows by the members' sample
    variance: score = sqrt(sum r^2 / (1 + var))."""
    rng = np.random.default_rng(3)
    m = _mlp_model(rng, members=4)
    assert m.members == 4
    X, _ = rotation_episodes(2, 25, seed=1)
    xs = (X[:, :3] - m.in_mean) / m.in_std
    preds = []
    for j in range(4):
        w, b = [wt[j] for wt in m.weights], [bias[j, 0] for bias in m.biases]
        preds.append(np.tanh(np.tanh(xs @ w[0] + b[0]) @ w[1] + b[1]) @ w[2] + b[2])
    preds = np.stack(preds)  # (M, n, 2)
    target = (X[:, 3:5] - X[:, :2] - m.out_mean) / m.out_std
    r = (target - preds.mean(axis=0)) / m.residual_std
    var = preds.var(axis=0, ddof=1) / m.residual_std**2
    np.testing.assert_allclose(m.spread(X), var, rtol=1e-10)
    expected = np.sqrt((r * r / (1 + var)).sum(axis=1))
    np.testing.assert_allclose(m.score(_batch(X, np.zeros((1, 6)), X)), expected, rtol=1e-10)
    again = score_model_from_file("dynamics", m.params(), m.arrays())
    batch = _batch(X, np.zeros((1, 6)), X)
    assert again.members == 4 and again.score(batch).tobytes() == m.score(batch).tobytes()


@pytest.mark.parametrize(("members", "scaled"), [(1, False), (5, False), (1, True), (5, True)])
def test_dynamics_is_batch_independent(members: int, scaled: bool) -> None:
    rng = np.random.default_rng(4)
    m = _mlp_model(rng, members)
    X = rng.normal(size=(500, 6))
    centroids = rng.normal(size=(7, 6))
    if scaled:  # per-cluster scales, judged by each row's 3 nearest of 7 clusters
        m = m.localized(X, rng.integers(0, 7, 500), 7, prior_rows=2.0)
        assert m.clusters_needed == 3
    full = m.score(_batch(X, centroids, X))
    alone = [m.score(_batch(X[i : i + 1], centroids, X[i : i + 1]))[0] for i in range(500)]
    assert full.tobytes() == np.array(alone).tobytes()
    part = rng.permutation(500)[:77]
    assert m.score(_batch(X[part], centroids, X[part])).tobytes() == full[part].tobytes()


def test_ensemble_with_cluster_scales_by_hand() -> None:
    """score = sqrt(min over the candidates j of sum_d r_d^2 / (scale_jd^2 + var_d)): the
    members' disagreement adds to every candidate cluster's residual variance."""
    rng = np.random.default_rng(6)
    m = _mlp_model(rng, members=5)
    X, _ = rotation_episodes(2, 25, seed=3)
    local = m.localized(X, rng.integers(0, 4, len(X)), 4, prior_rows=3.0)
    assert local.candidates == 3 and local.members == 5
    cand = np.stack([rng.permutation(4)[:3] for _ in range(len(X))])
    batch = _batch(X, np.zeros((4, 6)), X)
    batch.candidates = cand
    r2, var = m.residuals(X) ** 2, m.spread(X)
    assert (var > 0).all()
    by_cluster = (r2[:, None, :] / (local.cluster_scale[cand] ** 2 + var[:, None, :])).sum(axis=2)
    np.testing.assert_allclose(local.score(batch), np.sqrt(by_cluster.min(axis=1)), rtol=1e-10)
    # The most lenient candidate decides, so a row judged by one cluster scores at least that.
    first = replace(local, candidates=1)
    batch.nearest[:] = cand[:, 0]
    np.testing.assert_allclose(first.score(batch), np.sqrt(by_cluster[:, 0]), rtol=1e-10)
    assert (first.score(batch) >= local.score(batch)).all()
    assert (first.score(batch) > local.score(batch)).any()


def test_dynamics_rejects_bad_models() -> None:
    m = _exact_model()
    args = (m.in_mean, m.in_std, m.out_mean, m.out_std, m.residual_std, 2)
    with pytest.raises(PartitionError, match="as many weight matrices"):
        DynamicsScore(m.weights, [], *args)
    with pytest.raises(PartitionError, match="NaN or inf"):
        DynamicsScore([m.weights[0] * np.nan], m.biases, *args)
    with pytest.raises(PartitionError, match="state dimension"):
        DynamicsScore([np.zeros((3, 3))], [np.zeros(3)], *args)
    with pytest.raises(PartitionError, match="do not chain"):
        DynamicsScore([np.zeros((2, 3, 4)), np.zeros((3, 4, 2))], [np.zeros((2, 4)),
                      np.zeros((3, 2))], *args)
    # The compiled forward pass reads these by offset: a mismatch is refused, not read past.
    with pytest.raises(PartitionError, match="standardisers disagree"):
        DynamicsScore(m.weights, m.biases, np.zeros(2), *args[1:])
    with pytest.raises(PartitionError, match="do not chain"):
        DynamicsScore([np.zeros((3, 4)), np.zeros((5, 2))], [np.zeros(4), np.zeros(2)], *args)
    with pytest.raises(PartitionError, match="do not chain"):
        DynamicsScore(m.weights, [np.zeros(3)], *args)
    with pytest.raises(PartitionError, match="transition rows"):
        fit_dynamics(np.zeros((10, 2)), np.zeros(10, dtype=np.int64),
                     TransitionLayout(2, kind="state"), seed=0)


def test_stored_models_rebuild_and_score_identically() -> None:
    """params() + arrays() -> score_model_from_file gives the same scores bit for bit (the
    fitted Mahalanobis model is already rounded to its float32 storage)."""
    p, X, episodes, maha = _rotation_partition()
    dyn = linear_dynamics(X, episodes)
    Z = p.transform(X)
    batch = ScoringBatch(X, Z, *p.nearest(Z), p.centroids, LAYOUT)
    for model in (maha, dyn):
        again = score_model_from_file(model.name, model.params(), model.arrays())
        assert type(again) is type(model)
        assert again.score(batch).tobytes() == model.score(batch).tobytes()
    with pytest.raises(PartitionError, match="unknown score 'nope'"):
        score_model_from_file("nope", {}, {})
    arrays = maha.arrays()
    del arrays["whiten"]
    with pytest.raises(PartitionError, match="incomplete"):
        score_model_from_file("mahalanobis", maha.params(), arrays)


@pytest.mark.slow
def test_fit_dynamics_learns_the_rotation() -> None:
    """The MLP (torch) on 60 clean episodes: clean held-out residuals near 1 noise unit,
    s' pushed by 20 noise sigmas far above them."""
    import torch

    torch.set_num_threads(1)
    X, episodes = rotation_episodes(60, 40, seed=7)
    model = fit_dynamics(X, episodes, LAYOUT, seed=0, max_epochs=40, max_seconds=60)
    assert model.fit_info["epochs"] >= 1 and model.fit_info["seed"] == 0
    test, _ = rotation_episodes(10, 40, seed=8)
    clean = model.score(_batch(test, np.zeros((1, 6)), test))
    pushed = test.copy()
    pushed[:, 3] += 0.2
    attacked = model.score(_batch(pushed, np.zeros((1, 6)), pushed))
    assert np.median(clean) < 2.5
    assert np.median(attacked) > 4 * np.median(clean)



def test_fit_dynamics_tells_each_epoch() -> None:
    """`rlguard fit`'s progress bar: one call per epoch trained, in order, with the held-out
    error of that epoch."""
    X, episodes = rotation_episodes(12, 20, seed=3)
    seen: list[tuple[int, int, float]] = []
    model = fit_dynamics(X, episodes, LAYOUT, seed=0, max_epochs=4,
                         on_epoch=lambda e, n, v: seen.append((e, n, v)))
    assert [e for e, _, _ in seen] == list(range(1, model.fit_info["epochs"] + 1))
    assert all(n == 4 and np.isfinite(v) and v > 0 for _, n, v in seen)

def test_localized_scales_by_hand() -> None:
    """Per cluster: sqrt((sum r^2 + n0 * pooled mean r^2) / (count + n0)), per dimension.
    The rows here are noisier than the model's unit: clusters of 3x-noisy rows get their own
    wider scale."""
    X, _ = rotation_episodes(4, 30, seed=3)
    X[:, 3:5] += np.random.default_rng(1).normal(0, 3 * NOISE, (len(X), 2))
    m = _exact_model()
    nearest = np.arange(len(X)) % 3  # cluster 3 of 4 stays empty
    local = m.localized(X, nearest, 4, prior_rows=5.0)
    r2 = m.residuals(X) ** 2
    assert (np.sqrt(r2.mean(axis=0)) > 2).all()
    pooled = r2.mean(axis=0)
    for j in range(3):
        rows = r2[nearest == j]
        expected = np.sqrt((rows.sum(axis=0) + 5.0 * pooled) / (len(rows) + 5.0))
        np.testing.assert_allclose(local.cluster_scale[j], expected, rtol=1e-12)
    np.testing.assert_allclose(local.cluster_scale[3], np.sqrt(pooled), rtol=1e-12)
    assert m.cluster_scale is None  # localized returns a copy


def test_a_rare_cluster_borrows_its_neighbourhoods_spread_never_below_the_global_one() -> None:
    """MountainCar's wall: a rare cluster beside clusters the model predicts badly takes their
    spread as its prior, not the global one; a rare cluster among easy neighbours keeps the
    global prior (its neighbours' tighter spread says nothing of a new agent's residuals).
    Neighbours are by centroid distance, not by index: the indices interleave the regions."""
    X, _ = rotation_episodes(2, 263, seed=4)
    m = _exact_model()
    # Hard region: clusters 0, 2, 4 (centroids 0, 1, 2); easy: 3, 1 (centroids 10, 11) and 5,
    # whose centroid is cluster 4's. Clusters 0 and 3 hold 3 rows each, the others many.
    centroids = np.array([[0.0], [11.0], [1.0], [10.0], [2.0], [2.0]])
    sizes = [3, 200, 60, 3, 60, 200]
    nearest = np.repeat(np.arange(6), sizes)
    assert len(nearest) == len(X)
    hard = np.isin(nearest, [0, 2, 4])
    X = X.copy()
    X[hard, 3:5] += np.random.default_rng(2).normal(0, 20 * NOISE, (int(hard.sum()), 2))
    r2 = m.residuals(X) ** 2
    total = np.stack([r2[nearest == j].sum(axis=0) for j in range(6)])
    pooled = r2.mean(axis=0)
    local = m.localized(X, nearest, 6, prior_rows=10.0, centroids=centroids)
    # Cluster 0's neighbourhood: itself and its nearest, cluster 2 (63 rows >= 50).
    hood0 = (total[0] + total[2]) / 63
    assert (hood0 > 2 * pooled).all()
    np.testing.assert_allclose(local.cluster_scale[0], np.sqrt((total[0] + 10 * hood0) / 13),
                               rtol=1e-12)
    # Cluster 3's neighbourhood (with cluster 1, 203 rows) is tighter than the global spread.
    assert ((total[3] + total[1]) / 203 < pooled).all()
    np.testing.assert_allclose(local.cluster_scale[3], np.sqrt((total[3] + 10 * pooled) / 13),
                               rtol=1e-12)
    # Cluster 5 shares hard cluster 4's centroid and still comes first in its own
    # neighbourhood: its own 200 easy rows hold 50, so its prior is the global spread.
    assert (total[5] / 200 < pooled).all() and (total[4] / 60 > pooled).all()
    np.testing.assert_allclose(local.cluster_scale[5], np.sqrt((total[5] + 10 * pooled) / 210),
                               rtol=1e-12)
    # Without centroids, the global prior everywhere: cluster 0 is judged far more tightly.
    plain = m.localized(X, nearest, 6, prior_rows=10.0)
    assert (local.cluster_scale[0] > 1.3 * plain.cluster_scale[0]).all()
    np.testing.assert_array_equal(local.cluster_scale[[1, 3, 5]],
                                  plain.cluster_scale[[1, 3, 5]])


def test_localized_score_divides_by_the_nearest_clusters_scale() -> None:
    """A cluster whose clean residuals are 10x larger scores the same residual 10x smaller,
    and the scale survives params() + arrays() bit for bit."""
    X, _ = rotation_episodes(3, 40, seed=5)
    m = _exact_model()
    noisy = X.copy()
    noisy[::2, 3] += np.random.default_rng(0).normal(0, 10 * NOISE, len(X[::2]))
    nearest = (np.arange(len(X)) % 2).astype(np.int64)  # cluster 0 holds the noisy rows
    local = m.localized(noisy, nearest, 2, prior_rows=0.0, candidates=1)
    assert local.cluster_scale[0, 0] > 5 * local.cluster_scale[1, 0]
    row = X[1:2].copy()
    row[0, 3] += 0.1
    batch = _batch(row, np.zeros((2, 6)), row)
    plain = m.score(batch)[0]
    by_cluster = [np.linalg.norm(m.residuals(row)[0] / local.cluster_scale[j]) for j in (0, 1)]
    for j in (0, 1):
        batch.nearest[:] = j
        assert local.score(batch)[0] == pytest.approx(by_cluster[j], rel=1e-12)
    assert local.cluster_scale[1, 0] < 1.0  # a quieter cluster: a tighter scale
    assert by_cluster[1] > plain
    assert by_cluster[0] < plain / 5
    # With two candidates the row is judged by the more lenient (noisier) cluster, whichever
    # is nearer: the batch's candidates are used as given.
    both = replace(local, candidates=2)
    assert both.clusters_needed == 2
    for order in ([[0, 1]], [[1, 0]]):
        batch.candidates = np.array(order)
        batch.nearest[:] = order[0][0]
        assert both.score(batch)[0] == pytest.approx(min(by_cluster), rel=1e-12)
    again = score_model_from_file("dynamics", local.params(), local.arrays())
    assert again.cluster_scale.tobytes() == local.cluster_scale.tobytes()
    assert again.score(batch).tobytes() == local.score(batch).tobytes()
    args = (m.in_mean, m.in_std, m.out_mean, m.out_std, m.residual_std, 2)
    with pytest.raises(PartitionError, match="cluster scales have shape"):
        DynamicsScore(m.weights, m.biases, *args, cluster_scale=np.ones((2, 3)))
    with pytest.raises(PartitionError, match="must be positive"):
        DynamicsScore(m.weights, m.biases, *args, cluster_scale=np.zeros((2, 2)))
