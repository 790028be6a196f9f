"""The victim node's decisions, driven without a bus (a recording stand-in for it).

Over a real bus, the same decisions are tested in tests/integration/test_failsafe.py.
"""

from __future__ import annotations

import queue
import time
from dataclasses import dataclass, field

import pytest

from rlguard.protocol import (
    Action,
    Alarm,
    Control,
    EpisodeStart,
    ErrorReport,
    Keys,
    Message,
    NodeState,
    ProtocolError,
    Score,
    Transition,
    decode,
    digest,
    encode,
)
from rlguard.services.bus import Delivery, SampleLoss
from rlguard.services.nodes.victim_node import MAX_EARLY_VERDICTS, VictimNode
from rlguard.services.settings import VictimNodeSettings

RUN = "unit"
KEYS = Keys(RUN)


@dataclass
class RecordingBus:
    """Takes subscriptions and keeps what the node publishes."""

    inbox: queue.SimpleQueue[Delivery] = field(default_factory=queue.SimpleQueue)
    losses: queue.SimpleQueue[SampleLoss] = field(default_factory=queue.SimpleQueue)
    published: list[tuple[str, Message]] = field(default_factory=list)

    def subscribe(self, key_expr: str, channel: str) -> None:
        pass

    def watch_liveliness(self, key_expr: str, channel: str) -> None:
        pass

    def prepare(self, *keys: str) -> None:
        pass

    def announce(self, run_id: str, node: str, detail: str | None = None) -> None:
        pass

    def publish(self, key: str, message: Message) -> None:
        self.published.append((key, message))

    def publish_raw(self, key: str, payload: bytes) -> None:
        """The node's own hot-path output, encoded from its fields: kept as its message."""
        self.published.append((key, decode(payload)))


PARTITION = "0123456789ab"


def _node(*, monitor: bool = True, **settings: object) -> tuple[VictimNode, RecordingBus]:
    bus = RecordingBus()
    node = VictimNode(VictimNodeSettings(run_id=RUN, **settings), bus)  # type: ignore[arg-type]
    if monitor:
        _monitor(node, PARTITION)
    return node, bus


def _monitor(node: VictimNode, partition_id: str, *, gone: bool = False) -> None:
    node.handle(Delivery("monitor", KEYS.alive("monitor", partition_id), b"", gone=gone))


def _feed(node: VictimNode, channel: str, message: Message) -> None:
    node.handle(Delivery(channel, KEYS.perceived_stream, encode(message)))


def _start(episode: int) -> EpisodeStart:
    return EpisodeStart(run_id=RUN, episode=episode, global_step=0, domain="cartpole",
                        observation=[0.0, 0.0, 0.01, 0.0])


def _transition(step: int, session: str | None = None) -> Transition:
    return Transition(run_id=RUN, episode=0, step=step, global_step=step, s=[0.0] * 4, a=0,
                      s_next=[0.0, 0.0, 0.01, 0.0], r=1.0, terminated=False, truncated=False,
                      session=session, timestamp=1000.0 + step)  # fixed: the same bytes again


def _score(step: int, alarm: bool, session: str | None = None,
           judged: Transition | None = None) -> Score:
    """The monitor's score of `judged` (default: `_transition(step, session)`)."""
    judged = judged or _transition(step, session)
    return Score(run_id=RUN, episode=0, step=step, global_step=step, distance=0.1,
                 nearest_cluster=0, threshold=0.5, alarm=alarm, rule="calibrated",
                 paper_threshold=0.05, paper_alarm=True, partition_id=PARTITION,
                 session=session, digest=digest(encode(judged)))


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


def test_an_earlier_sessions_score_is_not_a_verdict() -> None:
    """A run id used again: the earlier session's scores (a publisher's cache offers them)
    neither release nor halt this session's steps, early or late; its own score does."""
    node, bus = _node()
    _feed(node, "stream", _start(0))
    _feed(node, "score", _score(0, alarm=True, session="old"))  # early, of the earlier session
    _feed(node, "stream", _transition(0, session="new"))
    assert len(_actions(bus)) == 1 and not _halts(bus)  # still waiting
    _feed(node, "score", _score(0, alarm=False, session="old"))  # late, of the earlier one
    assert len(_actions(bus)) == 1
    _feed(node, "score", _score(0, alarm=False, session="new"))
    assert [a.step for a in _actions(bus)] == [0, 1]
    assert node.foreign_scores == 1  # the late one; the early one was never matched
    # Both early, this session's first: the earlier session's does not displace it.
    _feed(node, "score", _score(1, alarm=False, session="new"))
    _feed(node, "score", _score(1, alarm=True, session="old"))
    _feed(node, "stream", _transition(1, session="new"))
    assert [a.step for a in _actions(bus)] == [0, 1, 2] and not _halts(bus)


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


def _states(bus: RecordingBus) -> list[NodeState]:
    return [m for _, m in bus.published if isinstance(m, NodeState)]


