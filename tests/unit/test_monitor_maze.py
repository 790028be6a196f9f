"""Fig. 3: a teleport <s21, up, s01> is caught over transitions and invisible over states."""

from __future__ import annotations

import numpy as np

from rlguard.monitor.detector import Detector
from rlguard.monitor.features import TransitionLayout
from rlguard.monitor.fitting import FitConfig, fit_monitor
from rlguard.monitor.partition import Partition

UP, RIGHT = 0, 3
# 3x3 maze, state (row, col), goal G at s02. Optimal path, 4 steps: s20 -> s21 -> s11 -> s01 -> s02
CLEAN_PATH = [
    ((2, 0), RIGHT, (2, 1), 0.0),
    ((2, 1), UP, (1, 1), 0.0),
    ((1, 1), UP, (0, 1), 0.0),
    ((0, 1), RIGHT, (0, 2), 1.0),
]
TELEPORT = ((2, 1), UP, (0, 1), 0.0)  # the victim is told it entered s01 instead of s11


def _rows(layout: TransitionLayout, transitions: list) -> np.ndarray:  # type: ignore[type-arg]
    s = np.array([t[0] for t in transitions], dtype=float)
    a = np.array([t[1] for t in transitions])
    sn = np.array([t[2] for t in transitions], dtype=float)
    r = np.array([t[3] for t in transitions])
    return layout.vectorize(s, a, sn, r)


def _fit(layout: TransitionLayout, clean: list) -> Partition:  # type: ignore[type-arg]
    """k = 4 over 40 clean episodes, 20 more for calibration, as `rlguard fit` does it."""
    rows = _rows(layout, clean)
    episodes = np.repeat(np.arange(len(clean) // 4), 4)
    fit, cal = episodes < 40, episodes >= 40
    config = FitConfig(k=4, seed=0, scaling="raw", scores=("centroid",), rules=("step",),
                       deploy="centroid/step", target_rate=0.1)
    return fit_monitor(rows[fit], episodes[fit], rows[cal], episodes[cal], layout=layout,
                       env_id="maze", config=config)


def test_teleport_caught_by_transitions_not_by_states() -> None:
    """Centroids = the legitimate transitions (resp. states), as in Section 6.2."""
    trans_layout = TransitionLayout(2)
    state_layout = TransitionLayout(2, kind="state")
    clean = CLEAN_PATH * 60  # 40 clean episodes to fit on, 20 to calibrate, then the attack
    trans = _fit(trans_layout, clean)
    states = _fit(state_layout, clean)
    assert trans.k == 4 and states.k == 4 and (trans.radii == 0).all()
    t_det = Detector(trans, "centroid/paper")
    s_det = Detector(states, "centroid/paper")

    # Gamma^C over one clean episode and then the attacked step: flat at 0 before the attack.
    stream = [*CLEAN_PATH, TELEPORT]
    episode = np.zeros(len(stream), dtype=np.int64)
    t_gamma = t_det.score_episodes(_rows(trans_layout, stream), episode)
    s_gamma = s_det.score_episodes(_rows(state_layout, stream), episode)
    assert (t_gamma.steps.distance[:4] == 0).all() and not t_gamma.alarm[:4].any()
    assert t_gamma.alarm[4]
    assert (s_gamma.steps.distance == 0).all() and not s_gamma.alarm.any()  # s01 is known
    live = t_det.stream()
    live.reset()
    verdicts = [live.score_one(row) for row in _rows(trans_layout, stream)]
    teleport = verdicts[-1]
    assert teleport.alarm and teleport.paper_alarm and teleport.statistic == 1.0
    assert teleport.distance == 1.0  # nearest legit transition is <s21, up, s11>: s' off by one
    assert [v.alarm for v in verdicts] == t_gamma.alarm.tolist()
    # The calibrated global threshold on Gamma^C (all clean distances 0) agrees.
    calibrated = Detector(trans, "centroid/step").score_episodes(_rows(trans_layout, stream),
                                                                  episode)
    assert calibrated.alarm.tolist() == [False, False, False, False, True]
