"""Env, proxy and victim in one process (`rlguard.services.colocated`, `rlguard node
colocated`): the nodes' puts are handed over in the process on the channels a bus would use,
and what the hot path encodes without building models is byte for byte what the models
encode."""

from __future__ import annotations

from typing import Any

import numpy as np

from rlguard.protocol import Action, EpisodeStart, Keys, Message, Transition, decode, encode
from rlguard.services.bus import Delivery
from rlguard.services.cli import build_parser
from rlguard.services.colocated import LocalHub
from rlguard.services.commands.node import _settings
from rlguard.services.nodes.env_node import EnvNode
from rlguard.services.nodes.proxy_node import ProxyNode
from rlguard.services.settings import EnvNodeSettings, ProxyNodeSettings
from rlguard.simulators.attacks import perceived_reward


class CapturingBus:
    """What a node needs of a bus; keeps every payload published, by key."""

    def __init__(self) -> None:
        self.payloads: list[tuple[str, bytes]] = []

    def prepare(self, *keys: str) -> None: ...
    def subscribe(self, key: str, channel: str) -> None: ...
    def announce(self, *args: Any) -> None: ...

    def publish(self, key: str, message: Message) -> None:
        self.payloads.append((key, encode(message)))

    def publish_raw(self, key: str, payload: bytes) -> None:
        self.payloads.append((key, payload))

    def on(self, key: str) -> list[bytes]:
        return [p for k, p in self.payloads if k == key]


def test_the_hub_hands_a_put_to_every_matching_subscription_on_its_channel() -> None:
    hub = LocalHub()
    keys = Keys("r")
    hub.subscribe(keys.perceived_stream, "stream", 2)
    hub.subscribe(Keys("*").control("env"), "control", 0)  # a wildcard run id
    hub.subscribe(keys.control("env"), "control-too", 1)
    hub.deliver(keys.perceived_stream, b"p")
    hub.deliver(keys.control("env"), b"c")
    hub.deliver(keys.control("victim"), b"nobody")
    got = [(i, d.channel, d.key, d.payload) for i, d in hub.pending]
    assert got == [(2, "stream", keys.perceived_stream, b"p"),
                   (0, "control", keys.control("env"), b"c"),
                   (1, "control-too", keys.control("env"), b"c")]


def test_env_and_proxy_encode_their_hot_path_output_as_the_models_do() -> None:
    keys = Keys("r")
    env_bus, proxy_bus = CapturingBus(), CapturingBus()
    env = EnvNode(EnvNodeSettings(run_id="r", domain="acrobot", seed=3), env_bus)  # type: ignore[arg-type]
    proxy = ProxyNode(ProxyNodeSettings(run_id="r", domain="acrobot", attack="uniform", seed=3,
                                        attack_from_episode=0), proxy_bus)  # type: ignore[arg-type]
    env._begin_episode()
    (start,) = env_bus.on(keys.true_stream)
    proxy.handle(Delivery("stream", keys.true_stream, start))
    assert isinstance(decode(proxy_bus.on(keys.perceived_stream)[0]), EpisodeStart)
    attacked = 0
    for step in range(40):
        action = encode(Action(run_id="r", episode=0, step=step, action=step % 3))
        proxy.handle(Delivery("action", keys.action, action))
        executed = proxy_bus.on(keys.executed_action)[-1]
        as_model = decode(executed)
        # The bytes of the model with the executed action, timestamp and all.
        assert executed == encode(decode(action).model_copy(
            update={"action": as_model.action}))  # type: ignore[attr-defined]
        env.handle(Delivery("action", keys.executed_action, executed))
        true = env_bus.on(keys.true_stream)[-1]
        transition = decode(true)
        assert isinstance(transition, Transition) and encode(transition) == true
        assert transition.step == step and transition.session == env.session
        before = proxy.perceived_obs.tolist()
        proxy.handle(Delivery("stream", keys.true_stream, true))
        perceived = proxy_bus.on(keys.perceived_stream)[-1]
        s_next = proxy.perceived_obs.tolist()
        expected = transition.model_copy(update={
            "s": before, "a": step % 3, "s_next": s_next,
            "r": perceived_reward(transition.r, proxy.decision)})  # type: ignore[arg-type]
        assert perceived == encode(expected)
        attacked += int(s_next != transition.s_next)
        if transition.terminated or transition.truncated:
            break
    assert attacked > 0  # the attack was applied between them


