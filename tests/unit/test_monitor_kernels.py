"""The compiled kernels on every shipped partition and on 5-member ensembles with cluster scales
built from them: one row alone (`score_one`) equals the same row in a batch (`score_episodes`)
bit for bit for every base score and the deployed detector, and the kernels compute what the
numpy definitions compute."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from rlguard.monitor.detector import Detector, step_scores
from rlguard.monitor.kernels import OUT_D2, nearest_row
from rlguard.monitor.nearest import exact_sq
from rlguard.monitor.partition import Partition
from rlguard.monitor.scores import DynamicsScore, ScoringBatch
from rlguard.simulators.collect import collect_clean
from rlguard.simulators.victims import load_victim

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


def _ensemble_partition(name: str, members: int = 5) -> Partition:
    """A shipped partition whose dynamics model is an ensemble (the shipped network and
    perturbed copies of it) with per-cluster scales (3 candidates) from rows near its
    centroids; its shipped references and thresholds are kept."""
    p = Partition.load(PARTITIONS / f"{name}.npz")
    dyn = p.score_models["dynamics"]
    rng = np.random.default_rng(11)

    def stack(a: np.ndarray) -> np.ndarray:
        return np.concatenate([a, *(a + 0.02 * rng.normal(size=a.shape)
                                    for _ in range(members - 1))])

    ens = DynamicsScore([stack(w) for w in dyn.weights], [stack(b[:, 0]) for b in dyn.biases],
                        dyn.in_mean, dyn.in_std, dyn.out_mean, dyn.out_std, dyn.residual_std,
                        dyn.state_dim)
    X = _rows(p, rng, 3000)
    local = ens.localized(X, p.search.many(p.transform(X), 1)[0][:, 0], p.k, candidates=3)
    return replace(p, score_models={**p.score_models, "dynamics": local})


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
        assert det._row is not None  # ensembles with cluster scales too (-any)
        batch = det.score_episodes(X, ep)
        stream = det.stream()
        for i, row in enumerate(X):
            stream.enter(int(ep[i]))
            assert stream.score_one(row) == batch[i], (det_name, i)
        alarms += int(batch.alarm.sum())
    assert alarms > 0  # the rows reach the alarm branch too


@pytest.mark.parametrize("name", SHIPPED)
def test_deployed_step_equals_the_batch_on_thousands_of_rows(name: str) -> None:
    """The deployed detector one row at a time, as a monitor node runs it, against the batch
    path (`score_episodes`: numpy, the batched forward model, the compiled p-values):
    np.array_equal on every field of 4,000 rows of every shipped partition: 2,000 real clean
    transitions of the domain's shipped victim, then 2,000 rows about its centroids. What the
    shipped partitions' figures were made with stays bit for bit."""
    p = Partition.load(PARTITIONS / f"{name}.npz")
    clean = collect_clean(load_victim(p.env_id), p.env_id, 100, seed=515151, progress=False)
    n = min(2000, len(clean.episode))
    X = np.vstack([p.layout.from_batch(clean)[:n], _rows(p, np.random.default_rng(23), 2000)])
    ep = np.concatenate([clean.episode[:n], 1000 + np.repeat(np.arange(20), 100)])
    det = Detector(p)
    batch = det.score_episodes(X, ep)
    stream = det.stream()
    one = []
    for i, row in enumerate(X):
        stream.enter(int(ep[i]))
        one.append(stream.score_one(row))
    columns = {
        "distance": batch.steps.distance, "nearest": batch.steps.nearest,
        "radius": batch.steps.radius, "score": batch.steps.score,
        "p_value": batch.steps.p_value, "statistic": batch.statistic, "alarm": batch.alarm,
    }
    for field, want in columns.items():
        got = np.array([getattr(v, field) for v in one])
        assert got.shape == want.shape == (n + 2000,)
        assert np.array_equal(got, want), (field, int(np.sum(got != want)))
    assert 0 < batch.alarm.sum() < len(X)  # both branches of the rule
    p_value = batch.steps.p_value  # the exponential tail and the conformal ranks both
    assert (p_value < 1e-6).any() and (p_value > 0.1).any()


