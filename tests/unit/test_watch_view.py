"""`rlguard watch`'s view of a vector env's run: its lanes, and the block row to look at."""

from __future__ import annotations

import numpy as np

from rlguard.protocol import EpisodeStart, ScoreBlock, TransitionBlock
from rlguard.services.commands.operate import RunView


def _score_block(alarm: list[int]) -> ScoreBlock:
    n = len(alarm)
    ints = {name: np.arange(n, dtype="<i8").tobytes()
            for name in ("lane", "episode", "step", "global_step", "nearest_cluster")}
    floats = {name: np.linspace(0.1, 0.9, n).tobytes()
              for name in ("distance", "paper_threshold", "statistic", "score", "p_value")}
    return ScoreBlock(run_id="fleet", rows=n, rule="dynamics/window-4", partition_id="p",
                      threshold=0.5, alarm=bytes(alarm), paper_alarm=bytes(n), **ints, **floats)


def test_the_view_follows_each_lane_and_shows_the_alarmed_row() -> None:
    view = RunView("fleet")
    for lane in range(3):
        view.take(EpisodeStart(run_id="fleet", episode=0, global_step=0, domain="d",
                               observation=[0.0], lane=lane))
    view.take(TransitionBlock.pack(
        "fleet", lane=[0, 1, 2], episode=[0, 0, 3], step=[4, 9, 0], global_step=[0, 1, 2],
        s=np.zeros((3, 1)), a=[[0.5], [1.0], [-1.0]], s_next=np.zeros((3, 1)), r=[0, 0, 0],
        terminated=[0, 0, 0], truncated=[0, 0, 0]))
    view.take(_score_block([0, 1, 0]))
    lines = view.lines()
    assert lines[0] == ("run fleet: 3 lanes, 3 transitions, 3 scores, 0 alarms, "
                        "0 rejected inputs")
    assert lines[1] == "  3 lanes: 0: episode 0 step 5, 1: episode 0 step 10, 2: episode 3 step 1"
    assert view.last is not None and (view.last.lane, view.last.alarm) == (1, True)
    assert lines[2].startswith("  last score: lane 1 step 1 0.5 / threshold 0.5")
