"""The victim's fail-safe and the operator's controls over a real bus (not a stand-in)."""

from __future__ import annotations

from pathlib import Path

import pytest

from rlguard.monitor.partition import Partition
from rlguard.protocol import (
    Action,
    Control,
    EpisodeEnd,
    ErrorReport,
    GroundTruth,
    Keys,
    Message,
    NodeState,
    Score,
)
from rlguard.services.cli import main
from rlguard.services.settings import (
    EnvNodeSettings,
    MonitorNodeSettings,
    ProxyNodeSettings,
    VictimNodeSettings,
)

from .conftest import Hub

pytestmark = pytest.mark.integration
SILENT_PARTITION = "0123456789ab"


def _of(seen: list[tuple[str, Message]], kind: type) -> list:  # type: ignore[type-arg]
    return [m for _, m in seen if isinstance(m, kind)]


def _observe(hub: Hub, keys: Keys) -> None:
    for channel, key in (("end", keys.episode_end), ("score", keys.score),
                         ("truth", keys.ground_truth), ("action", keys.action),
                         ("error", keys.error("*")), ("state", keys.state("victim"))):
        hub.bus.subscribe(key, channel)


@pytest.mark.parametrize("on_timeout", ["halt", "act"])
def test_a_monitor_alive_but_silent_trips_the_score_timeout(hub: Hub, on_timeout: str) -> None:
    """A monitor token with no scores: `halt` ends each episode at its first step, `act` goes
    on one step per timeout; both are reported as errors."""
    run = f"silent-{on_timeout}"
    keys = Keys(run)
    _observe(hub, keys)
    hub.bus.announce(run, "monitor", SILENT_PARTITION)
    bus = hub.client()
    hub.start("proxy", ProxyNodeSettings(run_id=run, attack="none", bus=bus, idle_timeout_s=30))
    hub.start("victim", VictimNodeSettings(run_id=run, bus=bus, monitor_timeout_s=0.3,
                                           on_monitor_timeout=on_timeout, idle_timeout_s=30))
    hub.start("env", EnvNodeSettings(run_id=run, episodes=1, seed=3, bus=bus, idle_timeout_s=30,
                                     await_nodes=["proxy", "victim", "monitor"]))
    if on_timeout == "halt":
        seen = hub.collect(lambda s: bool(_of(s, EpisodeEnd)) and bool(_of(s, ErrorReport)))
        (end,) = _of(seen, EpisodeEnd)
        assert (end.outcome, end.steps) == ("halted", 1)
    else:
        seen = hub.collect(lambda s: len(_of(s, Action)) >= 4, timeout_s=20)
        assert [a.step for a in _of(seen, Action)][:4] == [0, 1, 2, 3]
        assert not _of(seen, EpisodeEnd)
    errors = [e for e in _of(seen, ErrorReport) if e.node == "victim"]
    assert errors and "did not score" in errors[0].error
    hub.bus.publish(keys.control("env"), Control(run_id=run, command="stop"))


def test_verdicts_of_another_partition_are_rejected_over_the_bus(
        hub: Hub, cartpole_partition: Path) -> None:
    """A forged alarm naming another partition halts nothing; the victim reports it."""
    run = "pinned"
    keys = Keys(run)
    _observe(hub, keys)
    bus = hub.client()
    hub.start("monitor", MonitorNodeSettings(run_id=run, partition=cartpole_partition, bus=bus,
                                             idle_timeout_s=30))
    hub.start("victim", VictimNodeSettings(run_id=run, bus=bus, idle_timeout_s=30))
    assert not hub.bus.await_nodes(run, ["monitor", "victim"], timeout_s=20)
    seen = hub.collect(lambda s: any(m.state == "guarded" for m in _of(s, NodeState)))
    trusted = Partition.load(cartpole_partition).partition_id
    assert [m.partition_id for m in _of(seen, NodeState) if m.state == "guarded"] == [trusted]
    forged = Score(run_id=run, episode=0, step=0, global_step=0, distance=9.0,
                   nearest_cluster=0, threshold=1.0, alarm=True, rule="calibrated",
                   paper_threshold=1.0, paper_alarm=True, partition_id="ffffffffffff")
    hub.bus.publish(keys.score, forged)
    seen = hub.collect(lambda s: bool(_of(s, ErrorReport)))
    (error,) = [e for e in _of(seen, ErrorReport) if e.node == "victim"]
    assert "partition 'ffffffffffff' rejected" in error.error
    assert not [m for _, m in seen if isinstance(m, Control)]
    for node in ("monitor", "victim"):
        hub.bus.publish(keys.control(node), Control(run_id=run, command="stop"))


