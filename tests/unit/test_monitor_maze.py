"""Fig. 3: a teleport <s21, up, s01> is caught over transitions and invisible over states."""

from __future__ import annotations

import numpy as np

from monitor.detector import Detector
from monitor.features import TransitionLayout
from monitor.partition import fit_partition
from monitor.rules import rule_from_partition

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


def test_teleport_caught_by_transitions_not_by_states() -> None:
    """Centroids = the legitimate transitions (resp. states), as in Section 6.2."""
    trans_layout = TransitionLayout(2)
    state_layout = TransitionLayout(2, kind="state")
    clean = CLEAN_PATH * 40  # 40 clean episodes (160 steps), then the attack
    trans = fit_partition(_rows(trans_layout, clean), 4, seed=0, env_id="maze", layout=trans_layout)
    states = fit_partition(
        _rows(state_layout, clean), 4, seed=0, env_id="maze", layout=state_layout
    )
    t_det = Detector(trans, rule_from_partition(trans, "paper"))
    s_det = Detector(states, rule_from_partition(states, "paper"))

    # Gamma^C over one clean episode and then the attacked step: flat at 0 before the attack.
    stream = [*CLEAN_PATH, TELEPORT]
    t_gamma = t_det.score_batch(_rows(trans_layout, stream))
    s_gamma = s_det.score_batch(_rows(state_layout, stream))
    assert (t_gamma.distance[:4] == 0).all() and not t_gamma.alarm[:4].any()
    assert (s_gamma.distance == 0).all() and not s_gamma.alarm.any()  # s01 is a known state
    teleport = t_det.score_one(_rows(trans_layout, [TELEPORT])[0])
    assert teleport.alarm
    assert teleport.distance == 1.0  # nearest legit transition is <s21, up, s11>: s' off by one
