"""Alarm rules (eq. 6, calibrated global, quantile, mean+c*std) and the Detector."""

from __future__ import annotations

import numpy as np
import pytest

from monitor.detector import Detector, DetectorInputError, SequentialMonitor, Verdict
from monitor.errors import PartitionError
from monitor.features import TransitionLayout
from monitor.partition import fit_partition
from monitor.rules import (
    GlobalThresholdRule,
    PaperRadiusRule,
    calibrate_episode_threshold,
    calibrate_global_threshold,
    mean_std_rule,
    per_cluster_quantile_rule,
    rule_from_partition,
)
from monitor.sequential import CusumDetector
from protocol.errors import RlguardError

LAYOUT = TransitionLayout(state_dim=2)


@pytest.fixture(scope="module")
def detector_parts():  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(11)
    X = rng.normal(size=(500, LAYOUT.width))
    p = fit_partition(X, 16, seed=0, env_id="toy", layout=LAYOUT).with_calibration(X[:100], 0.02)
    return p, X


def test_paper_rule_is_radius_of_nearest() -> None:
    """d > beta_j, strictly: equal to the radius is not an alarm."""
    rule = PaperRadiusRule([1.0, 2.0])
    thr, alarm = rule.apply(np.array([1.0, 1.5, 1.5, 2.0001]), np.array([0, 0, 1, 1]))
    np.testing.assert_array_equal(thr, [1, 1, 2, 2])
    np.testing.assert_array_equal(alarm, [False, True, False, True])
    assert rule.name == "paper"
    # The monitor node calls it with one scalar distance and cluster index.
    thr1, alarm1 = rule.apply(1.5, 1)  # type: ignore[arg-type]
    assert (float(thr1), bool(alarm1)) == (2.0, False)
    thr_g, alarm_g = GlobalThresholdRule(1.0).apply(1.5, 0)  # type: ignore[arg-type]
    assert (float(thr_g), bool(alarm_g)) == (1.0, True)


def test_calibrate_global_threshold_by_hand() -> None:
    """10 values, target 0.2: two may exceed, threshold is the 8th smallest."""
    d = np.array([5, 1, 9, 3, 7, 2, 8, 4, 6, 10], dtype=float)
    assert calibrate_global_threshold(d, 0.2) == 8.0
    assert calibrate_global_threshold(d, 0.0) == 10.0
    assert calibrate_global_threshold(d, 0.05) == 10.0  # below 1/n: the maximum
    assert np.mean(d > calibrate_global_threshold(d, 0.3)) <= 0.3
    with pytest.raises(PartitionError, match="in \\[0, 1\\)"):
        calibrate_global_threshold(d, 1.5)
    with pytest.raises(PartitionError, match="zero clean"):
        calibrate_global_threshold([], 0.1)


def test_calibrate_with_ties() -> None:
    """All-zero clean distances (the grid): threshold 0, any positive distance alarms."""
    thr = calibrate_global_threshold(np.zeros(50), 0.01)
    _, alarm = GlobalThresholdRule(thr).apply(np.array([0.0, 1e-9]), np.array([0, 0]))
    assert alarm.tolist() == [False, True]


def test_episode_threshold_by_hand() -> None:
    """Per-episode maxima 3, 5, 9, 1: at rate 0.25 one episode may be halted -> 5."""
    d = np.array([1, 3, 2, 5, 9, 0, 1], dtype=float)
    ep = np.array([0, 0, 1, 1, 2, 2, 3])
    assert calibrate_episode_threshold(d, ep, 0.25) == 5.0
    assert calibrate_episode_threshold(d, ep, 0.0) == 9.0


def test_quantile_rule_by_hand() -> None:
    """Per-cluster quantile; an empty cluster falls back to the global quantile."""
    d = np.array([1, 2, 3, 4, 10, 20], dtype=float)
    j = np.array([0, 0, 0, 0, 1, 1])
    rule = per_cluster_quantile_rule(d, j, 3, 1.0)
    np.testing.assert_array_equal(rule.thresholds, [4, 20, 20])
    rule50 = per_cluster_quantile_rule(d, j, 2, 0.5)
    np.testing.assert_array_equal(rule50.thresholds, [2.5, 15])


def test_mean_std_rule(detector_parts) -> None:  # type: ignore[no-untyped-def]
    """beta_j + c * std_j of member distances."""
    p, _ = detector_parts
    rule = mean_std_rule(p, 2.0)
    np.testing.assert_allclose(rule.thresholds, p.radii + 2 * p.radii_std)


