"""CUSUM and Page-Hinkley over Gamma^C: change points, clean streams, stream = batch."""

from __future__ import annotations

import math

import numpy as np
import pytest

from monitor.sequential import CusumDetector, PageHinkleyDetector, SequentialDetector

CHANGE = 60
LENGTH = 120


def _clean_streams(n_episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    d = np.abs(rng.normal(0.0, 0.1, size=n_episodes * LENGTH))
    return d, np.repeat(np.arange(n_episodes), LENGTH)


def _changed_stream(seed: int, shift: float) -> np.ndarray:
    d, _ = _clean_streams(1, seed)
    d[CHANGE:] += shift
    return d


DETECTORS = [
    lambda d, ep: CusumDetector.from_clean(d, ep, 0.01, drift=0.5),
    lambda d, ep: PageHinkleyDetector.from_clean(d, ep, 0.01, delta=0.5),
    lambda d, ep: CusumDetector.from_clean(d, ep, 0.01, drift=2.0, score="pvalue"),
    lambda d, ep: PageHinkleyDetector.from_clean(d, ep, 0.01, delta=2.0, score="pvalue"),
]
IDS = ["cusum", "page-hinkley", "cusum-p", "page-hinkley-p"]


@pytest.mark.parametrize("make", DETECTORS, ids=IDS)
def test_detects_change_within_bound(make) -> None:  # type: ignore[no-untyped-def]
    """A mean shift of 3 clean sigmas (0.18) is caught within 10 steps, never before it."""
    det: SequentialDetector = make(*_clean_streams(200, seed=1))
    for seed in range(100, 110):
        _, alarm = det.run(_changed_stream(seed, 0.18), np.zeros(LENGTH, dtype=int))
        first = int(np.argmax(alarm)) if alarm.any() else None
        assert first is not None and CHANGE <= first <= CHANGE + 10, (seed, first)


@pytest.mark.parametrize("make", DETECTORS, ids=IDS)
def test_no_alarm_on_clean_stream(make) -> None:  # type: ignore[no-untyped-def]
    """Calibrated for 1 false halt per 100 episodes: a fixed-seed clean episode stays quiet,
    and over 300 fresh clean episodes the false-halt rate is near the target."""
    det: SequentialDetector = make(*_clean_streams(400, seed=2))
    _, alarm = det.run(*_clean_streams(1, seed=3))
    assert not alarm.any()
    d, ep = _clean_streams(300, seed=4)
    _, alarm = det.run(d, ep)
    halted = np.unique(ep[alarm]).size
    assert halted <= 9  # 3 expected at 1 %; 9 is far in the tail


@pytest.mark.parametrize("make", DETECTORS, ids=IDS)
def test_update_and_run_identical(make) -> None:  # type: ignore[no-untyped-def]
    """Per-step update() with a reset per episode gives the batch run()'s alarms exactly."""
    det: SequentialDetector = make(*_clean_streams(100, seed=5))
    d = np.concatenate([_changed_stream(7, 0.3), _changed_stream(8, 0.1)])
    ep = np.repeat([0, 1], LENGTH)
    stat, alarm = det.run(d, ep)
    live_alarm, live_stat = [], []
    for i, (di, ei) in enumerate(zip(d, ep, strict=True)):
        if i == 0 or ei != ep[i - 1]:
            det.reset()
        live_alarm.append(det.update(di))
        live_stat.append(det.statistic)
    assert alarm.tolist() == live_alarm
    assert stat.tolist() == live_stat


def test_reset_per_episode() -> None:
    """Evidence does not carry across episodes: reset zeroes the statistic."""
    det = CusumDetector(reference=np.array([-1.0, 1.0]), score="zscore", threshold=3.0, drift=0.0)
    assert [det.update(1.0) for _ in range(3)] == [False, False, False]
    det.reset()
    assert det.statistic == 0.0
    _, alarm = det.run([1.0, 1.0, 1.0, 1.0, 1.0], [0, 0, 1, 1, 1])
    assert not alarm.any()
    _, alarm = det.run([1.0, 1.0, 1.0, 1.0], [0, 0, 0, 0])
    assert alarm.tolist() == [False, False, False, True]


def test_cusum_by_hand() -> None:
    """z-scores: S_t = max(0, S + (d - mu)/sigma - drift), reference mean 1, std 2."""
    det = CusumDetector(reference=np.array([-1.0, 3.0]), score="zscore", drift=0.5)
    assert (det.mu0, det.sigma0, det.mean0) == (1.0, 2.0, 0.0)
    stat, _ = det.run([1.0, 5.0, 0.0, 4.0], [0, 0, 0, 0])
    assert stat.tolist() == [0.0, 1.5, 0.5, 1.5]


def test_pvalue_score_by_hand() -> None:
    """x = -log((1 + #{clean >= d}) / (n + 1)); bounded by log(n + 1)."""
    det = CusumDetector(reference=np.array([1.0, 2.0, 3.0, 4.0]), score="pvalue")
    assert det.transform(2.5) == pytest.approx(-math.log(3 / 5))
    assert det.transform(10.0) == pytest.approx(math.log(5))
    assert det.transform(0.0) == 0.0
    assert det.transform(3.0) == pytest.approx(-math.log(3 / 5))  # ties count as at least
    expected_mean = np.mean([-math.log(p / 5) for p in (5, 4, 3, 2)])
    assert det.mean0 == pytest.approx(expected_mean)


def test_page_hinkley_by_hand() -> None:
    """m_t accumulates x - running mean - delta; the statistic is m_t - min m."""
    det = PageHinkleyDetector(
        reference=np.array([-1.0, 1.0]), score="zscore", delta=0.0, prior_weight=0.0
    )
    stat, _ = det.run([1.0, 3.0, 2.0], [0, 0, 0])
    # means 1, 2, 2 -> m = 0, 1, 1 -> min 0
    assert stat.tolist() == [0.0, 1.0, 1.0]


@pytest.mark.parametrize("score", ["pvalue", "zscore"])
def test_constant_zero_clean_stream(score: str) -> None:
    """All-zero clean distances (the grid): any positive distance alarms at once."""
    det = CusumDetector.from_clean(
        np.zeros(50),
        np.repeat(np.arange(5), 10),
        0.01,
        drift=2.0 if score == "pvalue" else 5.0,  # p-value evidence is capped at log(51)
        score=score,  # type: ignore[arg-type]
    )
    _, alarm = det.run([0.0, 0.0, 1.0, 0.0], [0, 0, 0, 0])
    assert alarm[:3].tolist() == [False, False, True]  # the first alarm halts the episode
