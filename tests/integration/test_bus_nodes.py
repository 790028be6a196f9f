"""The nodes over a real zenoh bus on loopback: flow, nothing lost, halting, bad input."""

from __future__ import annotations

import itertools
from pathlib import Path

import msgpack
import pytest

from rlguard.protocol import (
    Alarm,
    Control,
    EpisodeEnd,
    ErrorReport,
    GroundTruth,
    Keys,
    Message,
    Score,
    Transition,
)
from rlguard.services.settings import (
    EnvNodeSettings,
    MonitorNodeSettings,
    ProxyNodeSettings,
    VictimNodeSettings,
)

from .conftest import Hub

pytestmark = pytest.mark.integration


def _start_system(hub: Hub, run_id: str, partition: Path, *, attack: str, episodes: int,
                  attack_from: int = 0, detector: str | None = None,
                  monitor_run_id: str | None = None) -> None:
    bus = hub.client()
    hub.start("monitor", MonitorNodeSettings(run_id=monitor_run_id or run_id,
                                             partition=partition, bus=bus, detector=detector,
                                             idle_timeout_s=30))
    hub.start("proxy", ProxyNodeSettings(run_id=run_id, attack=attack, bus=bus,
                                         attack_from_episode=attack_from, idle_timeout_s=30))
    hub.start("victim", VictimNodeSettings(run_id=run_id, bus=bus, idle_timeout_s=30))
    hub.start("env", EnvNodeSettings(run_id=run_id, episodes=episodes, seed=3, bus=bus,
                                     await_nodes=["proxy", "victim", "monitor"],
                                     idle_timeout_s=30))


def _ends(seen: list[tuple[str, Message]]) -> list[EpisodeEnd]:
    return [m for _, m in seen if isinstance(m, EpisodeEnd)]


def _of(seen: list[tuple[str, Message]], kind: type) -> list:  # type: ignore[type-arg]
    return [m for _, m in seen if isinstance(m, kind)]


def _observe(hub: Hub, keys: Keys) -> None:
    for channel, key in (("end", keys.episode_end), ("score", keys.score),
                         ("truth", keys.ground_truth), ("perceived", keys.perceived_stream),
                         ("error", keys.error("*")), ("alarm", keys.alarm)):
        hub.bus.subscribe(key, channel)


def test_clean_run_flows_through_proxy_and_loses_nothing(hub: Hub,
                                                         cartpole_partition: Path) -> None:
    """Every perceived transition gets exactly one score; clean episodes run to their end."""
    keys = Keys("flow")
    _observe(hub, keys)
    # A monitor of every run (`*`): the env, awaiting it, must see it alive.
    _start_system(hub, "flow", cartpole_partition, attack="none", episodes=2,
                  monitor_run_id="*")

    def done(seen: list[tuple[str, Message]]) -> bool:
        ends = _ends(seen)
        steps = sum(e.steps for e in ends)
        return len(ends) == 2 and all(
            len(_of(seen, kind)) >= steps for kind in (Score, Transition, GroundTruth)
        )

    seen = hub.collect(done)
    ends = _ends(seen)
    assert [e.episode for e in ends] == [0, 1]
    assert all(e.outcome != "halted" for e in ends), ends
    total_steps = sum(e.steps for e in ends)
    assert total_steps > 50
    scores = _of(seen, Score)
    perceived = _of(seen, Transition)
    truths = _of(seen, GroundTruth)
    assert len(perceived) == len(truths) == len(scores) == total_steps
    assert sorted(s.global_step for s in scores) == list(range(total_steps))
    assert not any(t.attacked for t in truths)
    assert not _of(seen, ErrorReport)
    # The perceived stream chains: each s is the previous s' within an episode.
    by_step = sorted(perceived, key=lambda t: t.global_step)
    for prev, cur in itertools.pairwise(by_step):
        if prev.episode == cur.episode:
            assert cur.s == prev.s_next


@pytest.mark.parametrize("detector", [None, "centroid/step", "combined/window-8",
                                      "mahalanobis/cusum-1"])
def test_alarm_halts_the_victim(hub: Hub, cartpole_partition: Path, detector: str | None
                                ) -> None:
    """Under the uniform attack the monitor alarms and the episode ends halted, at once.

    The shipped partition's own calibrated thresholds: None is the detector it deploys.
    """
    from rlguard.monitor.partition import Partition

    partition = Partition.load(cartpole_partition)
    expected = detector or partition.deployed
    keys = Keys("halt")
    _observe(hub, keys)
    _start_system(hub, "halt", cartpole_partition, attack="uniform", episodes=2, attack_from=1,
                  detector=detector)
    # The halted episode's end can overtake the score that halted it: wait for both.
    seen = hub.collect(lambda s: len(_ends(s)) == 2
                       and any(x.alarm and x.episode == 1 for x in _of(s, Score))
                       and len(_of(s, Alarm)) >= sum(x.alarm for x in _of(s, Score)))
    clean, attacked = _ends(seen)
    assert clean.outcome != "halted"
    assert attacked.outcome == "halted"
    scores = _of(seen, Score)
    assert {s.rule for s in scores} == {expected}
    assert {s.threshold for s in scores} == {partition.threshold_of(expected)}
    assert {s.partition_id for s in scores} == {partition.partition_id}
    assert all(s.p_value is not None and 0 < s.p_value <= 1 for s in scores)
    alarm_steps = [s.step for s in scores if s.episode == 1 and s.alarm]
    assert alarm_steps, "no alarm in the attacked episode"
    # Every alarming score has its alarm message, with the same verdict.
    alarms = {a.global_step: a for a in _of(seen, Alarm)}
    for s in (s for s in scores if s.alarm):
        a = alarms[s.global_step]
        assert (a.distance, a.threshold, a.statistic, a.rule) == (
            s.distance, s.threshold, s.statistic, s.rule)
    # Gated on the monitor, the victim takes no action after the first alarm.
    assert attacked.steps == alarm_steps[0] + 1