def test_monitor_loss_suspends_pauses_the_env_and_resumes_when_it_is_back() -> None:
    """Losing the monitor: one halt without episode (env paused), no action until it is back."""
    node, bus = _node()
    _feed(node, "stream", _start(0))
    _feed(node, "stream", _transition(0))  # waiting for its score
    _monitor(node, PARTITION, gone=True)
    halts = _halts(bus)
    lost = f"monitor of partition {PARTITION} lost"
    assert [(h.episode, h.reason) for h in halts] == [(None, lost)]
    assert [(s.state, s.acting) for s in _states(bus)][-1] == ("unguarded", False)
    _feed(node, "score", _score(0, alarm=False))  # a late score acts no more
    _feed(node, "stream", _start(1))
    assert [a.step for a in _actions(bus)] == [0]
    _monitor(node, PARTITION)
    resumes = [m for k, m in bus.published if isinstance(m, Control) and m.command == "resume"]
    assert len(resumes) == 1
    assert [(s.state, s.acting) for s in _states(bus)][-1] == ("guarded", True)
    assert [(a.episode, a.step) for a in _actions(bus)] == [(0, 0), (1, 0)]


def test_no_monitor_yet_holds_the_episode_start() -> None:
    """A victim started before its monitor does not act until the monitor is alive."""
    node, bus = _node(monitor=False)
    node.start()
    _feed(node, "stream", _start(0))
    assert not _actions(bus)
    assert not _halts(bus)  # nothing to pause: the env waits for the first action
    _monitor(node, PARTITION)
    assert node.trusted_partition == PARTITION
    assert [a.step for a in _actions(bus)] == [0]


def test_continue_acts_unguarded_and_says_so_once_per_episode(
        caplog: pytest.LogCaptureFixture) -> None:
    node, bus = _node(on_monitor_loss="continue")
    _feed(node, "stream", _start(0))
    _feed(node, "stream", _transition(0))
    _monitor(node, PARTITION, gone=True)
    assert [a.step for a in _actions(bus)] == [0, 1]  # the pending step is released
    for step in (1, 2, 3):
        _feed(node, "stream", _transition(step))
    assert [a.step for a in _actions(bus)] == [0, 1, 2, 3, 4]
    assert not _halts(bus)
    _feed(node, "stream", _start(1))
    loud = [r for r in caplog.records if "ACTING UNGUARDED" in r.getMessage()]
    assert [r.getMessage().split("episode ")[1][0] for r in loud] == ["0", "1"]
    assert _states(bus)[-1].state == "unguarded"
    assert _states(bus)[-1].acting


def test_verdicts_of_another_partition_are_rejected_and_counted() -> None:
    """A score or alarm of a partition other than the trusted one decides nothing."""
    node, bus = _node()
    _feed(node, "stream", _start(0))
    _feed(node, "stream", _transition(0))
    foreign = _score(0, alarm=True).model_copy(update={"partition_id": "ffffffffffff"})
    with pytest.raises(ProtocolError, match="1 rejected"):
        _feed(node, "score", foreign)
    alarm = Alarm(run_id=RUN, episode=0, step=0, global_step=0, distance=9.0, threshold=0.5,
                  rule="calibrated", partition_id="ffffffffffff")
    with pytest.raises(ProtocolError, match="2 rejected"):
        _feed(node, "alarm", alarm)
    assert not _halts(bus)
    _feed(node, "score", _score(0, alarm=False))
    assert [a.step for a in _actions(bus)] == [0, 1]
    assert node.rejected_verdicts == 2


def test_a_monitor_of_another_partition_does_not_guard() -> None:
    node, bus = _node(monitor=False, expected_partition_id=PARTITION)
    with pytest.raises(ProtocolError, match="does not guard"):
        _monitor(node, "ffffffffffff")
    _feed(node, "stream", _start(0))
    assert not _actions(bus)


def test_samples_the_bus_could_not_recover_are_counted_and_reported() -> None:
    node, bus = _node()
    bus.losses.put(SampleLoss("stream", "publisher-1", 8))
    bus.losses.put(SampleLoss("score", "publisher-2", 1))
    node._report_losses()
    reports = [m for _, m in bus.published if isinstance(m, ErrorReport)]
    assert node.stats.lost == 9
    assert [r.error_count for r in reports] == [1, 2]
    assert "8 sample(s) from publisher-1 lost on stream (8 so far)" in reports[0].error
    assert node.stats.errors_by_channel == {"stream": 1, "score": 1}


def test_ungated_victim_also_suspends_when_its_monitor_goes() -> None:
    """`--no-gate` does not wait for scores, but the fail-safe still holds it."""
    node, bus = _node(gate_on_monitor=False)
    _feed(node, "stream", _start(0))
    _feed(node, "stream", _transition(0))
    assert [a.step for a in _actions(bus)] == [0, 1]
    _monitor(node, PARTITION, gone=True)
    _feed(node, "stream", _transition(1))
    _feed(node, "stream", _start(1))
    assert [a.step for a in _actions(bus)] == [0, 1]
    assert [h.episode for h in _halts(bus)] == [None]


