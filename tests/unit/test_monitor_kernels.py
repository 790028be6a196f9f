"""The compiled kernels on every shipped partition: one row alone (`score_one`) equals the same
row in a batch (`score_episodes`) bit for bit for every base score and the deployed detector,
and the kernels compute what the numpy definitions compute."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from monitor.detector import Detector, step_scores
from monitor.kernels import OUT_D2, nearest_row
from monitor.nearest import exact_sq
from monitor.partition import Partition
from monitor.scores import ScoringBatch

PARTITIONS = Path(__file__).resolve().parents[2] / "monitor" / "partitions"
SHIPPED = sorted(p.stem for p in PARTITIONS.glob("*.npz"))


def _rows(p: Partition, rng: np.random.Generator, n: int) -> np.ndarray:
    """Raw rows at centroids with small and large noise, and a few far from every cluster."""
    c = p.centroids
    X = c if p.scaling is None else c * p.scaling.std + p.scaling.mean
    spread = X.std(axis=0) + 1e-3
    base = X[rng.integers(0, p.k, n)]
    noise = rng.normal(size=base.shape) * spread * rng.choice([0.002, 0.05, 0.5, 5.0], (n, 1))
    return base + noise


def test_every_partition_is_shipped() -> None:
    assert len(SHIPPED) == 8


@pytest.mark.parametrize("name", SHIPPED)
def test_one_row_equals_batch_for_every_score(name: str) -> None:
    p = Partition.load(PARTITIONS / f"{name}.npz")
    X = _rows(p, np.random.default_rng(7), 300)
    ep = np.repeat(np.arange(3), 100)
    names = sorted({p.deployed, "centroid/paper",
                    *(n for n in p.detector_names if n.endswith("/step"))})
    assert len(names) >= (2 if name.endswith("-any") else 5)
    alarms = 0
    for det_name in names:
        det = Detector(p, det_name)
        batch = det.score_episodes(X, ep)
        stream = det.stream()
        for i, row in enumerate(X):
            stream.enter(int(ep[i]))
            assert stream.score_one(row) == batch[i], (det_name, i)
        alarms += int(batch.alarm.sum())
    assert alarms > 0  # the rows reach the alarm branch too


@pytest.mark.parametrize("name", ["acrobot", "cartpole", "mountaincar"])
def test_kernels_match_the_numpy_definitions(name: str) -> None:
    """Direct distances bit for bit; Mahalanobis and dynamics to rounding (they sum in
    another order than numpy's BLAS)."""
    p = Partition.load(PARTITIONS / f"{name}.npz")
    X = _rows(p, np.random.default_rng(8), 200)
    Z = p.transform(X)
    idx, d2 = np.empty(3, dtype=np.int64), np.empty(3)
    acc = np.empty(p.k)
    for z in Z[:50]:
        nearest_row(z, p.search.ct, 3, idx, d2, acc)
        np.testing.assert_array_equal(acc, exact_sq(np.broadcast_to(z, p.centroids.shape),
                                                    p.centroids))
        want = np.lexsort((np.arange(p.k), acc))[:3]
        assert idx.tolist() == want.tolist() and d2.tolist() == acc[want].tolist()
    cand, d2_all = p.search.many(Z, 3)
    batch = ScoringBatch(X, Z, np.sqrt(d2_all[:, 0]), cand[:, 0], p.centroids, p.layout,
                         candidates=cand)
    maha = p.score_models["mahalanobis"]
    diff = Z[:, None, :] - maha.means[cand]
    y = np.einsum("nmij,nmj->nmi", maha.whiten[cand], diff)
    want_maha = np.sqrt((y * y).sum(axis=2).min(axis=1))
    np.testing.assert_allclose(maha.score(batch), want_maha, rtol=1e-12)
    dyn = p.score_models["dynamics"]
    n, n_in = dyn.state_dim, dyn.n_inputs
    target = (X[:, n_in : n_in + n] - X[:, :n] - dyn.out_mean) / dyn.out_std
    resid = (target - dyn.predict_scaled(X[:, :n_in])) / dyn.residual_std
    np.testing.assert_allclose(dyn.score(batch), np.linalg.norm(resid, axis=1), rtol=1e-9)


def test_step_row_overflow_takes_the_array_path_and_its_error() -> None:
    """A row whose distance overflows is reported as the batch reports it."""
    p = Partition.load(PARTITIONS / "acrobot.npz")
    det = Detector(p)
    huge = np.full(p.layout.width, 1e300)
    with pytest.raises(Exception, match="overflows") as one:
        det.stream().score_one(huge)
    with pytest.raises(Exception, match="overflows") as many:
        step_scores(p, huge[None, :], (det.spec.score,))
    assert type(one.value) is type(many.value)
    assert det._row is not None and det._row.out[OUT_D2] == np.inf
