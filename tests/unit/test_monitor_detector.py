"""Detector names, batch = stream bit for bit, combined p-values, and bad input."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from rlguard.monitor.detector import (
    Detector,
    DetectorInputError,
    DetectorSpec,
    Verdict,
    step_scores,
)
from rlguard.monitor.errors import MonitorError, PartitionError
from rlguard.monitor.scores import POOLED_SCORES
from rlguard.protocol.errors import RlguardError
from tests.hand_models import rotation_episodes, rotation_monitor


def test_spec_parse_and_validation() -> None:
    spec = DetectorSpec.parse("combined/window-8")
    assert (spec.score, spec.rule, spec.name) == ("combined", "window-8", "combined/window-8")
    assert spec.uses == POOLED_SCORES and DetectorSpec.parse("dynamics/step").uses == ("dynamics",)
    assert DetectorSpec.parse("centroid/window-08").name == "centroid/window-8"  # normalised
    assert DetectorSpec.parse("centroid/cusum").name == "centroid/cusum-1"
    assert DetectorSpec.parse("centroid/paper").make_rule().reads_evidence is False
    with pytest.raises(PartitionError, match="named <score>/<rule>"):
        DetectorSpec.parse("centroid")
    with pytest.raises(PartitionError, match="unknown score 'euclid'"):
        DetectorSpec.parse("euclid/step")
    with pytest.raises(MonitorError, match="unknown rule 'nope'"):
        DetectorSpec.parse("centroid/nope")
    with pytest.raises(PartitionError, match="use 'centroid/paper'"):
        DetectorSpec.parse("mahalanobis/paper")


def _stream_with_attack() -> tuple[np.ndarray, np.ndarray]:
    """Eight fresh episodes; from step 15 of the odd ones s' is 0.3 off."""
    X, ep = rotation_episodes(8, 30, seed=21, first_episode=500)
    step = np.tile(np.arange(30), 8)
    odd = (ep % 2 == 1) & (step >= 15)
    X[odd, 4] += 0.3
    X[odd & (step > 15), 1] += 0.3
    return X, ep


def test_score_episodes_equals_score_one_for_every_detector() -> None:
    """The live path (reset per episode, one row at a time) reproduces the recorded verdicts
    bit for bit, for every calibrated detector and the paper's rule."""
    p = rotation_monitor().partition
    X, ep = _stream_with_attack()
    assert len(p.detector_names) == 25
    alarms = 0
    for name in p.detector_names:
        det = Detector(p, name)
        batch = det.score_episodes(X, ep)
        stream = det.stream()
        for i, row in enumerate(X):
            if i == 0 or ep[i] != ep[i - 1]:
                stream.reset()
            assert stream.score_one(row) == batch[i], (name, i)
        alarms += int(batch.alarm.sum())
    assert alarms > 0  # the comparison covers alarms too


def test_enter_resets_only_on_a_new_episode() -> None:
    """`enter(e)` per transition (a stream whose episode starts may be missed) gives the same
    verdicts as a reset at each start; re-entering the current episode keeps the evidence."""
    det = Detector(rotation_monitor().partition, "combined/cusum-1")
    X, ep = _stream_with_attack()
    batch = det.score_episodes(X, ep)
    stream = det.stream()
    assert stream.episode is None
    out = []
    for row, e in zip(X, ep.tolist(), strict=True):
        stream.enter(e)
        assert stream.episode == e
        out.append(stream.score_one(row))
    assert out == [batch[i] for i in range(len(X))]
    assert batch.statistic.max() > 0  # evidence accumulated within episodes
    stream.enter(int(ep[-1]))  # the same episode again: nothing reset
    assert stream.rule.statistic == batch.statistic[-1]


def test_verdict_fields() -> None:
    """Threshold from the partition; alarm = statistic > threshold; the paper's alarm is
    d > beta_j whatever the detector."""
    p = rotation_monitor().partition
    X, ep = _stream_with_attack()
    det = Detector(p)
    assert det.name == p.deployed and det.threshold == p.calibrated(p.deployed).threshold
    b = det.score_episodes(X, ep)
    np.testing.assert_array_equal(b.alarm, b.statistic > det.threshold)
    v = b[3]
    assert isinstance(v, Verdict) and v.threshold == det.threshold
    assert v.paper_alarm == (v.distance > v.radius) and v.radius == p.radii[v.nearest]
    paper = Detector(p, "centroid/paper").score_episodes(X, ep)
    assert paper.threshold == 0.0
    np.testing.assert_array_equal(paper.statistic, paper.steps.distance - paper.steps.radius)
    np.testing.assert_array_equal(paper.alarm, paper.steps.distance > p.radii[paper.steps.nearest])
    assert det.describe() == {"detector": p.deployed, "threshold": det.threshold,
                              "partition_id": p.partition_id}


def test_combined_is_bonferroni_of_the_base_p_values() -> None:
    """p = min(1, 3 min_i p_i), evidence -log p; the base scores are computed once."""
    p = rotation_monitor().partition
    X, _ = _stream_with_attack()
    steps = step_scores(p, X, ("combined", *POOLED_SCORES))
    expected = np.minimum(1.0, 3 * np.minimum.reduce([steps[s].p_value for s in POOLED_SCORES]))
    np.testing.assert_array_equal(steps["combined"].p_value, expected)
    np.testing.assert_array_equal(steps["combined"].score, -np.log(expected))
    assert (steps["combined"].p_value == 1.0).any() and (steps["combined"].p_value < 0.01).any()
    for s in POOLED_SCORES:  # each base score's p-value is its reference's, in its stratum
        ref = p.references[s]
        np.testing.assert_array_equal(steps[s].p_value,
                                      ref.p_values(steps[s].score, steps[s].distance))


