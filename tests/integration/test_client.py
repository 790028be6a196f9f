"""`MonitoredEnv` and `Guard` against a real loopback router and a real monitor node."""

from __future__ import annotations

import contextlib
import io
import re
import threading
from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from examples.pendulum.attack import NoisyObservation
from rlguard.monitor.partition import Partition
from rlguard.services.client import AttackDetected, GuardError, MonitoredEnv, MonitoredVectorEnv
from rlguard.simulators.spaces import SpaceMismatchError

from .conftest import Hub, wildcard_monitor

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[2]
NOISE_SIGMA = 0.3


@pytest.fixture
def monitor(hub: Hub, pendulum_partition: Path) -> Iterator[threading.Event]:
    """A monitor node for every run; setting the yielded event stops it (the monitor is lost)."""
    with wildcard_monitor(hub, pendulum_partition) as stop:
        yield stop


def _readme_snippet() -> str:
    text = (REPO / "README.md").read_text()
    match = re.search(r"<!-- client-snippet -->\n```python\n(.*?)```\n<!-- /client-snippet -->",
                      text, re.DOTALL)
    assert match is not None, "README lost its client snippet"
    return match.group(1)


def test_readme_snippet_runs_clean_without_alarm(hub: Hub, monitor: threading.Event) -> None:
    """The README's snippet, as written (endpoint aside): 400 gated steps, no false alarm."""
    snippet = _readme_snippet()
    assert len(snippet.strip().splitlines()) < 15
    code = snippet.replace("tcp/127.0.0.1:7447", hub.endpoint)
    printed = io.StringIO()
    namespace: dict[str, object] = {}
    with contextlib.redirect_stdout(printed):
        exec(compile(code, "README-snippet", "exec"), namespace)
    assert namespace["t"] == 399
    assert "attack detected" not in printed.getvalue()
    # The last step ended episode 1 at its time limit: two whole episodes, none cut short.
    assert namespace["info"] == {"rlguard": {"episode": 2}}


def test_gated_scores_are_the_partitions_and_noise_is_caught(
        hub: Hub, monitor: threading.Event, pendulum_partition: Path) -> None:
    """Each step's info holds the partition's own distance of that transition; noise truncates."""
    partition = Partition.load(pendulum_partition)
    env = MonitoredEnv(gym.make("Pendulum-v1"), run_id="scored", connect=[hub.endpoint])
    env.action_space.seed(5)
    obs, _ = env.reset(seed=5)
    for _ in range(30):
        action = env.action_space.sample()
        nxt, reward, _, truncated, info = env.step(action)
        row = partition.layout.vectorize(obs, action, nxt, reward)
        distance, nearest = partition.score_batch(row[None, :])
        assert info["rlguard"]["distance"] == distance[0]
        assert info["rlguard"]["nearest_cluster"] == nearest[0]
        assert info["rlguard"]["alarm"] is False and truncated is False
        obs = nxt
    env.close()

    attacked = MonitoredEnv(NoisyObservation(gym.make("Pendulum-v1"), NOISE_SIGMA, seed=7),
                            run_id="attacked", connect=[hub.endpoint])
    attacked.action_space.seed(7)
    attacked.reset(seed=7)
    steps = 0
    terminated = truncated = False
    while not (terminated or truncated) and steps < 200:
        _, _, terminated, truncated, info = attacked.step(attacked.action_space.sample())
        steps += 1
    attacked.close()
    assert truncated is True and steps < 200  # ended by the alarm, not by the time limit
    assert info["rlguard"]["alarm"] is True
    assert info["rlguard"]["statistic"] > info["rlguard"]["threshold"]


def test_on_alarm_raise(hub: Hub, monitor: threading.Event) -> None:
    """`on_alarm="raise"` raises AttackDetected carrying the alarming score."""
    env = MonitoredEnv(NoisyObservation(gym.make("Pendulum-v1"), NOISE_SIGMA, seed=8),
                       run_id="raising", connect=[hub.endpoint], on_alarm="raise")
    env.action_space.seed(8)
    env.reset(seed=8)
    with pytest.raises(AttackDetected) as caught:
        for _ in range(200):
            env.step(env.action_space.sample())
    env.close()
    assert caught.value.score.alarm is True
    assert caught.value.score.run_id == "raising"


