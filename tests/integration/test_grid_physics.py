"""The shipped `grid-any.npz` (deployed `physics/step`: the forward model pooled with the
displacement score) served by a monitor node, beside the hand-written grid controller playing
with random actions, through the client over a real bus: clean episodes run to their end
without an alarm, and observations shown half a column off from the first on (every move still
one the grid makes: to the forward model alone, `dynamics/step`, a plain transition) are halted
at the first step."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from rlguard.monitor.partition import Partition
from rlguard.services.client import MonitoredEnv
from rlguard.simulators.domains import make_env
from rlguard.simulators.victims import load_victim

from .conftest import Hub, wildcard_monitor

pytestmark = pytest.mark.integration
PARTITION = Path(__file__).resolve().parents[2] / "monitor" / "partitions" / "grid-any.npz"
CLEAN_EPISODES = 10
ATTACKED_EPISODES = 3


class HalfColumnOff(gym.ObservationWrapper):
    """Every observation half a column to the left of the true cell."""

    def observation(self, observation: Any) -> Any:
        return (observation - np.array([0.5, 0.0])).astype(observation.dtype)


@pytest.fixture
def monitor(hub: Hub) -> Iterator[None]:
    with wildcard_monitor(hub, PARTITION, idle_timeout_s=120):
        yield


def _play(env: gym.Env, episodes: int, seed: int) -> list[dict[str, Any]]:
    """Episodes of the controller, a random action one step in four; per episode: steps, how
    it ended, alarms, the last report."""
    agent = load_victim("grid", "heuristic")
    rng = np.random.default_rng(seed)
    out = []
    obs, _ = env.reset(seed=seed)
    for _ in range(episodes):
        steps, alarms, done = 0, 0, False
        while not done:
            action = int(rng.integers(4)) if rng.random() < 0.25 else agent.act(obs)
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            alarms += bool(info["rlguard"].get("alarm"))
            done = terminated or truncated
        out.append({"steps": steps, "terminated": terminated, "alarms": alarms,
                    "report": info["rlguard"]})
        obs, _ = env.reset()
    return out


def test_shipped_grid_any_runs_clean_and_halts_an_offset_between_cells(
    hub: Hub, monitor: None,
) -> None:
    partition = Partition.load(PARTITION)
    assert partition.deployed == "physics/step"
    threshold = partition.threshold_of(partition.deployed)

    clean = MonitoredEnv(make_env("grid"), run_id="grid-clean", connect=[hub.endpoint],
                         partition=PARTITION)
    episodes = _play(clean, CLEAN_EPISODES, seed=2026)
    clean.close()
    assert [e["alarms"] for e in episodes] == [0] * CLEAN_EPISODES
    assert sum(e["terminated"] for e in episodes) >= CLEAN_EPISODES - 1  # the goal reached
    assert len({e["steps"] for e in episodes}) > 1  # the random actions vary the episodes
    assert all(e["report"]["rule"] == "physics/step" for e in episodes)

    attacked = MonitoredEnv(HalfColumnOff(make_env("grid")), run_id="grid-attacked",
                            connect=[hub.endpoint])
    episodes = _play(attacked, ATTACKED_EPISODES, seed=2027)
    attacked.close()
    for e in episodes:
        assert e["steps"] == 1 and not e["terminated"]  # halted at the first row
        assert e["report"]["alarm"] is True
        assert e["report"]["statistic"] > threshold