def test_detector_needs_a_deployed_or_named_calibrated_detector() -> None:
    p = rotation_monitor().partition
    # An equivalent spelling finds the calibrated detector under its one name.
    det = Detector(p, "mahalanobis/window-04")
    assert det.name == "mahalanobis/window-4"
    assert det.threshold == p.calibrated("mahalanobis/window-4").threshold  # type: ignore[union-attr]
    with pytest.raises(PartitionError, match="no calibrated detector 'centroid/window-5'"):
        Detector(p, "centroid/window-5")
    with pytest.raises(PartitionError, match="deploys no detector"):
        Detector(replace(p, deployed=None))
    bare = replace(p, score_models={"centroid": p.score_models["centroid"]},
                   references={"centroid": p.references["centroid"]})
    with pytest.raises(PartitionError, match="no fitted and referenced mahalanobis, dynamics"):
        Detector(bare, "combined/step").score_episodes(*_stream_with_attack())


@pytest.mark.parametrize("name", ["centroid/step", "mahalanobis/window-8", "dynamics/cusum-1",
                                  "combined/page-hinkley-1", "centroid/paper"])
def test_bad_input_is_a_clear_detector_input_error(name: str) -> None:
    """Wrong width or rank, NaN, inf, strings and values whose score overflows."""
    det = Detector(rotation_monitor().partition, name)
    stream = det.stream()
    assert issubclass(DetectorInputError, RlguardError)
    with pytest.raises(DetectorInputError, match="width 6, got shape \\(5,\\)"):
        stream.score_one(np.zeros(5))
    with pytest.raises(DetectorInputError, match="one row"):
        stream.score_one(np.zeros((1, 6)))
    with pytest.raises(DetectorInputError, match="batch"):
        det.score_episodes(np.zeros(6), [0])
    bad = np.zeros(6)
    bad[3] = np.nan
    with pytest.raises(DetectorInputError, match="NaN or inf \\(row 0, column 3\\)"):
        stream.score_one(bad)
    rows = np.zeros((4, 6))
    rows[2, 5] = np.inf
    with pytest.raises(DetectorInputError, match="row 2, column 5"):
        det.score_episodes(rows, [0, 0, 0, 0])
    with pytest.raises(DetectorInputError, match="not numeric"):
        stream.score_one(["a"] * 6)
    huge = np.zeros(6)
    huge[1] = 1e200
    with pytest.raises(DetectorInputError, match="score overflows for row 0"):
        stream.score_one(huge)
    with pytest.raises(DetectorInputError, match="overflows for row 1"):
        det.score_episodes(np.vstack([np.zeros(6), huge]), [0, 0])
    # The reward column is no input of the forward model, but every verdict reports the
    # centroid distance: that overflowing is an input error for every detector too.
    reward = np.zeros(6)
    reward[5] = 1e200
    with pytest.raises(DetectorInputError, match="overflows for row 0"):
        stream.score_one(reward)


def test_a_bad_row_leaves_the_stream_state_alone() -> None:
    """A rejected transition changes nothing: the stream continues as if it never came."""
    det = Detector(rotation_monitor().partition, "combined/cusum-1")
    X, ep = _stream_with_attack()
    rows = X[ep == 501]
    reference = det.score_episodes(rows, np.zeros(len(rows)))
    stream = det.stream()
    stream.reset()
    out = []
    for i, row in enumerate(rows):
        if i % 5 == 0:
            for bad in (np.full(6, np.nan), np.full(6, 1e300), np.zeros(3)):
                with pytest.raises(DetectorInputError):
                    stream.score_one(bad)
        out.append(stream.score_one(row))
    assert out == [reference[i] for i in range(len(rows))]
    assert reference.alarm.any()


def test_a_stream_snapshot_resumes_elsewhere_bit_for_bit() -> None:
    """The monitor hands a run's evidence to its successor as `snapshot()`: restored in
    another stream (of another Detector object) mid-episode, the verdicts go on unchanged."""
    import msgpack

    p = rotation_monitor().partition
    X, ep = _stream_with_attack()
    for name in ("mahalanobis/window-8", "dynamics/cusum-1", "combined/page-hinkley-1"):
        det = Detector(p, name)
        unbroken = det.stream()
        expected = []
        for i, row in enumerate(X):
            unbroken.enter(int(ep[i]))
            expected.append(unbroken.score_one(row))
        for cut in (17, 45, 76):  # mid-episode, where the statistic has memory
            before = det.stream()
            for i in range(cut):
                before.enter(int(ep[i]))
                before.score_one(X[i])
            after = Detector(p, name).stream()
            after.restore(msgpack.unpackb(msgpack.packb(before.snapshot())))
            for i in range(cut, len(X)):
                after.enter(int(ep[i]))
                assert after.score_one(X[i]) == expected[i], (name, cut, i)
    with pytest.raises(DetectorInputError, match="cannot resume"):
        Detector(p, "dynamics/cusum-1").stream().restore(
            Detector(p, "mahalanobis/window-8").stream().snapshot())
    with pytest.raises(DetectorInputError, match="episode"):
        det.stream().restore({"rule": det.stream().rule.label, "episode": "3",
                              "state": det.stream().rule.state()})
