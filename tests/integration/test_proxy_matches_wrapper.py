"""The attacker-proxy on the bus and the in-process gymnasium wrapper agree for a seed."""

from __future__ import annotations

import numpy as np
import pytest

from rlguard.protocol import EpisodeEnd, GroundTruth, Keys, Message, Transition
from rlguard.services.settings import EnvNodeSettings, ProxyNodeSettings, VictimNodeSettings
from rlguard.simulators.attacks import make_attack
from rlguard.simulators.attacks.wrappers import AttackedEnv
from rlguard.simulators.domains import make_env
from rlguard.simulators.victims import load_victim
from tests.integration.conftest import Hub

pytestmark = pytest.mark.integration
SEED = 11


def _wrapper_rollout(attack: str, episodes: int) -> list[tuple[list[float], int, list[float], int]]:
    """(s, a, s', label) of every perceived transition, in process."""
    victim = load_victim("cartpole")
    env = AttackedEnv(make_env("cartpole", seed=SEED),
                      make_attack(attack, "cartpole", seed=SEED, victim=victim), victim)
    rows = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=SEED + episode)
        done = False
        while not done:
            action = victim.act(obs)
            nxt, _, terminated, truncated, info = env.step(action)
            rows.append((obs.tolist(), int(action), nxt.tolist(), info["attack"].label))
            obs, done = nxt, terminated or truncated
    return rows


@pytest.mark.parametrize("attack", ["uniform", "strategic"])
def test_proxy_node_and_wrapper_agree(hub: Hub, attack: str) -> None:
    """Same seeds: the perceived stream and ground truth over the bus equal the wrapper's."""
    run_id = f"agree-{attack}"
    keys = Keys(run_id)
    for channel, key in (("end", keys.episode_end), ("truth", keys.ground_truth),
                         ("perceived", keys.perceived_stream)):
        hub.bus.subscribe(key, channel)
    bus = hub.client()
    hub.start("proxy", ProxyNodeSettings(run_id=run_id, attack=attack, seed=SEED, bus=bus,
                                         idle_timeout_s=30))
    # No monitor in this run: the victim acts unguarded by choice.
    hub.start("victim", VictimNodeSettings(run_id=run_id, gate_on_monitor=False, bus=bus,
                                           on_monitor_loss="continue", idle_timeout_s=30))
    hub.start("env", EnvNodeSettings(run_id=run_id, episodes=2, seed=SEED, bus=bus,
                                     await_nodes=["proxy", "victim"], idle_timeout_s=30))

    def done(seen: list[tuple[str, Message]]) -> bool:
        ends = [m for _, m in seen if isinstance(m, EpisodeEnd)]
        steps = sum(e.steps for e in ends)
        truths = sum(isinstance(m, GroundTruth) for _, m in seen)
        perceived = sum(isinstance(m, Transition) for _, m in seen)
        return len(ends) == 2 and min(truths, perceived) >= steps

    seen = hub.collect(done)
    perceived = sorted((m for _, m in seen if isinstance(m, Transition)),
                       key=lambda t: t.global_step)
    truths = {m.global_step: m for _, m in seen if isinstance(m, GroundTruth)}
    bus_rows = [(t.s, t.a, t.s_next, truths[t.global_step].index) for t in perceived]
    expected = _wrapper_rollout(attack, 2)
    assert len(bus_rows) == len(expected)
    assert any(label != 0 for *_, label in expected), "the attack never fired"
    for got, want in zip(bus_rows, expected, strict=True):
        np.testing.assert_allclose(got[0], want[0], rtol=0, atol=1e-12)
        assert got[1] == want[1]
        np.testing.assert_allclose(got[2], want[2], rtol=0, atol=1e-12)
        assert got[3] == want[3]
