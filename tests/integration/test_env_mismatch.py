"""A monitor serving a partition of another env refuses the run and says why (the new user's
MountainCarContinuous controller against the discrete MountainCar partition: same observation
width, one action feature each, every clean step an alarm before)."""

from __future__ import annotations

import gymnasium as gym
import pytest

from rlguard.services.client import GuardError, MonitoredEnv, MonitoredVectorEnv

from .conftest import SHIPPED, Hub, wildcard_monitor

pytestmark = pytest.mark.integration


def test_a_continuous_mountaincar_is_refused_by_the_discrete_partition(hub: Hub) -> None:
    with wildcard_monitor(hub, SHIPPED / "mountaincar-any.npz"):
        env = MonitoredEnv(gym.make("MountainCarContinuous-v0"), run_id="continuous",
                           connect=[hub.endpoint])
        try:
            env.reset(seed=0)
            with pytest.raises(GuardError, match=(
                    r"monitor rejected this run's stream: run 'continuous' refused: the episode "
                    r"declares env 'MountainCarContinuous-v0' with action_space \{'type': "
                    r"'Box'.*fitted on env 'mountaincar' with "
                    r"\{'n': 3, 'start': 0, 'type': 'Discrete'")):
                env.step(env.action_space.sample())
        finally:
            env.close()
        # The same monitor scores the env it was fitted for (its gymnasium id, not the
        # domain's name) without a word.
        good = MonitoredEnv(gym.make("MountainCar-v0"), run_id="discrete",
                            connect=[hub.endpoint])
        try:
            good.reset(seed=0)
            for _ in range(5):
                *_, info = good.step(1)
                assert info["rlguard"]["rule"] is not None
        finally:
            good.close()


def test_a_vector_env_of_another_env_is_refused(hub: Hub) -> None:
    with wildcard_monitor(hub, SHIPPED / "mountaincar-any.npz"):
        envs = gym.vector.SyncVectorEnv([lambda: gym.make("MountainCarContinuous-v0")] * 2)
        env = MonitoredVectorEnv(envs, run_id="fleet", connect=[hub.endpoint])
        try:
            env.reset(seed=[0, 1])
            with pytest.raises(GuardError, match=r"refused: the episode declares env "
                               r"'MountainCarContinuous-v0' with action_space"):
                env.step([[0.5], [-0.5]])
        finally:
            env.close()
