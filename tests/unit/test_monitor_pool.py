"""The pool's handovers, step by step: real `MonitorNode`s and detector over an in-memory mesh.

Each member has its own inbox; what one publishes on a score or evidence key reaches the
others, a stream message reaches every member alive, and a member's token coming or going
reaches the others as zenoh's liveliness does. A killed member's inbox is lost with it (what
it had received and not handled is in flight). Every test compares the verdicts with the same
detector run over an unbroken stream: the same steps, once each, the same statistics bit for
bit.
"""

from __future__ import annotations

import queue
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from rlguard.monitor.detector import Detector
from rlguard.monitor.partition import Partition
from rlguard.protocol import EpisodeStart, Keys, Message, Score, Transition, decode, encode
from rlguard.protocol.pool import owner_of
from rlguard.services.bus import Delivery
from rlguard.services.nodes.monitor_node import MonitorNode
from rlguard.services.settings import MonitorNodeSettings
from tests.conftest import REPO
from tests.harness.reliability import clean_rollout

PARTITION = REPO / "monitor" / "partitions" / "cartpole.npz"
DETECTOR = "mahalanobis/window-16"
RUNS = [f"run-{i}" for i in range(8)]
EPISODE = 40


@dataclass
class _Bus:
    """One member's side of the mesh (the methods `MonitorNode` and `MonitorPool` call)."""

    mesh: _Mesh
    inbox: queue.SimpleQueue[Delivery] = field(default_factory=queue.SimpleQueue)
    losses: queue.SimpleQueue[Any] = field(default_factory=queue.SimpleQueue)
    tokens_held: list[str] = field(default_factory=list)
    routers: int = 1  # 0 while cut off from the mesh (`_Mesh.cut`)

    def subscribe(self, key_expr: str, channel: str) -> None: ...
    def watch_liveliness(self, key_expr: str, channel: str) -> None: ...
    def prepare(self, *keys: str) -> None: ...
    def release(self, *keys: str) -> None: ...
    def release_all(self) -> None: ...
    def declare_queryable(self, key_expr: str, answer: Any) -> None: ...
    def announce(self, run_id: str, node: str, detail: str | None = None) -> None: ...

    def connected_routers(self) -> int:
        return self.routers

    def tokens(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        return [t for bus in self.mesh.alive for t in bus.tokens_held]

    def declare_token(self, key: str) -> None:
        self.tokens_held.append(key)
        self.mesh.token(key, self, gone=False)

    def publish(self, key: str, message: Message) -> None:
        self.publish_raw(key, encode(message))

    def publish_raw(self, key: str, payload: bytes) -> None:
        self.mesh.route(self, key, payload)

    def publish_once_raw(self, key: str, payload: bytes) -> None:
        self.mesh.route(self, key, payload)

    def publish_once(self, key: str, message: Message) -> None:
        self.publish_raw(key, encode(message))


@dataclass
class _Mesh:
    alive: list[_Bus] = field(default_factory=list)
    nodes: dict[str, MonitorNode] = field(default_factory=dict)
    buses: dict[str, _Bus] = field(default_factory=dict)
    scores: list[Score] = field(default_factory=list)
    #: Error reports published (input a member rejected while taking a run over).
    errors: list[Message] = field(default_factory=list)
    #: Per member cut off, the stream messages it missed (the publishers' caches hold them).
    missed: dict[str, list[tuple[str, bytes]]] = field(default_factory=dict)

    def join(self, member: str, partition: Partition, **overrides: Any) -> MonitorNode:
        bus = _Bus(self)
        settings = MonitorNodeSettings(partition=PARTITION, detector=DETECTOR, share_runs=True,
                                       member_id=member, **overrides)
        node = MonitorNode(settings, bus, partition)  # type: ignore[arg-type]
        self.alive.append(bus)
        self.nodes[member], self.buses[member] = node, bus
        node.start()
        return node

    def cut(self, member: str) -> None:
        """Its router dies: it and the others see each other's tokens go; nothing reaches it
        (what its publishers put reaches nobody now)."""
        bus = self.buses[member]
        bus.routers = 0
        self.alive.remove(bus)
        for key in bus.tokens_held:
            self.token(key, bus, gone=True)
        for other in self.alive:
            for key in other.tokens_held:
                bus.inbox.put(Delivery("members", key, b"", gone=True))
        self.missed[member] = []

    def heal(self, member: str) -> None:
        """Its router is back: the publishers' caches offer it the stream it missed first (as
        zenoh's advanced subscribers recover it), then tokens are seen again both ways."""
        bus = self.buses[member]
        bus.routers = 1
        for key, payload in self.missed.pop(member):
            bus.inbox.put(Delivery("stream", key, payload))
        for other in self.alive:
            for key in other.tokens_held:
                bus.inbox.put(Delivery("members", key, b"", gone=False))
        self.alive.append(bus)
        for key in bus.tokens_held:
            self.token(key, bus, gone=False)

    def kill(self, member: str) -> None:
        """Gone with whatever it had received and not handled yet."""
        bus = self.buses.pop(member)
        self.nodes.pop(member)
        self.alive.remove(bus)
        for key in bus.tokens_held:
            self.token(key, bus, gone=True)

    def token(self, key: str, owner: _Bus, *, gone: bool) -> None:
        for bus in self.alive:
            if bus is not owner:
                bus.inbox.put(Delivery("members", key, b"", gone=gone))

    def route(self, sender: _Bus, key: str, payload: bytes) -> None:
        if key.endswith("/monitor/score"):
            message = decode(payload)
            assert isinstance(message, Score)
            self.scores.append(message)
            channel = "pool_score"
        elif key.endswith("/monitor/state"):
            channel = "run_state"
        elif key.endswith("/error/monitor"):
            self.errors.append(decode(payload))
            return
        else:
            return  # alarms, errors: nobody in the pool reads them
        for bus in self.alive:
            bus.inbox.put(Delivery(channel, key, payload))  # the sender's own too, as zenoh

    def send(self, key: str, message: Message) -> None:
        for bus in self.alive:
            bus.inbox.put(Delivery("stream", key, encode(message)))
        for missed in self.missed.values():
            missed.append((key, encode(message)))

    def pump(self, *, only: str | None = None) -> None:
        """Every member handles its inbox until all are empty (or only `only` does)."""
        busy = True
        while busy:
            busy = False
            for member, node in list(self.nodes.items()):
                if only is not None and member != only:
                    continue
                bus = self.buses[member]
                while not bus.inbox.empty():
                    node.handle(bus.inbox.get())
                    busy = True
                node.on_tick()


@dataclass
class _Agent:
    """The runs' perceived streams: one session each, episodes of EPISODE clean steps."""

    partition: Partition
    rows: list[tuple[list[float], int, list[float], float]]
    sent: dict[str, list[tuple[int, int, list[float]]]] = field(default_factory=dict)

    def step(self, mesh: _Mesh, run_id: str, g: int) -> None:
        s, a, s_next, r = self.rows[(g + 31 * RUNS.index(run_id)) % len(self.rows)]
        keys = Keys(run_id)
        episode, step = divmod(g, EPISODE)
        if step == 0:
            mesh.send(keys.perceived_stream, EpisodeStart(
                run_id=run_id, episode=episode, global_step=g, domain="cartpole",
                observation=s, session=f"session-{run_id}"))
        mesh.send(keys.perceived_stream, Transition(
            run_id=run_id, episode=episode, step=step, global_step=g, s=s, a=a, s_next=s_next,
            r=r, terminated=False, truncated=False, session=f"session-{run_id}"))
        row = self.partition.layout.row(s, a, s_next, r).tolist()
        self.sent.setdefault(run_id, []).append((g, episode, row))

    def expected(self, detector: Detector) -> dict[tuple[str, int], float]:
        out = {}
        for run_id, sent in self.sent.items():
            X = np.asarray([row for _, _, row in sent])
            episodes = np.asarray([e for _, e, _ in sent])
            stats = detector.score_episodes(X, episodes).statistic.tolist()
            out.update({(run_id, g): stat for (g, _, _), stat in zip(sent, stats, strict=True)})
        return out


@pytest.fixture(scope="module")
def partition() -> Partition:
    return Partition.load(PARTITION)


@pytest.fixture(scope="module")
def rows() -> list[tuple[list[float], int, list[float], float]]:
    return clean_rollout(400)



def _play(mesh: _Mesh, agent: _Agent, steps: range) -> int:
    """Every run takes each of `steps` in turn, the mesh delivering after each; the next
    global step."""
    for g in steps:
        for run_id in RUNS:
            agent.step(mesh, run_id, g)
        mesh.pump()
    return steps.stop


def _check(mesh: _Mesh, agent: _Agent, detector: Detector) -> None:
    """Every step sent scored once, with the unbroken stream's statistic."""
    judged = [(s.run_id, s.global_step) for s in mesh.scores]
    assert len(judged) == len(set(judged)), "a step was scored twice"
    expected = agent.expected(detector)
    assert set(judged) == set(expected), "a step was not scored"
    wrong = [(s.run_id, s.global_step) for s in mesh.scores
             if s.statistic != expected[(s.run_id, s.global_step)]]
    assert not wrong, f"statistics differ from an unbroken stream at {wrong[:5]}"


def test_a_killed_members_runs_go_on_exactly_from_the_first_step_it_did_not_score(
        partition: Partition, rows: list[tuple[list[float], int, list[float], float]]) -> None:
    mesh, agent = _Mesh(), _Agent(partition, rows)
    detector = Detector(partition, DETECTOR)
    mesh.join("a", partition)
    mesh.join("b", partition)
    mesh.pump()
    moved = [r for r in RUNS if owner_of(r, ["a", "b"]) == "a"]
    assert 0 < len(moved) < len(RUNS)
    # Mid-episode, the window full, evidence 3 steps past a's last state.
    _play(mesh, agent, range(27))
    for run_id in RUNS:  # in flight: both received step 27, only b handled it
        agent.step(mesh, run_id, 27)
    mesh.pump(only="b")
    for run_id in moved[:2]:  # and a scored step 28 of two runs before it died
        agent.step(mesh, run_id, 28)
    mesh.pump(only="a")
    mesh.pump(only="b")
    mesh.kill("a")
    mesh.pump()
    for g in range(28, 70):
        for run_id in RUNS:
            if g > 28 or run_id not in moved[:2]:
                agent.step(mesh, run_id, g)
        mesh.pump()
    _check(mesh, agent, detector)
    pool = mesh.nodes["b"].pool
    assert pool is not None and pool.takeovers >= len(moved)
    assert pool.replayed_silently >= 2  # the steps a scored that b replayed without a verdict


def test_a_restarted_member_takes_back_its_runs_from_the_handover_point_only(
        partition: Partition, rows: list[tuple[list[float], int, list[float], float]]) -> None:
    mesh, agent = _Mesh(), _Agent(partition, rows)
    detector = Detector(partition, DETECTOR)
    mesh.join("a", partition)
    mesh.join("b", partition)
    mesh.pump()
    _play(mesh, agent, range(10))
    mesh.kill("a")
    mesh.pump()
    history: list[tuple[str, Message]] = []
    _play(mesh, agent, range(10, 33))
    # The same member id comes back; the publishers' caches offer it the runs' history first.
    for run_id in RUNS:
        for g, episode, _ in agent.sent[run_id]:
            s, a, s_next, r = rows[(g + 31 * RUNS.index(run_id)) % len(rows)]
            history.append((Keys(run_id).perceived_stream, Transition(
                run_id=run_id, episode=episode, step=g % EPISODE, global_step=g, s=s, a=a,
                s_next=s_next, r=r, terminated=False, truncated=False,
                session=f"session-{run_id}")))
    before = len(mesh.scores)
    a = mesh.join("a", partition)
    for key, message in history:
        mesh.buses["a"].inbox.put(Delivery("stream", key, encode(message)))
    mesh.pump()
    assert len(mesh.scores) == before  # no history scored, by anyone
    _play(mesh, agent, range(33, 60))
    _check(mesh, agent, detector)
    back = {s.run_id for s in mesh.scores[before:]} & set(RUNS)
    assert back == set(RUNS)
    assert a.pool is not None and set(a.held_runs()) == {
        r for r in RUNS if owner_of(r, ["a", "b"]) == "a"}  # only its own runs came back


def test_a_member_of_another_rule_is_refused(partition: Partition) -> None:
    from rlguard.protocol import ProtocolError, RunState

    mesh = _Mesh()
    node = mesh.join("a", partition)
    state = RunState(run_id="run-0", pool="default", member="z",
                     partition_id=partition.partition_id, rule="centroid/step", global_step=3)
    with pytest.raises(ProtocolError, match="cannot be resumed"):
        node.handle(Delivery("run_state", Keys("run-0").run_state, encode(state)))


def _owned_by(member: str, members: list[str], n: int) -> list[str]:
    runs = [f"run-{i}" for i in range(64)]
    return [r for r in runs if owner_of(r, members) == member][:n]


def test_a_successor_resumes_every_session_of_a_run_apart(
        partition: Partition, rows: list[tuple[list[float], int, list[float], float]]) -> None:
    """Two sessions of one run (an agent restarted under its run id, its old session's steps
    still coming) are two streams: both are handed over, each with its own statistic and
    last global step."""
    mesh = _Mesh()
    detector = Detector(partition, DETECTOR)
    mesh.join("a", partition)
    mesh.join("b", partition)
    mesh.pump()
    (run_id,) = _owned_by("a", ["a", "b"], 1)
    keys = Keys(run_id)
    sent: dict[str, list[list[float]]] = {"old": [], "new": []}

    def step(session: str, g: int) -> None:
        s, a, s_next, r = rows[(g + (7 if session == "new" else 0)) % len(rows)]
        if g == 0:
            mesh.send(keys.perceived_stream, EpisodeStart(
                run_id=run_id, episode=0, global_step=0, domain="cartpole", observation=s,
                session=session))
        mesh.send(keys.perceived_stream, Transition(
            run_id=run_id, episode=0, step=g, global_step=g, s=s, a=a, s_next=s_next, r=r,
            terminated=False, truncated=False, session=session))
        sent[session].append(partition.layout.row(s, a, s_next, r).tolist())

    for g in range(23):  # 46 scored messages: the last state 2 behind the last step
        step("old", g)
        step("new", g)
        mesh.pump()
    mesh.kill("a")
    mesh.pump()
    for g in range(23, 40):
        step("old", g)
        step("new", g)
        mesh.pump()
    for session, X in sent.items():
        expected = detector.score_episodes(np.asarray(X), np.zeros(len(X), int)).statistic
        got = sorted((s.global_step, s.statistic) for s in mesh.scores if s.session == session)
        assert [g for g, _ in got] == list(range(40)), f"{session}: a step lost or doubled"
        assert [v for _, v in got] == expected.tolist(), f"{session}: statistics differ"
    b = mesh.nodes["b"]
    assert b.pool is not None and b.pool.takeovers >= 1 and b.refused_steps == 0


def test_a_run_refused_for_its_env_stays_refused_on_its_successor(
        partition: Partition, rows: list[tuple[list[float], int, list[float], float]]) -> None:
    """The owner refuses a run of another env; its successor, whose backlog no longer holds
    that episode start, refuses the run too (the refusal is part of the evidence)."""
    from rlguard.protocol import ProtocolError

    mesh = _Mesh()
    mesh.join("a", partition, handover_backlog=16)
    mesh.join("b", partition, handover_backlog=16)
    mesh.pump()
    (run_id,) = _owned_by("a", ["a", "b"], 1)
    keys = Keys(run_id)
    refused = 0

    def deliver() -> None:
        nonlocal refused
        for member, node in list(mesh.nodes.items()):
            inbox = mesh.buses[member].inbox
            while not inbox.empty():
                try:
                    node.handle(inbox.get())
                except ProtocolError as exc:
                    assert "refused" in str(exc)
                    refused += 1

    s = rows[0][0]
    mesh.send(keys.perceived_stream, EpisodeStart(
        run_id=run_id, episode=0, global_step=0, domain="Acrobot-v1", observation=s,
        session="x"))
    for g in range(40):  # more than b keeps: the episode start is out of its backlog
        s, a, s_next, r = rows[g]
        mesh.send(keys.perceived_stream, Transition(
            run_id=run_id, episode=0, step=g, global_step=g, s=s, a=a, s_next=s_next, r=r,
            terminated=False, truncated=False, session="x"))
        deliver()
    # Each refused: raised, or reported if met in a's takeover of the run (from b, empty).
    assert refused + len(mesh.errors) == 41 and not mesh.scores
    mesh.kill("a")
    refused, mesh.errors = 0, []
    deliver()
    for g in range(40, 50):
        s, a, s_next, r = rows[g]
        mesh.send(keys.perceived_stream, Transition(
            run_id=run_id, episode=0, step=g, global_step=g, s=s, a=a, s_next=s_next, r=r,
            terminated=False, truncated=False, session="x"))
        deliver()
    assert refused == 10 and not mesh.scores  # b scored none of them
    assert all("refused" in str(e) for e in mesh.errors)


def test_a_member_that_dies_just_after_a_handover_gives_its_runs_back_exactly(
        partition: Partition, rows: list[tuple[list[float], int, list[float], float]]) -> None:
    """a restarts and is handed its runs, scores fewer steps than `state_every`, dies: b
    takes them back from its own handover (the newest evidence), not from a's older state
    of its first life, so no window restarts."""
    mesh, agent = _Mesh(), _Agent(partition, rows)
    detector = Detector(partition, DETECTOR)
    mesh.join("a", partition)
    mesh.join("b", partition)
    mesh.pump()
    g = 0
    g = _play(mesh, agent, range(g, g + 10))  # a publishes evidence of its runs (every 4 steps)
    mesh.kill("a")
    mesh.pump()
    g = _play(mesh, agent, range(g, g + 15))
    mesh.join("a", partition)  # b hands a its runs back at step 24
    mesh.pump()
    # a scores steps 25, 26: no evidence of its own published yet.
    g = _play(mesh, agent, range(g, g + 2))
    mesh.kill("a")
    mesh.pump()
    g = _play(mesh, agent, range(g, g + 20))
    _check(mesh, agent, detector)


def test_a_member_cut_off_and_back_scores_nothing_twice_and_loses_nothing(
        partition: Partition, rows: list[tuple[list[float], int, list[float], float]],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """a's router dies while the agents go on through b; a's handover waits run out while it
    is cut off. Back, a is offered the whole stream it missed first (the publishers' caches):
    it takes its runs back by b's handovers, scoring none of that history."""
    import time

    from rlguard.services.nodes import pool

    monkeypatch.setattr(pool, "HANDOVER_WAIT_S", 0.05)
    mesh, agent = _Mesh(), _Agent(partition, rows)
    detector = Detector(partition, DETECTOR)
    mesh.join("a", partition)
    mesh.join("b", partition)
    mesh.pump()
    g = 0
    g = _play(mesh, agent, range(g, g + 10))
    mesh.kill("a")  # a restarts: b hands its runs back, a is cut off before the handovers
    mesh.pump()
    g = _play(mesh, agent, range(g, g + 5))
    a = mesh.join("a", partition)
    for run_id in RUNS:  # a delivery of each run reaches a first: its runs' waits begin
        agent.step(mesh, run_id, g)
    mesh.pump(only="a")
    mesh.cut("a")
    mesh.pump()
    g += 1
    g = _play(mesh, agent, range(g, g + 30))  # b scores every run meanwhile
    time.sleep(0.1)  # a's waits run out while it is cut off
    mesh.pump()
    before = len(mesh.scores)
    mesh.heal("a")
    mesh.pump()
    assert len(mesh.scores) == before  # none of the history scored again
    time.sleep(0.1)  # past the re-check of who is alive
    g = _play(mesh, agent, range(g, g + 20))
    _check(mesh, agent, detector)
    assert a.pool is not None and set(a.held_runs()) == {
        r for r in RUNS if owner_of(r, ["a", "b"]) == "a"}