def test_rule_from_partition(detector_parts) -> None:  # type: ignore[no-untyped-def]
    """Names map to rules; a partition without calibration refuses 'calibrated'."""
    p, X = detector_parts
    assert rule_from_partition(p, "paper").name == "paper"
    cal = rule_from_partition(p, "calibrated")
    assert isinstance(cal, GlobalThresholdRule)
    assert cal.threshold == p.calibration.threshold
    bare = fit_partition(X, 4, seed=0, env_id="toy", layout=LAYOUT)
    with pytest.raises(PartitionError, match="no calibrated threshold"):
        rule_from_partition(bare, "calibrated")
    with pytest.raises(PartitionError, match="unknown rule"):
        rule_from_partition(p, "nope")


def test_detector_one_and_batch_identical(detector_parts) -> None:  # type: ignore[no-untyped-def]
    """score_one over rows equals score_batch, field by field."""
    p, X = detector_parts
    for name in ("paper", "calibrated"):
        det = Detector(p, rule_from_partition(p, name))
        Y = np.vstack([X[:50], X[:50] + 0.5])
        batch = det.score_batch(Y)
        assert batch.alarm.any()
        for i, row in enumerate(Y):
            assert det.score_one(row) == batch[i]
        v = det.score_one(Y[0])
        assert isinstance(v, Verdict) and isinstance(v.alarm, bool)


def test_detector_paper_rule_semantics(detector_parts) -> None:  # type: ignore[no-untyped-def]
    """The paper rule alarms exactly when d exceeds the nearest cluster's radius."""
    p, X = detector_parts
    det = Detector(p, rule_from_partition(p, "paper"))
    b = det.score_batch(X)
    np.testing.assert_array_equal(b.alarm, b.distance > p.radii[b.nearest])


def test_detector_rejects_bad_input(detector_parts) -> None:  # type: ignore[no-untyped-def]
    """Wrong width, wrong rank, NaN, inf and strings are DetectorInputError (an RlguardError)."""
    p, _ = detector_parts
    det = Detector(p, rule_from_partition(p, "paper"))
    assert issubclass(DetectorInputError, RlguardError)
    with pytest.raises(DetectorInputError, match="width 6"):
        det.score_one(np.zeros(5))
    with pytest.raises(DetectorInputError, match="one row"):
        det.score_one(np.zeros((1, 6)))
    with pytest.raises(DetectorInputError, match="batch"):
        det.score_batch(np.zeros(6))
    bad = np.zeros(6)
    bad[3] = np.nan
    with pytest.raises(DetectorInputError, match="column 3"):
        det.score_one(bad)
    bad[3] = np.inf
    with pytest.raises(DetectorInputError, match="NaN or inf"):
        det.score_batch(bad[None, :])
    with pytest.raises(DetectorInputError, match="not numeric"):
        det.score_one(["a"] * 6)


def test_sequential_monitor_live_equals_replay(detector_parts) -> None:  # type: ignore[no-untyped-def]
    """A CUSUM over a partition: step by step with resets equals the recorded replay."""
    p, X = detector_parts
    clean_d, _ = p.score_batch(X[100:400])
    det = CusumDetector.from_clean(clean_d, np.repeat(np.arange(30), 10), 0.05, drift=0.5)
    mon = SequentialMonitor(p, det)
    Y = np.vstack([X[:40], X[:40] + 1.5])
    episodes = np.repeat([0, 1, 2, 3], 20)
    dist, stat, alarm = mon.score_episodes(Y, episodes)
    live = []
    for i, row in enumerate(Y):
        if i == 0 or episodes[i] != episodes[i - 1]:
            mon.reset()
        live.append(mon.score_one(row))
    assert [v.alarm for v in live] == alarm.tolist()
    assert [v.statistic for v in live] == stat.tolist()
    assert [v.distance for v in live] == dist.tolist()
    assert alarm[40:].any() and not alarm[:40].any()
    with pytest.raises(DetectorInputError):
        mon.score_one(np.zeros(3))


def test_values_too_large_to_score_are_an_input_error() -> None:
    """Finite but huge inputs (the squared distance overflows) are rejected, not scored as inf."""
    from monitor.detector import Detector
    from monitor.errors import DetectorInputError
    from monitor.features import TransitionLayout
    from monitor.partition import fit_partition
    from monitor.rules import PaperRadiusRule

    layout = TransitionLayout(2)
    X = np.random.default_rng(0).normal(size=(50, layout.width))
    partition = fit_partition(X, 4, seed=0, env_id="toy", layout=layout)
    detector = Detector(partition, PaperRadiusRule(partition.radii))
    with pytest.raises(DetectorInputError, match="too large"):
        detector.score_one(np.full(layout.width, 1e200))
