"""The victim node's decisions, driven without a bus (a recording stand-in for it)."""

from __future__ import annotations

import queue
from dataclasses import dataclass, field

from protocol import Action, Control, EpisodeStart, Keys, Message, Score, Transition, encode
from services.bus import Delivery
from services.nodes.victim_node import VictimNode
from services.settings import VictimNodeSettings

RUN = "unit"
KEYS = Keys(RUN)


@dataclass
class RecordingBus:
    """Takes subscriptions and keeps what the node publishes."""

    inbox: queue.SimpleQueue[Delivery] = field(default_factory=queue.SimpleQueue)
    published: list[tuple[str, Message]] = field(default_factory=list)

    def subscribe(self, key_expr: str, channel: str) -> None:
        pass

    def announce(self, run_id: str, node: str) -> None:
        pass

    def publish(self, key: str, message: Message) -> None:
        self.published.append((key, message))


def _node() -> tuple[VictimNode, RecordingBus]:
    bus = RecordingBus()
    return VictimNode(VictimNodeSettings(run_id=RUN), bus), bus  # type: ignore[arg-type]


def _feed(node: VictimNode, channel: str, message: Message) -> None:
    node.handle(Delivery(channel, KEYS.perceived_stream, encode(message)))


def _start(episode: int) -> EpisodeStart:
    return EpisodeStart(run_id=RUN, episode=episode, global_step=0, domain="cartpole",
                        observation=[0.0, 0.0, 0.01, 0.0])


def _transition(step: int) -> Transition:
    return Transition(run_id=RUN, episode=0, step=step, global_step=step, s=[0.0] * 4, a=0,
                      s_next=[0.0, 0.0, 0.01, 0.0], r=1.0, terminated=False, truncated=False)


def _score(step: int, alarm: bool) -> Score:
    return Score(run_id=RUN, episode=0, step=step, global_step=step, distance=0.1,
                 nearest_cluster=0, threshold=0.5, alarm=alarm, rule="calibrated",
                 paper_threshold=0.05, paper_alarm=True, partition_id="p")


def _actions(bus: RecordingBus) -> list[Action]:
    return [m for _, m in bus.published if isinstance(m, Action)]


def _halts(bus: RecordingBus) -> list[Control]:
    return [m for _, m in bus.published if isinstance(m, Control) and m.command == "halt"]


def test_gated_victim_acts_only_after_a_clean_score() -> None:
    """Step t+1 is chosen after the score of step t; an alarm halts instead of acting."""
    node, bus = _node()
    _feed(node, "stream", _start(0))
    assert [a.step for a in _actions(bus)] == [0]
    _feed(node, "stream", _transition(0))
    assert len(_actions(bus)) == 1  # waits for the monitor
    _feed(node, "score", _score(0, alarm=False))
    assert [a.step for a in _actions(bus)] == [0, 1]
    _feed(node, "stream", _transition(1))
    _feed(node, "score", _score(1, alarm=True))
    assert len(_actions(bus)) == 2
    controls = [(key, m.episode) for key, m in bus.published if isinstance(m, Control)]
    assert controls == [(KEYS.control("env"), 0)]


def test_score_before_its_transition_is_kept() -> None:
    """A score that overtakes its transition still releases the action."""
    node, bus = _node()
    _feed(node, "stream", _start(0))
    _feed(node, "score", _score(0, alarm=False))
    _feed(node, "stream", _transition(0))
    assert [a.step for a in _actions(bus)] == [0, 1]


def test_operator_halt_suspends_until_resume() -> None:
    """`halt` without an episode stops the agent across episodes; `resume` acts again."""
    node, bus = _node()
    _feed(node, "stream", _start(0))
    _feed(node, "control", Control(run_id=RUN, command="halt", reason="operator"))
    assert len(_halts(bus)) == 1
    _feed(node, "stream", _start(1))
    assert [a.episode for a in _actions(bus)] == [0]  # suspended: no action in episode 1
    _feed(node, "control", Control(run_id=RUN, command="resume"))
    assert [(a.episode, a.step) for a in _actions(bus)] == [(0, 0), (1, 0)]