def test_operator_halt_resume_and_attack_off_over_the_bus(
        hub: Hub, cartpole_partition: Path) -> None:
    """halt (no episode) suspends the agent across episodes; resume brings it back; attack_off
    makes an attacking proxy relay clean from the next episode."""
    run = "operate"
    keys = Keys(run)
    _observe(hub, keys)
    bus = hub.client()
    hub.start("monitor", MonitorNodeSettings(run_id=run, partition=cartpole_partition, bus=bus,
                                             idle_timeout_s=30))
    hub.start("proxy", ProxyNodeSettings(run_id=run, attack="uniform", bus=bus,
                                         attack_from_episode=0, idle_timeout_s=30))
    hub.start("victim", VictimNodeSettings(run_id=run, bus=bus, gate_on_monitor=False,
                                           idle_timeout_s=30))
    assert not hub.bus.await_nodes(run, ["monitor", "proxy", "victim"], timeout_s=20)
    hub.collect(lambda s: any(m.state == "guarded" for m in _of(s, NodeState)))
    hub.bus.publish(keys.control("proxy"), Control(run_id=run, command="attack_off"))
    hub.bus.publish(keys.control("victim"), Control(run_id=run, command="halt"))
    hub.start("env", EnvNodeSettings(run_id=run, episodes=2, seed=3, bus=bus, idle_timeout_s=30,
                                     action_timeout_s=1.0,
                                     await_nodes=["proxy", "victim", "monitor"]))
    # Suspended: the env's first episode gets no action and times out.
    seen = hub.collect(lambda s: bool(_of(s, EpisodeEnd)))
    (first,) = _of(seen, EpisodeEnd)
    assert (first.outcome, first.steps) == ("halted", 0)
    assert not _of(seen, Action)
    hub.bus.publish(keys.control("victim"), Control(run_id=run, command="resume"))
    seen = hub.collect(lambda s: bool(_of(s, EpisodeEnd))
                       and len(_of(s, GroundTruth)) >= _of(s, EpisodeEnd)[0].steps)
    (second,) = _of(seen, EpisodeEnd)
    assert second.episode == 1
    assert second.steps > 10
    truths = _of(seen, GroundTruth)
    assert len(truths) == second.steps
    assert not any(t.attacked for t in truths)  # attack_off held from the episode start
    for node in ("monitor", "proxy", "victim"):
        hub.bus.publish(keys.control(node), Control(run_id=run, command="stop"))


def test_a_wildcard_monitor_ignores_a_stop_for_one_run(hub: Hub,
                                                       cartpole_partition: Path) -> None:
    """One run's stop is reported and ignored; the stop on the wildcard key ends it."""
    keys = Keys("one-run")
    hub.bus.subscribe(keys.error("monitor"), "error")
    hub.start("monitor", MonitorNodeSettings(run_id="*", partition=cartpole_partition,
                                             bus=hub.client(), idle_timeout_s=30))
    assert not hub.bus.await_nodes("one-run", ["monitor"], timeout_s=20)
    hub.bus.publish(keys.control("monitor"), Control(run_id="one-run", command="stop"))
    seen = hub.collect(lambda s: bool(_of(s, ErrorReport)))
    assert "stop on rlguard/one-run/control/monitor ignored" in _of(seen, ErrorReport)[0].error
    assert hub.bus.alive_nodes("one-run") == {"monitor"}
    hub.bus.publish(Keys.any_run().control("monitor"), Control(run_id="one-run", command="stop"))
    hub.threads[-1].join(timeout=10)
    assert not hub.threads[-1].is_alive()


def test_alive_command_tells_which_nodes_are_up(hub: Hub) -> None:
    """`rlguard alive` (the compose healthcheck): 0 when all named nodes are up, else 1."""
    hub.bus.announce("health", "monitor", SILENT_PARTITION)
    hub.bus.announce("health", "proxy")
    base = ["alive", "--run-id", "health", "--connect", hub.endpoint, "--timeout", "1"]
    assert main([*base, "--nodes", "monitor,proxy"]) == 0
    assert main([*base, "--nodes", "monitor,victim"]) == 1
