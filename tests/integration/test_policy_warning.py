"""A policy-specific partition serving another policy says so once per run, and keeps scoring."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from rlguard.monitor.partition import Partition
from rlguard.protocol import Control, EpisodeStart, Keys, Message, Score, Transition
from rlguard.services.settings import MonitorNodeSettings

from .conftest import Hub

pytestmark = pytest.mark.integration


def _episode(run_id: str, episode: int, policy: str | None, first: int) -> list[Message]:
    start = EpisodeStart(run_id=run_id, episode=episode, global_step=first, domain="cartpole",
                         observation=[0.0] * 4, policy=policy)
    steps = [Transition(run_id=run_id, episode=episode, step=i, global_step=first + i,
                        s=[0.0] * 4, a=i % 2, s_next=[0.01] * 4, r=1.0, terminated=False,
                        truncated=False) for i in range(3)]
    return [start, *steps]


def test_other_policy_is_flagged_once_per_run(hub: Hub, cartpole_partition: Path,
                                              tmp_path: Path) -> None:
    shipped = Partition.load(cartpole_partition)  # its calibrated thresholds, its detector
    specific = dataclasses.replace(shipped, meta={**shipped.meta, "policies": ["sha256:fitted"],
                                                  "policy_specific": True})
    path = specific.save(tmp_path / "specific.npz")
    runs = {"other": "sha256:retrained", "same": "sha256:fitted", "silent": None}
    for run_id in runs:
        hub.bus.subscribe(Keys(run_id).score, "score")
    hub.start("monitor", MonitorNodeSettings(run_id="*", partition=path, bus=hub.client(),
                                             idle_timeout_s=30))
    assert not hub.bus.await_nodes("*", ["monitor"], timeout_s=20)
    for run_id, policy in runs.items():
        assert hub.bus.await_subscribers(Keys(run_id).perceived_stream, timeout_s=20)
        for message in _episode(run_id, 0, policy, 0) + _episode(run_id, 1, policy, 3):
            hub.bus.publish(Keys(run_id).perceived_stream, message)
    seen = hub.collect(lambda s: sum(isinstance(m, Score) for _, m in s) >= 18)
    scores = [m for _, m in seen if isinstance(m, Score)]
    assert len(scores) == 18
    by_run = {r: sorted((s for s in scores if s.run_id == r), key=lambda s: s.global_step)
              for r in runs}
    warned = [s.global_step for s in by_run["other"] if s.warning is not None]
    assert warned == [0]
    assert "fitted on other policies than sha256:retrained" in str(by_run["other"][0].warning)
    assert all(s.warning is None for r in ("same", "silent") for s in by_run[r])
    # it keeps scoring, with the partition's own detector and threshold
    assert {s.threshold for s in scores} == {shipped.threshold_of(shipped.deployed)}
    hub.bus.publish(Keys("other").control("monitor"), Control(run_id="other", command="stop"))


def test_the_proxy_declares_the_victims_checkpoint(hub: Hub, cartpole_partition: Path,
                                                  tmp_path: Path) -> None:
    """Env, proxy, victim and a monitor whose partition was fitted on another policy."""
    from rlguard.protocol import EpisodeEnd
    from rlguard.services.settings import EnvNodeSettings, ProxyNodeSettings, VictimNodeSettings
    from rlguard.simulators.victims import policy_identity

    shipped = Partition.load(cartpole_partition)
    specific = dataclasses.replace(shipped, meta={**shipped.meta, "policies": ["sha256:other"],
                                                  "policy_specific": True})
    path = specific.save(tmp_path / "specific.npz")
    keys = Keys("declared")
    for channel, key in (("score", keys.score), ("perceived", keys.perceived_stream),
                         ("end", keys.episode_end)):
        hub.bus.subscribe(key, channel)
    bus = hub.client()
    hub.start("monitor", MonitorNodeSettings(run_id="declared", partition=path, bus=bus,
                                             idle_timeout_s=30))
    hub.start("proxy", ProxyNodeSettings(run_id="declared", attack="none", bus=bus,
                                         idle_timeout_s=30))
    hub.start("victim", VictimNodeSettings(run_id="declared", bus=bus, idle_timeout_s=30))
    hub.start("env", EnvNodeSettings(run_id="declared", episodes=2, seed=3, bus=bus,
                                     await_nodes=["proxy", "victim", "monitor"],
                                     idle_timeout_s=30))
    seen = hub.collect(lambda s: sum(isinstance(m, EpisodeEnd) for _, m in s) >= 2)
    starts = [m for _, m in seen if isinstance(m, EpisodeStart)]
    assert [s.policy for s in starts] == [policy_identity("cartpole")] * 2
    scores = [m for _, m in seen if isinstance(m, Score)]
    assert scores and [s.global_step for s in scores if s.warning is not None] == [0]


def test_the_client_declares_its_policy(hub: Hub, cartpole_partition: Path) -> None:
    """`MonitoredEnv(policy=...)` and the vector form declare it; the shipped (per-policy)
    CartPole partition warns in the first score of a run of another policy only, and of the
    vector form in its first block's first row."""
    import gymnasium as gym

    from rlguard.services.client import MonitoredEnv, MonitoredVectorEnv
    from rlguard.simulators.victims import load_victim, policy_identity

    shipped = Partition.load(cartpole_partition)
    assert shipped.meta["policy_specific"] is True
    assert policy_identity("cartpole") in shipped.meta["policies"]
    hub.start("monitor", MonitorNodeSettings(run_id="*", partition=cartpole_partition,
                                             bus=hub.client(), idle_timeout_s=30))
    victim = load_victim("cartpole")
    reports = {}
    for run_id, policy in (("retrained", "my-agent-v2"), ("fitted", policy_identity("cartpole")),
                           ("undeclared", None)):
        env = MonitoredEnv(gym.make("CartPole-v1"), run_id=run_id, connect=[hub.endpoint],
                           policy=policy)
        obs, _ = env.reset(seed=5)
        reports[run_id] = []
        for _ in range(3):
            obs, _, _, _, info = env.step(victim.act(obs))
            reports[run_id].append(info["rlguard"].get("warning"))
        env.close()
    first, *rest = reports["retrained"]
    assert first is not None and "fitted on other policies than my-agent-v2" in first
    assert rest == [first, first]  # a single env's every report carries the run's caveat
    assert reports["fitted"] == [None] * 3 and reports["undeclared"] == [None] * 3

    envs = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1")] * 3)
    vec = MonitoredVectorEnv(envs, run_id="retrained-fleet", connect=[hub.endpoint],
                             policy="my-agent-v2")
    obs, _ = vec.reset(seed=[1, 2, 3])
    warnings = []
    for _ in range(2):
        obs, _, _, _, infos = vec.step([victim.act(o) for o in obs])
        warnings.append([r.get("warning") for r in infos["rlguard"]])
    vec.close()
    assert "fitted on other policies than my-agent-v2" in str(warnings[0][0])
    assert warnings[0][1:] == [None, None] and warnings[1] == [None, None, None]
