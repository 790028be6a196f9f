"""What a new user hit (#23 item 6): both peers' env checkers on a `MonitoredEnv`, a client
with no monitor saying so at once, and a lost monitor under `on_monitor_loss="halt"` waited
for (bounded) instead of ending a train of one-step episodes. Real router, real monitor."""

from __future__ import annotations

import logging
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import pytest
from gymnasium.utils.env_checker import check_env as gymnasium_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from rlguard.services.client import GuardError, MonitoredEnv
from rlguard.services.runner import run_node
from rlguard.services.settings import MonitorNodeSettings

from .conftest import Hub, wildcard_monitor

pytestmark = pytest.mark.integration


class _Times(logging.Handler):
    """When each guard warning was logged, and what it said."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.records: list[tuple[float, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append((time.monotonic(), record.getMessage()))


@pytest.fixture
def said() -> Iterator[_Times]:
    handler = _Times()
    logger = logging.getLogger("rlguard.services.client")
    logger.addHandler(handler)
    try:
        yield handler
    finally:
        logger.removeHandler(handler)


def _checked(env: gym.Env) -> list[str]:
    """The warnings gymnasium's and SB3's checkers give on `env` (either raises on a fault)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # Rendering needs pygame, an extra of gymnasium, not of rlguard.
        gymnasium_check_env(env, skip_render_check=True)
        sb3_check_env(env, warn=True)
    # gym.make's own wrappers get gymnasium's note that it was handed a wrapper, too.
    return [str(w.message) for w in caught if "has a wrapper applied" not in str(w.message)]


def test_gymnasium_and_sb3_check_env_pass(hub: Hub, pendulum_partition: Path,
                                          cartpole_partition: Path) -> None:
    """gymnasium's `check_env` (it steps twice after the same seeded reset and compares the
    infos) and SB3's pass on a gated MonitoredEnv of a Box and of a Discrete action, with no
    warning the bare env does not get: a step's report is the transition's verdict alone, no
    run counter or stamp; the policy caveat, when the monitor gives one, is on every report
    of the run."""
    cases = ((pendulum_partition, "Pendulum-v1", None), (cartpole_partition, "CartPole-v1",
                                                          "not-the-fitted-agent"))
    for partition, env_id, policy in cases:
        with wildcard_monitor(hub, partition):
            env = MonitoredEnv(gym.make(env_id), run_id=f"checked-{env_id}",
                               connect=[hub.endpoint], policy=policy)
            guarded = _checked(env)
            # Just what the bare env gets (e.g. SB3's advice on Pendulum's [-2, 2] actions).
            assert guarded == _checked(gym.make(env_id)), env_id
            _, info = env.reset(seed=1)
            _, _, _, _, info = env.step(env.action_space.sample())
            report = info["rlguard"]
            assert report["monitor_lost"] is False and "distance" in report
            assert not {"episode", "global_step", "session", "digest"} & set(report)
            assert env.guard.episode > 0 and env.guard.global_step > 1  # the counters
            if policy is not None:
                assert "fitted on other policies than not-the-fitted-agent" in report["warning"]
                assert env.warning == report["warning"]
            else:
                assert "warning" not in report
            env.close()


def test_no_monitor_is_said_at_once_and_waited_for_bounded(hub: Hub, said: _Times) -> None:
    """No monitor: the guard says so within a second, waits the whole `await_monitor_s`
    (3 s) for one, then fails with the message that names the command to start one."""
    start = time.monotonic()
    with pytest.raises(GuardError, match=r"no monitor for run 'alone' within 3\.0 s"):
        MonitoredEnv(gym.make("Pendulum-v1"), run_id="alone", connect=[hub.endpoint],
                     await_monitor_s=3.0)
    failed = time.monotonic() - start
    waiting = [(t - start, m) for t, m in said.records if "no monitor for run 'alone' yet" in m]
    assert len(waiting) == 1 and waiting[0][0] < 1.5, said.records
    assert "rlguard node monitor --partition P --run-id alone" in waiting[0][1]
    assert 3.0 <= failed < 6.0