def test_garbage_on_transition_key_is_reported_and_scoring_goes_on(
    hub: Hub, cartpole_partition: Path
) -> None:
    """Bad bytes and a wrong-width transition are reported; the next valid one is scored."""
    keys = Keys("garbage")
    _observe(hub, keys)
    hub.start("monitor", MonitorNodeSettings(run_id="garbage", partition=cartpole_partition,
                                             bus=hub.client(), idle_timeout_s=30))
    assert not hub.bus.await_nodes("garbage", ["monitor"], timeout_s=20)
    good = Transition(run_id="garbage", episode=0, step=0, global_step=0, s=[0.0] * 4, a=1,
                      s_next=[0.01] * 4, r=1.0, terminated=False, truncated=False)
    wide = good.model_copy(update={"s": [0.0] * 5, "s_next": [0.0] * 5, "global_step": 1})
    hub.bus.publish_raw(keys.perceived_stream, b"\x00garbage\xff")
    hub.bus.publish_raw(keys.perceived_stream, msgpack.packb({"kind": "transition", "v": 9}))
    hub.bus.publish(keys.perceived_stream, wide)
    hub.bus.publish(keys.perceived_stream, good)
    seen = hub.collect(lambda s: bool(_of(s, Score)) and len(_of(s, ErrorReport)) >= 3)
    errors = _of(seen, ErrorReport)
    assert [e.error_count for e in errors] == [1, 2, 3]
    assert "not a msgpack message" in errors[0].error
    assert "schema version 9" in errors[1].error
    assert "expected 4" in errors[2].error
    scores = _of(seen, Score)
    assert [s.global_step for s in scores] == [0]
    hub.bus.publish(keys.control("monitor"), Control(run_id="garbage", command="stop"))


def test_every_node_survives_garbage_on_its_inputs(hub: Hub, cartpole_partition: Path) -> None:
    """Garbage on each node's input keys is reported by that node; the run still completes."""
    keys = Keys("robust")
    _observe(hub, keys)
    _start_system(hub, "robust", cartpole_partition, attack="none", episodes=1)
    assert not hub.bus.await_nodes("robust", ["env", "proxy", "victim", "monitor"], 20)
    for key in (keys.true_stream, keys.perceived_stream, keys.executed_action,
                keys.action, keys.score, keys.control("env")):
        hub.bus.publish_raw(key, b"\x92garbage")

    def done(seen: list[tuple[str, Message]]) -> bool:
        ends = _ends(seen)
        return bool(ends) and len(_of(seen, Score)) >= ends[0].steps

    seen = hub.collect(done)
    (end,) = _ends(seen)
    assert end.outcome != "halted"
    assert len(_of(seen, Score)) == end.steps
    reporters = {e.node for e in _of(seen, ErrorReport)}
    assert reporters == {"env", "proxy", "victim", "monitor"}


def test_attack_on_control_switches_the_proxy(hub: Hub) -> None:
    """An attack_on control makes a proxy configured to stay clean attack from the next episode."""
    keys = Keys("toggle")
    _observe(hub, keys)
    bus = hub.client()
    hub.start("proxy", ProxyNodeSettings(run_id="toggle", attack="uniform", bus=bus,
                                         attack_from_episode=1000, idle_timeout_s=30))
    # No monitor in this run: the victim acts unguarded by choice.
    hub.start("victim", VictimNodeSettings(run_id="toggle", gate_on_monitor=False, bus=bus,
                                           on_monitor_loss="continue", idle_timeout_s=30))
    assert not hub.bus.await_nodes("toggle", ["proxy", "victim"], timeout_s=20)
    hub.bus.publish(keys.control("proxy"), Control(run_id="toggle", command="attack_on"))
    hub.start("env", EnvNodeSettings(run_id="toggle", episodes=1, seed=3, bus=bus,
                                     idle_timeout_s=30))

    def done(seen: list[tuple[str, Message]]) -> bool:
        ends = _ends(seen)
        return bool(ends) and len(_of(seen, GroundTruth)) >= ends[0].steps

    truths = _of(hub.collect(done), GroundTruth)
    assert truths
    assert all(t.attacked and t.strategy == "uniform" for t in truths)