@pytest.mark.parametrize("name", ["acrobot", "grid"])
def test_one_row_equals_batch_for_an_ensemble_with_cluster_scales(name: str) -> None:
    """The ensemble goes through the compiled row kernel (not the array path), and scores
    every row as the batch does, alone and combined with the other scores."""
    p = _ensemble_partition(name)
    X = _rows(p, np.random.default_rng(9), 300)
    ep = np.repeat(np.arange(3), 100)
    alarms = 0
    for det_name in ("dynamics/step", "combined/step", p.deployed):
        det = Detector(p, det_name)
        assert det._row is not None
        batch = det.score_episodes(X, ep)
        stream = det.stream()
        for i, row in enumerate(X):
            stream.enter(int(ep[i]))
            assert stream.score_one(row) == batch[i], (det_name, i)
        part = np.random.default_rng(1).permutation(300)[:41]
        assert det.step_scores(X[part]).score.tobytes() == batch.steps.score[part].tobytes()
        alarms += int(batch.alarm.sum())
    assert alarms > 0


def _numpy_dynamics(dyn: DynamicsScore, X: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """The dynamics score by its definition in numpy: members' mean, their sample variance,
    the lowest over the candidates' cluster scales."""
    n, n_in = dyn.state_dim, dyn.n_inputs
    preds = dyn.predict_members(X[:, :n_in])  # (rows, M, n)
    target = (X[:, n_in : n_in + n] - X[:, :n] - dyn.out_mean) / dyn.out_std
    r2 = ((target - preds.mean(axis=1)) / dyn.residual_std) ** 2
    spread = (preds.var(axis=1, ddof=1) if dyn.members > 1 else np.zeros_like(r2))
    spread = spread / dyn.residual_std**2
    if dyn.cluster_scale is None:
        return np.sqrt((r2 / (1 + spread)).sum(axis=1))
    ratio = r2[:, None, :] / (dyn.cluster_scale[cand] ** 2 + spread[:, None, :])
    return np.sqrt(ratio.sum(axis=2).min(axis=1))


@pytest.mark.parametrize("name", ["acrobot", "cartpole", "mountaincar", "ensemble-cartpole"])
def test_kernels_match_the_numpy_definitions(name: str) -> None:
    """Direct distances bit for bit; Mahalanobis and dynamics to rounding (they sum in
    another order than numpy's BLAS)."""
    p = (_ensemble_partition(name.removeprefix("ensemble-")) if name.startswith("ensemble-")
         else Partition.load(PARTITIONS / f"{name}.npz"))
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
    # `make partitions` fits 5-member ensembles with cluster scales; the test's ensemble
    # stacks 5 perturbed copies of the shipped one
    assert (dyn.members, dyn.cluster_scale is not None) == (
        (25, True) if name.startswith("ensemble-") else (5, True))
    np.testing.assert_allclose(dyn.score(batch), _numpy_dynamics(dyn, X, cand), rtol=1e-9)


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


def test_the_kernels_tanh_is_libms_to_4_ulp_and_keeps_nan_zeros_and_infinities() -> None:
    """The dynamics layers' tanh (`kernels._tanh`, SIMD arithmetic instead of libm calls):
    within 4 ulp of `math.tanh` from 1e-300 to beyond its saturation, and exact where libm's
    is exact (signed zeros, +-1 at infinity, NaN through)."""
    import math

    from rlguard.monitor.kernels import tanh_into

    rng = np.random.default_rng(5)
    x = np.concatenate([rng.normal(size=50_000) * s for s in (1e-6, 0.01, 0.3, 1.0, 3.0, 10.0)]
                       + [np.geomspace(1e-300, 30, 2000), -np.geomspace(1e-300, 30, 2000)])
    out = np.empty_like(x)
    zero = np.full_like(x, -0.0)  # the bias: x + -0.0 is x, signed zeros included
    tanh_into(out, x, zero, len(x))
    ref = np.array([math.tanh(v) for v in x])
    ulp = np.abs(out - ref) / np.spacing(np.abs(ref))
    assert ulp.max() <= 4.0 and ulp.mean() < 0.5
    special = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 19.5, -19.5, 1e308])
    got = np.empty_like(special)
    tanh_into(got, special, np.full_like(special, -0.0), len(special))
    assert got[:4].tolist() == [0.0, -0.0, 1.0, -1.0] and np.signbit(got[1])
    assert np.isnan(got[4]) and got[5:].tolist() == [1.0, -1.0, 1.0]
