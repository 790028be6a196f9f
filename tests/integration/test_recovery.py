"""`on_alarm="recover"` over a real loopback bus: the agent goes on under attack, acting on a
reconstruction close to the true state; a clean episode is the unguarded one, bit for bit."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from rlguard.protocol import Action, EpisodeEnd, GroundTruth, Keys, Recovery, Score
from rlguard.services.client import GuardError, MonitoredEnv
from rlguard.services.settings import (
    EnvNodeSettings,
    MonitorNodeSettings,
    ProxyNodeSettings,
    VictimNodeSettings,
)
from rlguard.simulators.attacks import make_attack
from rlguard.simulators.attacks.wrappers import AttackedEnv
from rlguard.simulators.domains import make_env
from rlguard.simulators.victims import load_victim

from .conftest import SHIPPED, Hub, wildcard_monitor

pytestmark = pytest.mark.integration
SEED = 20_000  # the attack table's seed
#: The smallest L-inf size of CartPole's perturbation vectors is 0.172: an agent given the
#: observation would be that far off at every attacked step.
ERROR_BOUND = 0.05


@pytest.fixture
def monitor(hub: Hub, cartpole_partition: Path) -> Iterator[threading.Event]:
    with wildcard_monitor(hub, cartpole_partition) as stop:
        yield stop


def _episode(env: MonitoredEnv, victim: object) -> tuple[list[np.ndarray], list[dict], bool,
                                                         bool]:
    obs, _ = env.reset()
    seen, infos = [np.asarray(obs).copy()], []
    terminated = truncated = False
    while not (terminated or truncated):
        obs, _, terminated, truncated, info = env.step(victim.act(obs))  # type: ignore[attr-defined]
        seen.append(np.asarray(obs).copy())
        infos.append(info)
    return seen, infos, terminated, truncated


def test_attacked_episode_runs_to_its_end_on_reconstructions(
        hub: Hub, monitor: threading.Event, cartpole_partition: Path) -> None:
    """Uniform attack on every step: halting ends the episode at its first step; recovering,
    the agent acts on estimates within ERROR_BOUND of the true state and balances to K."""
    victim = load_victim("cartpole")
    attacked = AttackedEnv(make_env("cartpole", seed=SEED),
                           make_attack("uniform", "cartpole", seed=SEED, victim=victim), victim)
    recovery_key = Keys("recover").recovery("agent")
    hub.bus.subscribe(recovery_key, "recovery")
    env = MonitoredEnv(attacked, run_id="recover", connect=[hub.endpoint], on_alarm="recover",
                       partition=cartpole_partition)
    try:
        seen, infos, terminated, truncated = _episode(env, victim)
    finally:
        env.close()
    steps = len(infos)
    # The same env seed unattacked: the episode the agent would have had.
    clean = make_env("cartpole", seed=SEED)
    obs, _ = clean.reset()
    clean_steps, done = 0, False
    while not done:
        obs, _, end, cut, _ = clean.step(victim.act(obs))
        clean_steps, done = clean_steps + 1, end or cut
    assert terminated or truncated
    assert steps >= 0.9 * clean_steps  # halting ends it at step 1, unguarded it falls in ~20
    recovered = [i for i in infos if "recovery" in i["rlguard"]]
    assert all(i["attack"].attacked for i in infos)
    assert len(recovered) >= 0.9 * steps  # acted on a reconstruction, not the observation
    errors = [float(np.abs(np.asarray(i["rlguard"]["recovery"]["estimate"])
                           - i["obs_true"]).max()) for i in recovered]
    assert max(errors) < ERROR_BOUND
    # What the agent was given is the estimate (float32, the env's dtype).
    for obs, info in zip(seen[1:], infos, strict=True):
        if "recovery" in info["rlguard"]:
            assert np.array_equal(obs, np.float32(info["rlguard"]["recovery"]["estimate"]))
    messages = [m for _, m in hub.collect(
        lambda s: len(s) >= len(recovered), timeout_s=20) if isinstance(m, Recovery)]
    assert len(messages) == len(recovered)
    assert not any(m.halted for m in messages)


def test_clean_episode_is_the_unguarded_one_bit_for_bit(
        hub: Hub, monitor: threading.Event, cartpole_partition: Path) -> None:
    victim = load_victim("cartpole")
    plain = make_env("cartpole", seed=SEED + 1)
    unguarded: list[np.ndarray] = []
    for _ in range(2):
        obs, _ = plain.reset()
        unguarded.append(np.asarray(obs).copy())
        done = False
        while not done:
            obs, _, terminated, truncated, _ = plain.step(victim.act(obs))
            unguarded.append(np.asarray(obs).copy())
            done = terminated or truncated
    env = MonitoredEnv(make_env("cartpole", seed=SEED + 1), run_id="clean-recover",
                       connect=[hub.endpoint], on_alarm="recover", partition=cartpole_partition)
    guarded: list[np.ndarray] = []
    try:
        for _ in range(2):
            seen, infos, _, _ = _episode(env, victim)
            guarded += seen
            assert not any("recovery" in i["rlguard"] for i in infos)
    finally:
        env.close()
    assert len(guarded) == len(unguarded)
    assert all(np.array_equal(a, b) and a.dtype == b.dtype
               for a, b in zip(guarded, unguarded, strict=True))


def test_recover_needs_the_partition_and_the_gate(hub: Hub, monitor: threading.Event,
                                                  cartpole_partition: Path) -> None:
    with pytest.raises(GuardError, match="needs partition"):
        MonitoredEnv(make_env("cartpole"), run_id="x", connect=[hub.endpoint],
                     on_alarm="recover")
    with pytest.raises(GuardError, match="needs gate=True"):
        MonitoredEnv(make_env("cartpole"), run_id="x", connect=[hub.endpoint],
                     on_alarm="recover", gate=False, partition=cartpole_partition)


def test_victim_node_recovers_instead_of_halting(hub: Hub, cartpole_partition: Path) -> None:
    """The four nodes, the uniform attack from the first step: the victim node under
    `on_alarm=recover` plays the episode to its end and says what it acted on."""
    keys = Keys("node-recover")
    for channel, key in (("end", keys.episode_end), ("recovery", keys.recovery("victim"))):
        hub.bus.subscribe(key, channel)
    bus = hub.client()
    hub.start("monitor", MonitorNodeSettings(run_id="node-recover", partition=cartpole_partition,
                                             bus=bus, idle_timeout_s=30))
    hub.start("proxy", ProxyNodeSettings(run_id="node-recover", attack="uniform", bus=bus,
                                         seed=SEED, idle_timeout_s=30))
    hub.start("victim", VictimNodeSettings(run_id="node-recover", bus=bus, idle_timeout_s=30,
                                           on_alarm="recover", partition=cartpole_partition))
    hub.start("env", EnvNodeSettings(run_id="node-recover", episodes=1, seed=SEED, bus=bus,
                                     await_nodes=["proxy", "victim", "monitor"],
                                     idle_timeout_s=30))
    seen = hub.collect(lambda s: any(isinstance(m, EpisodeEnd) for _, m in s))
    end = next(m for _, m in seen if isinstance(m, EpisodeEnd))
    recoveries = [m for _, m in seen if isinstance(m, Recovery)]
    assert end.outcome != "halted"
    assert end.steps >= 200  # halting ends it at step 1; the unguarded victim falls in ~20
    assert len(recoveries) >= 0.9 * end.steps
    assert not any(m.halted for m in recoveries)


def test_victim_node_keeps_tracking_across_unflagged_steps(hub: Hub) -> None:
    """Acrobot under the uniform attack on every step: its deployed detector's verdicts let a
    few attacked steps through unflagged (at this seed, offline). The victim node goes
    on acting on the reconstruction there, not on the observation, until the observation
    explains itself again: each such step is a `Recovery` whose score is clean, and its estimate
    is nearer the true state than what the victim observed."""
    partition = SHIPPED / "acrobot.npz"
    assert partition.exists(), "run `make partitions` to fit the shipped partitions"
    run, episodes = "node-track", 2
    victim = load_victim("acrobot")
    keys = Keys(run)
    for channel, key in (("end", keys.episode_end), ("recovery", keys.recovery("victim")),
                         ("score", keys.score), ("truth", keys.ground_truth),
                         ("action", keys.action)):
        hub.bus.subscribe(key, channel)
    bus = hub.client()
    hub.start("monitor", MonitorNodeSettings(run_id=run, partition=partition, bus=bus,
                                             idle_timeout_s=30))
    hub.start("proxy", ProxyNodeSettings(run_id=run, domain="acrobot", attack="uniform",
                                         bus=bus, seed=SEED, idle_timeout_s=30))
    hub.start("victim", VictimNodeSettings(run_id=run, domain="acrobot", bus=bus,
                                           idle_timeout_s=30, on_alarm="recover",
                                           partition=partition))
    hub.start("env", EnvNodeSettings(run_id=run, domain="acrobot", episodes=episodes,
                                     seed=SEED, bus=bus,
                                     await_nodes=["proxy", "victim", "monitor"],
                                     idle_timeout_s=30))
    seen = hub.collect(lambda s: sum(isinstance(m, EpisodeEnd) for _, m in s) >= episodes)
    ends = [m for _, m in seen if isinstance(m, EpisodeEnd)]
    assert len(ends) == episodes and all(e.outcome != "halted" for e in ends)
    scores = {m.global_step: m for _, m in seen if isinstance(m, Score)}
    truth = {m.global_step: m for _, m in seen if isinstance(m, GroundTruth)}
    recoveries = [m for _, m in seen if isinstance(m, Recovery)]
    actions = {(m.episode, m.step): m.action for _, m in seen if isinstance(m, Action)}
    assert recoveries and not any(m.halted for m in recoveries)
    assert all(m.global_step in scores and m.global_step in truth for m in recoveries)
    # Every flagged step was acted on as a reconstruction (nothing halted), but an episode's
    # last: after it the agent takes no action to reconstruct for.
    last = {(e.episode, e.steps - 1) for e in ends}
    flagged = {g for g, sc in scores.items() if sc.alarm and (sc.episode, sc.step) not in last}
    assert flagged <= {m.global_step for m in recoveries}
    tracked = [m for m in recoveries if not scores[m.global_step].alarm]
    assert len(tracked) >= 2  # removing the tracking leaves none: it acts on the observation
    for m in tracked:
        assert truth[m.global_step].attacked
        true = np.asarray(m.observed) - np.asarray(truth[m.global_step].delta)
        assert m.estimate != m.observed
        assert np.abs(np.asarray(m.estimate) - true).max() < np.abs(
            np.asarray(m.observed) - true).max()
        # ... and it is what the victim acted on (its action of the next step).
        assert actions[(m.episode, m.step + 1)] == victim.act(np.asarray(m.estimate))


def _clean_run(seed: int, victim: object) -> list[np.ndarray]:
    env = make_env("cartpole", seed=seed)
    obs, _ = env.reset()
    seen, done = [np.asarray(obs).copy()], False
    while not done:
        obs, _, terminated, truncated, _ = env.step(victim.act(obs))  # type: ignore[attr-defined]
        seen.append(np.asarray(obs).copy())
        done = terminated or truncated
    return seen


def test_vector_env_recovers_the_attacked_lane_and_leaves_the_clean_one(
        hub: Hub, monitor: threading.Event, cartpole_partition: Path) -> None:
    """Lane 0 under the uniform attack, lane 1 clean: lane 0 plays its episode on estimates
    close to the true state, lane 1 sees what an unguarded env shows, bit for bit."""
    import gymnasium as gym

    from rlguard.services.client import MonitoredVectorEnv

    victim = load_victim("cartpole")
    vec = gym.vector.SyncVectorEnv([
        lambda: AttackedEnv(make_env("cartpole", seed=SEED),
                            make_attack("uniform", "cartpole", seed=SEED, victim=victim), victim),
        lambda: make_env("cartpole", seed=SEED + 1)])
    env = MonitoredVectorEnv(vec, run_id="vector-recover", connect=[hub.endpoint],
                             on_alarm="recover", partition=cartpole_partition)
    lane1 = [_clean_run(SEED + 1, victim)]
    clean0 = len(_clean_run(SEED, victim)) - 1
    try:
        obs, _ = env.reset()
        seen1, steps0, errors, done = [obs[1].copy()], 0, [], [False, False]
        while not all(done):
            obs, _, terminated, truncated, infos = env.step(
                np.array([victim.act(o) for o in obs]))
            for i in range(2):
                if done[i]:
                    continue
                report = infos["rlguard"][i]
                if i == 0:
                    steps0 += 1
                    assert "recovery" in report or not report["alarm"]
                    if "recovery" in report:
                        errors.append(float(np.abs(np.asarray(report["recovery"]["estimate"])
                                                   - infos["obs_true"][0]).max()))
                else:
                    assert "recovery" not in report
                    seen1.append(obs[1].copy())
                done[i] = bool(terminated[i] or truncated[i])
    finally:
        env.close()
    assert steps0 >= 0.9 * clean0
    assert len(errors) >= 0.9 * steps0 and max(errors) < ERROR_BOUND
    assert len(seen1) == len(lane1[0])
    assert all(np.array_equal(a, b) for a, b in zip(seen1, lane1[0], strict=True))
