"""Partition fit, eq. 6 radii, exact scoring, and the one partition file format."""

from __future__ import annotations

import json
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from rlguard.monitor.detector import Detector
from rlguard.monitor.features import Scaling, TransitionLayout
from rlguard.monitor.partition import (
    PARTITION_FORMAT_VERSION,
    CalibratedDetector,
    FitStats,
    Partition,
    PartitionError,
    _checksum,
    fit_partition,
)
from rlguard.protocol.errors import RlguardError
from tests.hand_models import LAYOUT as ROTATION_LAYOUT
from tests.hand_models import rotation_episodes, rotation_monitor

LAYOUT = TransitionLayout(state_dim=2)  # width 6


def _one(p: Partition, row: np.ndarray) -> tuple[float, int]:
    """One row scored alone (the one-row path of the nearest-centroid search)."""
    d, j = p.score_batch(row[None, :])
    return float(d[0]), int(j[0])


def _brute_force(p: Partition, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    Z = p.transform(X)
    d = np.sqrt(((Z[:, None, :] - p.centroids[None, :, :]) ** 2).sum(axis=-1))
    return d.min(axis=1), d.argmin(axis=1)


@pytest.fixture(scope="module")
def fitted() -> tuple[Partition, np.ndarray]:
    rng = np.random.default_rng(7)
    X = rng.normal(size=(600, LAYOUT.width))
    return fit_partition(X, 40, seed=3, env_id="toy", layout=LAYOUT), X


def test_radii_match_eq6_by_hand() -> None:
    """Two obvious clusters: radius = mean member distance to its centroid (eq. 6)."""
    layout = TransitionLayout(state_dim=1, include_reward=False)  # width 3
    a = np.array([[0.0, 0, 0], [2.0, 0, 0]])  # centroid (1,0,0), distances 1, 1
    b = np.array([[10.0, 0, 0], [10.0, 3, 0], [10.0, 0, 6]])  # centroid (10,1,2)
    p = fit_partition(np.vstack([a, b]), 2, seed=0, env_id="toy", layout=layout)
    order = np.argsort(p.centroids[:, 0])
    np.testing.assert_allclose(p.centroids[order], [[1, 0, 0], [10, 1, 2]])
    d_b = [np.sqrt(1 + 4), np.sqrt(4 + 4), np.sqrt(1 + 16)]
    np.testing.assert_allclose(p.radii[order], [1.0, np.mean(d_b)])
    np.testing.assert_array_equal(p.member_counts[order], [2, 3])
    assert p.fit_stats.inertia == pytest.approx(2 * 1 + 5 + 8 + 17)


def test_score_equals_brute_force(fitted: tuple[Partition, np.ndarray]) -> None:
    """Vectorised scoring gives the brute-force nearest centroid and its distance."""
    p, X = fitted
    Y = np.vstack([X, np.random.default_rng(1).normal(scale=3, size=(300, LAYOUT.width))])
    d, j = p.score_batch(Y)
    d_ref, j_ref = _brute_force(p, Y)
    np.testing.assert_array_equal(j, j_ref)
    np.testing.assert_allclose(d, d_ref, rtol=1e-12, atol=1e-12)


def test_single_and_batch_bit_identical(fitted: tuple[Partition, np.ndarray]) -> None:
    """Each row scored alone equals the same row scored inside a batch, bit for bit."""
    p, X = fitted
    # Coarse rounding makes exact ties between centroids likely, the hard case.
    Y = np.vstack([X[:100], np.round(X[:100] * 2) / 2, p.centroids[:5]])
    d, j = p.score_batch(Y)
    for i, row in enumerate(Y):
        d1, j1 = _one(p, row)
        assert (d1, j1) == (d[i], j[i])


def test_ties_go_to_lowest_index() -> None:
    """A point equidistant from two centroids is assigned to the lower index, alone or batched."""
    layout = TransitionLayout(state_dim=1, include_reward=False)
    X = np.array([[0.0, 0, 0]] * 3 + [[2.0, 0, 0]] * 3)
    p = fit_partition(X, 2, seed=0, env_id="toy", layout=layout)
    mid = np.array([1.0, 0, 0])
    assert _one(p, mid) == (1.0, 0)
    _, j = p.score_batch(np.vstack([mid, mid, [3.0, 0, 0]]))
    assert j.tolist() == [0, 0, int(np.argmax(p.centroids[:, 0]))]


def test_k_above_distinct_rows_is_capped() -> None:
    """13 distinct rows repeated (the grid case), k = 1024: one centroid per row, radii 0."""
    rng = np.random.default_rng(0)
    distinct = rng.integers(0, 100, size=(13, 4)).astype(float)
    X = np.repeat(distinct, 200, axis=0)
    layout = TransitionLayout(state_dim=1)
    p = fit_partition(X, 1024, seed=0, env_id="grid", layout=layout)
    assert p.fit_stats.k_requested == 1024
    assert p.fit_stats.k_used == p.fit_stats.n_distinct == 13
    assert p.fit_stats.capped
    assert (p.radii == 0).all() and p.member_counts.sum() == len(X)
    assert (p.score_batch(X)[0] == 0).all()


def test_standard_scaling_is_applied_inside_score() -> None:
    """With scaling, centroids live in the scaled space and score takes raw rows."""
    rng = np.random.default_rng(2)
    X = rng.normal(size=(300, LAYOUT.width)) * np.array([1, 100, 1, 1, 100, 1])
    p = fit_partition(X, 8, seed=0, env_id="toy", layout=LAYOUT, scaling="standard")
    assert isinstance(p.scaling, Scaling) and p.scaling_name == "standard"
    Z = (X - X.mean(0)) / X.std(0)
    d_ref = np.sqrt(((Z[:, None] - p.centroids[None]) ** 2).sum(-1)).min(1)
    np.testing.assert_allclose(p.score_batch(X)[0], d_ref, atol=1e-12)


def test_fit_rejects_bad_rows() -> None:
    """Wrong width, NaN and k < 1 are PartitionErrors."""
    with pytest.raises(PartitionError, match="do not fit layout"):
        fit_partition(np.zeros((5, 3)), 2, seed=0, env_id="x", layout=LAYOUT)
    bad = np.zeros((5, LAYOUT.width))
    bad[2, 1] = np.nan
    with pytest.raises(PartitionError, match="NaN"):
        fit_partition(bad, 2, seed=0, env_id="x", layout=LAYOUT)
    with pytest.raises(PartitionError, match="k must be"):
        fit_partition(np.zeros((5, LAYOUT.width)), 0, seed=0, env_id="x", layout=LAYOUT)


def test_save_load_round_trip(tmp_path: Path, fitted: tuple[Partition, np.ndarray]) -> None:
    """A bare partition survives a round trip, with and without scaling."""
    p, X = fitted
    path = p.save(tmp_path / "p.npz")
    q = Partition.load(path, expected_layout=LAYOUT, expected_env_id="toy")
    np.testing.assert_array_equal(q.centroids, p.centroids)
    np.testing.assert_array_equal(q.radii, p.radii)
    np.testing.assert_array_equal(q.member_counts, p.member_counts)
    assert q.radii_std is not None and p.radii_std is not None
    np.testing.assert_array_equal(q.radii_std, p.radii_std)
    assert q.layout == p.layout and q.env_id == "toy" and q.fit_stats == p.fit_stats
    assert q.partition_id == p.partition_id and len(q.partition_id) == 12
    assert q.detectors == () and q.deployed is None and q.detector_names == ("centroid/paper",)
    np.testing.assert_array_equal(q.score_batch(X)[0], p.score_batch(X)[0])
    s = fit_partition(X, 4, seed=0, env_id="toy", layout=LAYOUT, scaling="standard")
    s2 = Partition.load(s.save(tmp_path / "s.npz"))
    assert s2.scaling is not None and s.scaling is not None
    np.testing.assert_array_equal(s2.scaling.std, s.scaling.std)
    np.testing.assert_array_equal(s2.score_batch(X)[0], s.score_batch(X)[0])


def test_monitor_round_trip_keeps_everything(tmp_path: Path) -> None:
    """Format 2 keeps every score model, reference stratum, calibrated detector, the deployed
    one, the selection table and meta; every detector scores identically after loading."""
    p = rotation_monitor().partition
    q = Partition.load(p.save(tmp_path / "m.npz"), expected_layout=ROTATION_LAYOUT,
                       expected_env_id="rotation")
    assert q.partition_id == p.partition_id
    assert set(q.score_models) == set(p.score_models) == {"centroid", "mahalanobis", "dynamics"}
    for name, ref in p.references.items():
        again = q.references[name]
        np.testing.assert_array_equal(again.edges, ref.edges)
        assert len(again.parts) == len(ref.parts)
        for a, b in zip(again.parts, ref.parts, strict=True):
            np.testing.assert_array_equal(a.sorted_scores, b.sorted_scores)
            assert (a.n, a.tail_scale, a.tail_fraction) == (b.n, b.tail_scale, b.tail_fraction)
    assert len(p.references["mahalanobis"].parts) >= 2  # the stratified case is covered
    assert q.detectors == p.detectors and len(q.detectors) == 24
    assert q.deployed == p.deployed is not None
    assert q.selection == p.selection and q.selection["candidates"]
    assert q.meta == {"system": "rotation"} == p.meta
    assert q.score_models["dynamics"].params() == p.score_models["dynamics"].params()
    X, ep = rotation_episodes(6, 30, seed=31, first_episode=700)
    X[ep == 702, 3] += 0.4
    for name in p.detector_names:
        a = Detector(p, name).score_episodes(X, ep)
        b = Detector(q, name).score_episodes(X, ep)
        for field in ("distance", "score", "p_value"):
            assert getattr(a.steps, field).tobytes() == getattr(b.steps, field).tobytes(), name
        assert a.statistic.tobytes() == b.statistic.tobytes() and a.threshold == b.threshold


def test_partition_rejects_inconsistent_detectors() -> None:
    """Deployed must be calibrated, a name calibrated once, shapes must match the centroids."""
    p = rotation_monitor().partition
    with pytest.raises(PartitionError, match="'centroid/window-3' is not among the calibrated"):
        replace(p, deployed="centroid/window-3")
    cal = CalibratedDetector("centroid/step", 1.0, 0.1, 30, True, 2)
    with pytest.raises(PartitionError, match="calibrated twice"):
        replace(p, detectors=(cal, cal), deployed=None)
    with pytest.raises(PartitionError, match="mahalanobis model has 12 clusters, partition has 11"):
        replace(p, centroids=p.centroids[:11], radii=p.radii[:11],
                member_counts=p.member_counts[:11], radii_std=None)
    dyn = p.score_models["dynamics"]
    assert dyn.cluster_scale is not None and dyn.cluster_scale.shape == (p.k, 2)
    short = replace(dyn, cluster_scale=dyn.cluster_scale[:-1])
    with pytest.raises(PartitionError, match=f"scales for {p.k - 1} clusters, partition has {p.k}"):
        replace(p, score_models={**p.score_models, "dynamics": short})


def _rewrite(src: Path, dst: Path, **changes: np.ndarray) -> None:
    with np.load(src, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    arrays.update(changes)
    with dst.open("wb") as f:
        np.savez(f, **arrays)


def test_corrupt_and_tampered_files_rejected(
    tmp_path: Path, fitted: tuple[Partition, np.ndarray]
) -> None:
    """Truncated, non-zip, tampered arrays or metadata, wrong version: all PartitionError."""
    p, _ = fitted
    good = p.save(tmp_path / "good.npz")
    raw = good.read_bytes()

    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(PartitionError, match="not a readable partition file"):
        Partition.load(trunc)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"hello")
    with pytest.raises(PartitionError, match="not a readable partition file"):
        Partition.load(junk)
    with pytest.raises(PartitionError, match="no such partition file"):
        Partition.load(tmp_path / "missing.npz")

    radii = p.radii.copy()
    radii[0] += 1e-9
    tampered = tmp_path / "tampered.npz"
    _rewrite(good, tampered, radii=radii)
    with pytest.raises(PartitionError, match="checksum mismatch"):
        Partition.load(tampered)

    meta = json.loads(str(np.load(good)["metadata"]))
    meta["env_id"] = "other"
    _rewrite(good, tmp_path / "meta.npz", metadata=np.array(json.dumps(meta, sort_keys=True)))
    with pytest.raises(PartitionError, match="checksum mismatch"):
        Partition.load(tmp_path / "meta.npz")

    meta["env_id"] = "toy"
    meta["format_version"] = PARTITION_FORMAT_VERSION + 1
    _rewrite(good, tmp_path / "ver.npz", metadata=np.array(json.dumps(meta, sort_keys=True)))
    with pytest.raises(PartitionError, match="format version 3, this rlguard reads version 2"):
        Partition.load(tmp_path / "ver.npz")

    with zipfile.ZipFile(good) as zf:
        names = zf.namelist()
    assert "metadata.npy" in names and "checksum.npy" in names
    _rewrite(good, tmp_path / "nojson.npz", metadata=np.array("{not json"))
    with pytest.raises(PartitionError, match="not valid JSON"):
        Partition.load(tmp_path / "nojson.npz")


def _resealed(src: Path, dst: Path, meta: dict, **changes: np.ndarray) -> Path:
    """A copy with changed metadata and arrays and a checksum that matches them again."""
    with np.load(src, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files if k not in ("metadata", "checksum")}
    arrays.update(changes)
    text = json.dumps(meta, sort_keys=True)
    with dst.open("wb") as f:
        np.savez(f, metadata=np.array(text), checksum=np.array(_checksum(arrays, text)), **arrays)
    return dst


def test_tampered_scores_references_and_detectors_rejected(tmp_path: Path) -> None:
    """Every part of a format-2 file is under the checksum: a score model's array, a reference
    stratum, a threshold, the deployed name, the meta dict."""
    good = rotation_monitor().partition.save(tmp_path / "m.npz")
    with np.load(good) as data:
        whiten = data["score__mahalanobis__whiten"].copy()
        ref = data["reference__dynamics__1"].copy()
        meta = json.loads(str(data["metadata"]))
    whiten[0, 0, 0] *= 1.0001
    ref[-1] += 1e-6
    for i, change in enumerate([{"score__mahalanobis__whiten": whiten},
                                {"reference__dynamics__1": ref}]):
        _rewrite(good, tmp_path / f"a{i}.npz", **change)
        with pytest.raises(PartitionError, match="checksum mismatch"):
            Partition.load(tmp_path / f"a{i}.npz")
    edits = [("detectors", lambda m: m["detectors"][0].update(threshold=1e9)),
             ("deployed", lambda m: m.update(deployed="centroid/step")),
             ("meta", lambda m: m["meta"].update(system="other"))]
    for what, edit in edits:
        changed = json.loads(json.dumps(meta))
        edit(changed)
        _rewrite(good, tmp_path / f"{what}.npz",
                 metadata=np.array(json.dumps(changed, sort_keys=True)))
        with pytest.raises(PartitionError, match="checksum mismatch"):
            Partition.load(tmp_path / f"{what}.npz")
    # Resealed (checksum recomputed) but inconsistent: still a PartitionError naming the file.
    broken = json.loads(json.dumps(meta))
    broken["deployed"] = "centroid/window-3"
    bad = _resealed(good, tmp_path / "resealed.npz", broken)
    with pytest.raises(PartitionError, match=r"resealed\.npz: deployed detector"):
        Partition.load(bad)


def test_version_1_file_is_rejected_with_a_refit_message(tmp_path: Path) -> None:
    """A format-1 file (intact, checksum valid) is refused before anything else is read,
    and the message says how to get a readable one."""
    good = rotation_monitor().partition.save(tmp_path / "m.npz")
    with np.load(good) as data:
        meta = json.loads(str(data["metadata"]))
    meta["format_version"] = 1
    old = _resealed(good, tmp_path / "v1.npz", meta)
    with pytest.raises(PartitionError, match="format version 1, this rlguard reads version 2: "
                       "refit it with `rlguard fit`"):
        Partition.load(old)


def test_layout_and_env_mismatch_rejected(
    tmp_path: Path, fitted: tuple[Partition, np.ndarray]
) -> None:
    """A partition for another layout or env is refused with both named."""
    p, _ = fitted
    path = p.save(tmp_path / "p.npz")
    other = TransitionLayout(state_dim=2, include_reward=False)
    with pytest.raises(PartitionError, match="without reward"):
        Partition.load(path, expected_layout=other)
    with pytest.raises(PartitionError, match="'toy', expected 'cartpole'"):
        Partition.load(path, expected_env_id="cartpole")


def test_partition_error_is_rlguard_error() -> None:
    """Services catch RlguardError; PartitionError must be one."""
    assert issubclass(PartitionError, RlguardError)


def test_partition_is_frozen(fitted: tuple[Partition, np.ndarray]) -> None:
    """Fields cannot be reassigned."""
    p, _ = fitted
    with pytest.raises(AttributeError):
        p.env_id = "x"  # type: ignore[misc]


def test_exact_where_the_expanded_form_cancels() -> None:
    """Coordinates near 1e8: |c|^2 - 2 z.c loses every digit that decides the ranking, the exact
    re-check must still find the brute-force nearest centroid, in a batch and row by row."""
    layout = TransitionLayout(state_dim=1, include_reward=False)
    centroids = np.array([[1e8 + i, 0.0, 0.0] for i in range(6)])
    p = Partition(
        centroids=centroids,
        radii=np.zeros(6),
        member_counts=np.ones(6, dtype=np.int64),
        layout=layout,
        env_id="toy",
        fit_stats=FitStats(6, 6, 0.0, 0, 6, 6),
    )
    rng = np.random.default_rng(0)
    Z = np.column_stack([1e8 + np.round(rng.uniform(0, 5, 400), 2), np.zeros(400), np.zeros(400)])
    d, j = p.score_batch(Z)
    j_ref = np.argmin(np.abs(Z[:, :1] - centroids[:, 0][None, :]), axis=1)
    np.testing.assert_array_equal(j, j_ref)
    np.testing.assert_allclose(d, np.abs(Z[:, 0] - centroids[j_ref, 0]), atol=1e-7)
    for i in range(0, 400, 37):
        assert _one(p, Z[i]) == (d[i], j[i])
