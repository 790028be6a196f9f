"""A policy-independent partition beside an agent it was never fitted on, through the client.

The scenario of issue 11's judging: `MonitoredEnv` on MountainCar-v0, a monitor node serving
the shipped `monitor/partitions/mountaincar-any.npz` with the detector it deploys, and an agent
of another kind than every behaviour the partition was fitted on (the hand-written controller,
`simulators.heuristics`). Clean episodes run to their end without an alarm; under the paper's
uniform attack, applied by this test's own wrapper, the episode is halted.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from rlguard.monitor.partition import Partition
from rlguard.services.client import MonitoredEnv
from rlguard.simulators.domains import get_domain
from rlguard.simulators.victims import load_victim, policy_identity

from .conftest import Hub, wildcard_monitor

pytestmark = pytest.mark.integration
PARTITION = Path(__file__).resolve().parents[2] / "monitor" / "partitions" / "mountaincar-any.npz"
CLEAN_EPISODES = 10
ATTACKED_EPISODES = 3


class UniformPerturbation(gym.ObservationWrapper):
    """The paper's uniform attack: every observation shifted by one of the domain's
    perturbation vectors, drawn uniformly at random."""

    def __init__(self, env: gym.Env, vectors: np.ndarray, seed: int) -> None:
        super().__init__(env)
        self.vectors = vectors
        self.rng = np.random.default_rng(seed)

    def observation(self, observation: Any) -> Any:
        shift = self.vectors[self.rng.integers(len(self.vectors))]
        return (observation + shift).astype(observation.dtype)


@pytest.fixture
def monitor(hub: Hub) -> Iterator[None]:
    with wildcard_monitor(hub, PARTITION, idle_timeout_s=120):
        yield


def _play(env: MonitoredEnv, episodes: int, seed: int) -> list[dict[str, Any]]:
    """Episodes of the controller; per episode: steps, how it ended, alarms, last report."""
    agent = load_victim("mountaincar", "heuristic")
    out = []
    obs, _ = env.reset(seed=seed)
    for _ in range(episodes):
        steps, alarms, done = 0, 0, False
        while not done and steps < 300:
            obs, _, terminated, truncated, info = env.step(agent.act(obs))
            steps += 1
            alarms += bool(info["rlguard"].get("alarm"))
            done = terminated or truncated
        out.append({"steps": steps, "terminated": terminated, "truncated": truncated,
                    "alarms": alarms, "report": info["rlguard"]})
        obs, _ = env.reset()
    return out


def test_unseen_agent_runs_clean_and_is_halted_under_attack(hub: Hub, monitor: None) -> None:
    partition = Partition.load(PARTITION)
    assert partition.meta["policy_specific"] is False
    assert policy_identity("mountaincar", "heuristic") not in partition.meta["policies"]
    threshold = partition.threshold_of(partition.deployed)

    clean = MonitoredEnv(gym.make("MountainCar-v0"), run_id="unseen-clean",
                         connect=[hub.endpoint], partition=PARTITION)
    episodes = _play(clean, CLEAN_EPISODES, seed=2024)
    clean.close()
    assert [e["alarms"] for e in episodes] == [0] * CLEAN_EPISODES
    # Every episode ended by the env (the flag, or the 200-step limit), none by the monitor.
    assert all(e["terminated"] or e["steps"] == 200 for e in episodes)
    assert sum(e["terminated"] for e in episodes) >= CLEAN_EPISODES - 1  # the agent is good
    assert all(e["report"]["rule"] == partition.deployed for e in episodes)
    assert all(e["report"]["threshold"] == threshold for e in episodes)

    vectors = get_domain("mountaincar").perturbations
    attacked = MonitoredEnv(UniformPerturbation(gym.make("MountainCar-v0"), vectors, seed=7),
                            run_id="unseen-attacked", connect=[hub.endpoint])
    episodes = _play(attacked, ATTACKED_EPISODES, seed=2025)
    attacked.close()
    for e in episodes:
        assert e["truncated"] and not e["terminated"] and e["steps"] < 200  # halted
        assert e["report"]["alarm"] is True
        assert e["report"]["statistic"] > threshold