def test_lost_monitor_halts_or_continues(hub: Hub, monitor: threading.Event) -> None:
    """With the monitor gone, `halt` truncates at once and `continue` goes on, both flagged."""
    halting = MonitoredEnv(gym.make("Pendulum-v1"), run_id="halting", connect=[hub.endpoint])
    going_on = MonitoredEnv(gym.make("Pendulum-v1"), run_id="going-on", connect=[hub.endpoint],
                            on_monitor_loss="continue")
    for env in (halting, going_on):
        env.reset(seed=0)
        _, _, _, truncated, info = env.step(env.action_space.sample())
        assert info["rlguard"]["monitor_lost"] is False and truncated is False
    monitor.set()  # the monitor node stops; its liveliness token goes with it
    deadline = 100
    while halting.guard.monitor_alive and deadline:
        halting.guard.verdict(-1, timeout_s=0.05)
        deadline -= 1
    assert not halting.guard.monitor_alive
    _, _, _, truncated, info = halting.step(halting.action_space.sample())
    assert info["rlguard"]["monitor_lost"] is True and truncated is True
    _, _, _, truncated, info = going_on.step(going_on.action_space.sample())
    assert info["rlguard"]["monitor_lost"] is True and truncated is False
    halting.close()
    going_on.close()


def test_space_mismatch_and_no_monitor_are_clear_errors(hub: Hub,
                                                        pendulum_partition: Path) -> None:
    """An env unlike the partition's is refused before publishing; no monitor fails to open."""
    with pytest.raises(SpaceMismatchError, match=r"observation_space .*env has .*\[4\]"):
        MonitoredEnv(gym.make("CartPole-v1"), run_id="wrong", connect=[hub.endpoint],
                     partition=pendulum_partition)
    rescaled = gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), np.float32(-1), np.float32(1))
    with pytest.raises(SpaceMismatchError, match=r"action_space .*'high': \[2.0\].*\[1.0\]"):
        MonitoredEnv(rescaled, run_id="wrong", connect=[hub.endpoint],
                     partition=pendulum_partition)
    with pytest.raises(GuardError, match="no monitor for run 'alone'"):
        MonitoredEnv(gym.make("Pendulum-v1"), run_id="alone", connect=[hub.endpoint],
                     await_monitor_s=0.5)


def test_vector_env_guards_each_sub_env(hub: Hub, monitor: threading.Event,
                                        pendulum_partition: Path) -> None:
    """Two sub-envs, one under noise: only that one alarms and restarts; the clean one runs
    its 200 steps, ends by its time limit and starts its next episode on the next step."""
    envs = gym.vector.SyncVectorEnv([
        lambda: gym.make("Pendulum-v1"),
        lambda: NoisyObservation(gym.make("Pendulum-v1"), NOISE_SIGMA, seed=9),
    ])
    env = MonitoredVectorEnv(envs, run_id="vec", connect=[hub.endpoint],
                             partition=pendulum_partition)
    env.action_space.seed(9)
    env.reset(seed=9)
    alarm_steps, clean_ends = [], []
    partition = Partition.load(pendulum_partition)
    for t in range(202):
        _, _, _, truncated, infos = env.step(env.action_space.sample())
        clean, noisy = infos["rlguard"]
        assert clean["alarm"] is False and clean["monitor_lost"] is False
        if noisy["alarm"]:
            alarm_steps.append(t)
            assert truncated[1] and noisy["statistic"] > noisy["threshold"]
        if truncated[0]:
            clean_ends.append(t)
        if t == 200:  # the step after the time limit: a new episode, no transition yet
            assert clean == {"episode": 1, "monitor_lost": False, "alarm": False}
        else:
            assert clean["threshold"] == partition.threshold_of(partition.deployed)
            assert clean["episode"] == (1 if t > 200 else 0)
    env.close()
    assert clean_ends == [199]
    assert alarm_steps and alarm_steps[0] < 199


def test_given_up_steps_leave_no_scores_behind(hub: Hub, monitor: threading.Event) -> None:
    """A step waited for in vain: its score, arriving late, is dropped, not kept forever; the
    next step's score is delivered as usual. A guard the caller gave stays open."""
    from rlguard.services.client import Guard

    with Guard(run_id="late", connect=[hub.endpoint]) as guard:
        guard.start_episode([1.0, 0.0, 0.0], "Pendulum-v1")
        first = guard.publish([1.0, 0.0, 0.0], [0.5], [0.99, 0.1, 0.2], -0.1, False, False)
        assert guard.verdicts([first], timeout_s=0.0) is None  # given up at once
        second = guard.publish([0.99, 0.1, 0.2], [0.5], [0.98, 0.2, 0.3], -0.1, False, False)
        score = guard.verdict(second, timeout_s=10)
        assert score is not None and score.global_step == second == first + 1
        assert guard.scores == {}  # the first step's late score was not kept
        env = MonitoredEnv(gym.make("Pendulum-v1"), guard=guard)
        env.close()
        assert guard.bus is not None  # not closed by the wrapper it was lent to