def test_a_monitor_starting_late_is_waited_for(hub: Hub, pendulum_partition: Path,
                                               said: _Times) -> None:
    """A monitor that comes up 1.5 s after the agent: the guard says it waits, then opens
    and its steps are scored."""
    stop = threading.Event()
    settings = MonitorNodeSettings(run_id="*", partition=pendulum_partition, bus=hub.client(),
                                   idle_timeout_s=60)
    node = threading.Thread(target=run_node, args=(settings, stop), daemon=True)
    timer = threading.Timer(1.5, node.start)
    timer.start()
    try:
        env = MonitoredEnv(gym.make("Pendulum-v1"), run_id="late", connect=[hub.endpoint],
                           await_monitor_s=30.0)
        env.reset(seed=0)
        _, _, _, truncated, info = env.step(env.action_space.sample())
        assert info["rlguard"]["monitor_lost"] is False and truncated is False
        assert "distance" in info["rlguard"]
        assert any("no monitor for run 'late' yet" in m for _, m in said.records)
        env.close()
    finally:
        timer.join()
        stop.set()
        node.join(timeout=10)


def _lose(env: MonitoredEnv, stop: threading.Event) -> None:
    stop.set()  # the monitor node stops; its liveliness token goes with it
    deadline = time.monotonic() + 10
    while env.guard.monitor_alive and time.monotonic() < deadline:
        env.guard.verdict(-1, timeout_s=0.05)
    assert not env.guard.monitor_alive


def test_lost_monitor_under_halt_waits_instead_of_burning_episodes(
        hub: Hub, pendulum_partition: Path, said: _Times) -> None:
    """The episode the monitor is lost in is truncated; the next reset waits for it (saying
    so at once) rather than starting one-step episodes: back within the wait, the episode
    runs scored; not back within `await_monitor_s` (2 s), the reset fails."""
    stop = threading.Event()
    with wildcard_monitor(hub, pendulum_partition) as first:
        env = MonitoredEnv(gym.make("Pendulum-v1"), run_id="lost", connect=[hub.endpoint],
                           await_monitor_s=20.0)
        env.reset(seed=0)
        assert env.step(env.action_space.sample())[4]["rlguard"]["monitor_lost"] is False
        _lose(env, first)
    _, _, _, truncated, info = env.step(env.action_space.sample())
    assert info["rlguard"]["monitor_lost"] is True and truncated is True

    settings = MonitorNodeSettings(run_id="*", partition=pendulum_partition, bus=hub.client(),
                                   idle_timeout_s=60)
    node = threading.Thread(target=run_node, args=(settings, stop), daemon=True)
    timer = threading.Timer(1.5, node.start)
    start = time.monotonic()
    timer.start()
    try:
        env.reset(seed=1)
        waited = time.monotonic() - start
        assert 1.5 <= waited < 15.0
        lost_said = [t - start for t, m in said.records if "'lost' is lost" in m]
        assert len(lost_said) == 1 and lost_said[0] < 1.0, said.records
        assert any("'lost' is back" in m for _, m in said.records)
        for _ in range(5):
            _, _, _, truncated, info = env.step(env.action_space.sample())
            assert info["rlguard"]["monitor_lost"] is False and truncated is False
        _lose(env, stop)
    finally:
        timer.join()
        stop.set()
        node.join(timeout=10)
    env.step(env.action_space.sample())
    env.guard.settings = env.guard.settings.model_copy(update={"await_monitor_s": 2.0})
    start = time.monotonic()
    with pytest.raises(GuardError, match="'lost' is lost and not back within 2 s"):
        env.reset(seed=2)
    assert 2.0 <= time.monotonic() - start < 4.0
    assert env.guard.episode == 1  # no episode started unguarded
    env.close()