# -- a verdict bound to the transition it judged (issue 18) ---------------------------------
def _perturbed(step: int, **update: object) -> Transition:
    return _transition(step).model_copy(update={"s_next": [0.3, 0.0, 0.2, 0.0], **update})


def test_a_benign_terminated_transition_lends_its_verdict_to_no_other() -> None:
    """The red team's attempt: for step g a benign terminated transition (scored clean, not
    acted on), then a perturbed one whose body names another run, or a wrong action."""
    for lie in ({"run_id": "other-run"}, {"a": [0.0, 1.0]}, {"a": 7}):
        node, bus = _node()
        _feed(node, "stream", _start(0))
        benign = _transition(0).model_copy(update={"terminated": True})
        _feed(node, "stream", benign)
        _feed(node, "score", _score(0, alarm=False, judged=benign))
        with pytest.raises(ProtocolError, match="not acted on"):
            _feed(node, "stream", _perturbed(0, **lie))
        _feed(node, "score", _score(0, alarm=False, judged=_perturbed(0, **lie)))
        assert [a.step for a in _actions(bus)] == [0], lie  # only the episode's first action
        assert node.refused_transitions == 1


def test_a_second_transition_for_a_step_is_refused_and_never_overwrites() -> None:
    node, bus = _node()
    _feed(node, "stream", _start(0))
    _feed(node, "stream", _transition(0))
    with pytest.raises(ProtocolError, match="second transition for step 0"):
        _feed(node, "stream", _perturbed(0))
    with pytest.raises(ProtocolError, match="names other bytes"):
        _feed(node, "score", _score(0, alarm=False, judged=_perturbed(0)))
    assert [a.step for a in _actions(bus)] == [0] and node.mismatched_verdicts == 1
    _feed(node, "score", _score(0, alarm=False))  # the verdict on the first, acted on
    assert [a.step for a in _actions(bus)] == [0, 1]
    assert node.refused_transitions == 1


def test_an_early_score_of_other_bytes_is_no_verdict_and_early_ones_are_bounded() -> None:
    node, bus = _node()
    _feed(node, "stream", _start(0))
    _feed(node, "score", _score(0, alarm=False, judged=_perturbed(0)))
    _feed(node, "stream", _transition(0))
    assert [a.step for a in _actions(bus)] == [0]  # still waiting for its own verdict
    for step in range(1, MAX_EARLY_VERDICTS):  # with the one of other bytes: the bound
        _feed(node, "score", _score(step, alarm=False))
    with pytest.raises(ProtocolError, match="dropped"):
        _feed(node, "score", _score(MAX_EARLY_VERDICTS, alarm=False))
    assert len(node.early_scores) == MAX_EARLY_VERDICTS and node.dropped_early == 1


def test_an_episode_start_moves_only_forward() -> None:
    node, bus = _node()
    _feed(node, "stream", _start(0))
    _feed(node, "stream", _transition(0))
    _feed(node, "score", _score(0, alarm=True))
    assert len(_halts(bus)) == 1
    with pytest.raises(ProtocolError, match="only move forward"):
        _feed(node, "stream", _start(0))  # would lift the halt of episode 0
    _feed(node, "stream", _transition(1))
    assert [a.step for a in _actions(bus)] == [0]


def _alarm(**update: object) -> Alarm:
    fields: dict[str, object] = {"session": "s", **update}
    return Alarm(run_id=RUN, episode=0, step=0, global_step=0, distance=9.0, threshold=0.5,
                 rule="calibrated", partition_id=PARTITION, **fields)  # type: ignore[arg-type]


def test_stale_alarms_are_counted_and_ignored() -> None:
    node, bus = _node()
    _feed(node, "stream", _start(0))
    _feed(node, "stream", _transition(0, session="s"))
    with pytest.raises(ProtocolError, match="stale alarm"):
        _feed(node, "alarm", _alarm(session="earlier"))
    with pytest.raises(ProtocolError, match="stale alarm"):
        _feed(node, "alarm", _alarm(timestamp=time.time() - 9.0))  # re-sent, 9 s old
    assert not _halts(bus) and node.stale_alarms == 2
    _feed(node, "alarm", _alarm())
    assert len(_halts(bus)) == 1


def test_ungated_victim_acts_at_most_max_unscored_ahead_of_its_verdicts() -> None:
    node, bus = _node(gate_on_monitor=False, max_unscored=3)
    _feed(node, "stream", _start(0))
    for step in range(4):
        _feed(node, "stream", _transition(step))
    assert [a.step for a in _actions(bus)] == [0, 1, 2, 3]  # s_0's action and 3 unscored
    with pytest.raises(ProtocolError, match="second transition"):  # one held, never replaced
        _feed(node, "stream", _transition(4))
    _feed(node, "score", _score(1, alarm=False))  # a verdict frees one: the held step acts
    assert [a.step for a in _actions(bus)] == [0, 1, 2, 3, 4]
    _feed(node, "score", _score(0, alarm=True))
    assert len(_halts(bus)) == 1