def test_colocated_takes_every_nodes_flags_and_the_single_nodes_keep_theirs() -> None:
    parser = build_parser()
    args = parser.parse_args(["node", "colocated", "--domain", "cartpole", "--seed", "7",
                              "--episodes", "4", "--attack", "mo-0.2",
                              "--attack-from-episode", "2", "--no-gate", "--run-id", "x"])
    env, proxy, victim = (_settings(args, kind) for kind in ("env", "proxy", "victim"))
    assert (env.domain, env.seed, env.episodes, env.run_id) == ("cartpole", 7, 4, "x")
    assert (proxy.domain, proxy.seed, proxy.attack, proxy.attack_from_episode) == (
        "cartpole", 7, "mo-0.2", 2)
    assert (victim.domain, victim.gate_on_monitor, victim.run_id) == ("cartpole", False, "x")
    # The single nodes' parsers still have the flags the colocated one shares with them.
    for kind in ("env", "proxy"):
        one = parser.parse_args(["node", kind, "--domain", "grid", "--seed", "5"])
        assert (one.domain, one.seed) == ("grid", 5)
    assert parser.parse_args(["node", "victim", "--domain", "grid"]).domain == "grid"


def test_the_victim_sends_the_action_chosen_while_the_monitor_scored() -> None:
    """The gated victim picks its action when the transition comes and sends it only on the
    verdict: the same action `act` gives on that observation."""
    from rlguard.protocol import Score
    from rlguard.protocol.codec import digest
    from rlguard.services.nodes.victim_node import VictimNode
    from rlguard.services.settings import VictimNodeSettings

    keys = Keys("r")
    bus = CapturingBus()
    bus.watch_liveliness = lambda *a: None  # type: ignore[attr-defined]
    victim = VictimNode(VictimNodeSettings(run_id="r", domain="acrobot"), bus)  # type: ignore[arg-type]
    victim.trusted_partition = "p"
    victim.monitors.add("m")
    rng = np.random.default_rng(0)
    obs = rng.normal(size=6).tolist()
    victim.handle(Delivery("stream", keys.perceived_stream, encode(EpisodeStart(
        run_id="r", episode=0, global_step=0, domain="acrobot", observation=obs))))
    s_next = rng.normal(size=6).tolist()
    payload = encode(Transition(run_id="r", episode=0, step=0, global_step=0, s=obs, a=0,
                                s_next=s_next, r=-1.0, terminated=False, truncated=False,
                                session="s"))
    victim.handle(Delivery("stream", keys.perceived_stream, payload))
    assert len(bus.on(keys.action)) == 1  # episode start's action only: gated
    chosen = victim.victim.act(np.asarray(s_next))
    assert victim.pending[0].chosen == chosen

    def refuse(obs: object) -> int:
        raise AssertionError("the policy ran again on the verdict")

    victim.victim.act = refuse  # type: ignore[method-assign]
    victim.handle(Delivery("score", keys.score, encode(Score(
        run_id="r", episode=0, step=0, global_step=0, distance=0.1, nearest_cluster=0,
        threshold=1.0, alarm=False, partition_id="p", session="s",
        digest=digest(payload), rule="dynamics/step", paper_threshold=1.0,
        paper_alarm=False))))
    sent = decode(bus.on(keys.action)[-1])
    assert isinstance(sent, Action) and (sent.episode, sent.step) == (0, 1)
    assert sent.action == chosen
