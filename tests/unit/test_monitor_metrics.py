"""Metric functions against values computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rlguard.evaluation.metrics import (
    adversarial_mask,
    auc,
    episode_outcomes,
    false_halts_per_100,
    mean_run_length,
    roc_curve,
    step_rates,
)


def test_adversarial_mask_includes_row_after_attack() -> None:
    """label != 0 perturbs s'; the next row of the same episode starts from it."""
    label = [0, 2, 0, 0, 3, 0, 1]
    episode = [0, 0, 0, 0, 0, 1, 1]
    # row 2 follows the attacked row 1; row 5 starts a new episode, so row 4's s' does not leak.
    assert adversarial_mask(label, episode).tolist() == [0, 1, 1, 0, 1, 0, 1]


def test_step_rates() -> None:
    """TPR and FPR per step; None without positives or negatives."""
    alarm = [1, 0, 1, 1, 0]
    pos = [1, 1, 0, 0, 0]
    assert step_rates(alarm, pos) == (0.5, pytest.approx(2 / 3))
    assert step_rates([0, 1], [0, 0]) == (None, 0.5)


def test_auc_by_hand() -> None:
    """Pairs (pos, neg): 3 of 4 ordered correctly -> 0.75; ties count one half."""
    assert auc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == 0.75
    assert auc([1.0, 1.0, 2.0], [0, 1, 1]) == 0.75
    assert auc([0.0, 0.0], [0, 1]) == 0.5
    assert auc([3.0, 1.0], [1, 0]) == 1.0
    assert auc([1.0, 2.0], [1, 1]) is None


def test_roc_curve_area_equals_auc() -> None:
    """The trapezoid area under roc_curve equals the rank AUC, endpoints (0,0) and (1,1)."""
    rng = np.random.default_rng(0)
    s = np.round(rng.normal(size=200), 1)  # ties on purpose
    pos = rng.random(200) < 0.3
    s[pos] += 0.7
    fpr, tpr, _ = roc_curve(s, pos)
    assert (fpr[0], tpr[0]) == (0.0, 0.0) and (fpr[-1], tpr[-1]) == (1.0, 1.0)
    area = float(np.sum((fpr[1:] - fpr[:-1]) * (tpr[1:] + tpr[:-1]) / 2))
    assert area == pytest.approx(auc(s, pos))


def test_episode_outcomes_by_hand() -> None:
    """Detection, pre-attack halts, misses, delays and unattacked episodes."""
    #        ep 0: attack from step 1, alarm step 3 -> delay 2
    #        ep 1: alarm at step 0, attack from step 2 -> pre-attack halt
    #        ep 2: attacked, no alarm -> miss
    #        ep 3: unattacked, alarm -> false halt of an unattacked episode
    #        ep 4: attack at step 0, alarm at 0 -> delay 0
    episode = [0, 0, 0, 0, 1, 1, 1, 2, 2, 3, 3, 4]
    pos = [0, 1, 1, 1, 0, 0, 1, 1, 1, 0, 0, 1]
    alarm = [0, 0, 0, 1, 1, 0, 1, 0, 0, 0, 1, 1]
    out = episode_outcomes(alarm, pos, episode)
    assert out.attacked_episodes == 4
    assert out.detected_episodes == 2
    assert out.pre_attack_alarm_episodes == 1
    assert out.delays == (2, 0)
    assert out.detection_rate == 0.5
    assert out.median_delay == 1.0
    assert out.p90_delay == pytest.approx(1.8)
    assert (out.unattacked_episodes, out.unattacked_alarm_episodes) == (1, 1)
    assert out.false_halts_per_100_unattacked == 100.0


def test_episode_outcomes_without_attacks() -> None:
    """No attacked episode: rates are None, not 0."""
    out = episode_outcomes([0, 1], [0, 0], [0, 1])
    assert out.detection_rate is None and out.median_delay is None


def test_false_halts_and_run_length() -> None:
    """2 of 4 clean episodes alarm (one alarms twice): 50 per 100, ARL = 8 steps / 2."""
    episode = [0, 0, 1, 1, 2, 2, 3, 3]
    alarm = [0, 1, 0, 0, 1, 1, 0, 0]
    assert false_halts_per_100(alarm, episode) == 50.0
    assert mean_run_length(alarm, episode) == 4.0
    assert mean_run_length([0, 0], [0, 1]) == math.inf
