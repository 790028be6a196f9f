"""Fault scenarios over a real loopback bus: the chaos tests and `benchmarks/reliability.py`.

Each scenario starts what it needs (routers and monitors as `rlguard` child processes, so they
can be SIGKILLed or SIGSTOPped; the other nodes as threads of this process), injects one fault,
and returns measured figures. Everything listens on 127.0.0.1 only; every wait is bounded, and
every child is killed (by its own pid) when the scenario ends.
"""

from __future__ import annotations

import contextlib
import os
import queue
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np

from rlguard.monitor.partition import Partition
from rlguard.protocol import (
    Action,
    Alarm,
    Control,
    EpisodeEnd,
    EpisodeStart,
    ErrorReport,
    Keys,
    Message,
    NodeState,
    ProtocolError,
    Score,
    Transition,
    decode,
    encode,
)
from rlguard.protocol.codec import digest
from rlguard.protocol.messages import SCHEMA_VERSION
from rlguard.services.bus import Bus
from rlguard.services.demo import free_port
from rlguard.services.nodes.base import Node, NodeStats
from rlguard.services.runner import NodeSettings, build_node
from rlguard.services.settings import (
    BusSettings,
    EnvNodeSettings,
    MonitorNodeSettings,
    ProxyNodeSettings,
    VictimNodeSettings,
)
from rlguard.simulators.domains import make_env
from rlguard.simulators.victims import load_victim

REPO = Path(__file__).resolve().parents[2]
SHIPPED_CARTPOLE = REPO / "monitor" / "partitions" / "cartpole.npz"
SECURE_CONFIG = REPO / "config" / "router-secure.json5"
#: Upper bound of any single wait in a scenario.
WAIT_S = 90.0


class ScenarioError(RuntimeError):
    """A scenario could not be carried out (a child did not come up, a wait ran out)."""


# --- processes and threads --------------------------------------------------------------------


@dataclass
class Children:
    """`rlguard` child processes of one scenario; all killed (by pid) at the end."""

    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)

    def spawn(self, *args: str) -> subprocess.Popen[bytes]:
        command = [sys.executable, "-m", "rlguard", "--log-level", "WARNING", *args]
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                cwd=REPO)
        self.procs.append(proc)
        return proc

    def kill_all(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=10)


@contextlib.contextmanager
def children() -> Iterator[Children]:
    kids = Children()
    try:
        yield kids
    finally:
        kids.kill_all()


def wait_for_port(port: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    msg = f"nothing listens on 127.0.0.1:{port} after {timeout_s} s"
    raise ScenarioError(msg)


def spawn_router(kids: Children, port: int) -> subprocess.Popen[bytes]:
    proc = kids.spawn("router", "--listen", f"tcp/127.0.0.1:{port}")
    wait_for_port(port)
    return proc


def spawn_monitor(kids: Children, port: int, run_id: str,
                  partition: Path = SHIPPED_CARTPOLE) -> subprocess.Popen[bytes]:
    return kids.spawn("node", "monitor", "--run-id", run_id, "--partition", str(partition),
                      "--connect", f"tcp/127.0.0.1:{port}", "--idle-timeout", "600")


@dataclass
class NodeThreads:
    """Nodes run as threads of this process; their stats, and any exception, are kept."""

    stop: threading.Event = field(default_factory=threading.Event)
    threads: dict[str, threading.Thread] = field(default_factory=dict)
    nodes: dict[str, Node] = field(default_factory=dict)
    stats: dict[str, NodeStats] = field(default_factory=dict)
    crashes: dict[str, BaseException] = field(default_factory=dict)

    def start(self, name: str, settings: NodeSettings) -> None:
        partition = (Partition.load(settings.partition)
                     if isinstance(settings, MonitorNodeSettings) else None)

        def target() -> None:
            try:
                with Bus(settings.bus) as bus:
                    node = self.nodes[name] = build_node(settings, bus, partition)
                    self.stats[name] = node.run(self.stop)
            except BaseException as exc:  # a crash is what the scenarios count
                self.crashes[name] = exc

        thread = threading.Thread(target=target, name=f"node-{name}", daemon=True)
        self.threads[name] = thread
        thread.start()

    def live_errors(self, name: str, channel: str) -> int:
        """Errors the node `name` has counted so far on `channel` (0 if it is not up)."""
        node = self.nodes.get(name)
        return 0 if node is None else node.stats.errors_by_channel.get(channel, 0)

    def join(self) -> None:
        self.stop.set()
        for thread in self.threads.values():
            thread.join(timeout=20)


@contextlib.contextmanager
def node_threads() -> Iterator[NodeThreads]:
    nodes = NodeThreads()
    try:
        yield nodes
    finally:
        nodes.join()


def client(port: int, **extra: object) -> BusSettings:
    return BusSettings(connect=[f"tcp/127.0.0.1:{port}"], **extra)


def start_run(nodes: NodeThreads, bus: BusSettings, run_id: str, *, episodes: int,
              monitor: Path | None, attack: str = "none", victim: bool = True,
              idle_timeout_s: float = 60.0) -> None:
    """Proxy, victim (unless run elsewhere) and env of one run as threads, and its monitor if
    given a partition."""
    if monitor is not None:
        nodes.start(f"monitor-{run_id}", MonitorNodeSettings(
            run_id=run_id, partition=monitor, bus=bus, idle_timeout_s=idle_timeout_s))
    nodes.start(f"proxy-{run_id}", ProxyNodeSettings(
        run_id=run_id, attack=attack, bus=bus, idle_timeout_s=idle_timeout_s))
    if victim:
        nodes.start(f"victim-{run_id}", VictimNodeSettings(
            run_id=run_id, bus=bus, idle_timeout_s=idle_timeout_s))
    nodes.start(f"env-{run_id}", EnvNodeSettings(
        run_id=run_id, episodes=episodes, seed=3, bus=bus, idle_timeout_s=idle_timeout_s,
        await_nodes=["proxy", "victim", "monitor"], await_timeout_s=WAIT_S))


# --- observing ---------------------------------------------------------------------------------


#: What an observer accepts on each of its channels.
CHANNEL_KINDS: dict[str, type | tuple[type, ...]] = {
    "score": Score, "alarm": Alarm, "end": EpisodeEnd, "state": NodeState, "action": Action,
    "error": ErrorReport, "perceived": (EpisodeStart, Transition), "control": Control,
}


@dataclass
class Observer:
    """A client that decodes what it receives, with the time each message arrived."""

    bus: Bus
    seen: list[tuple[float, str, Message]] = field(default_factory=list)
    undecodable: int = 0

    def watch(self, keys: Keys, channels: tuple[str, ...]) -> None:
        where = {"score": keys.score, "alarm": keys.alarm, "end": keys.episode_end,
                 "perceived": keys.perceived_stream, "state": keys.state("victim"),
                 "action": keys.action, "error": keys.error("*")}
        for channel in channels:
            self.bus.subscribe(where[channel], channel)

    def _take(self, channel: str, payload: bytes) -> None:
        try:
            message = decode(payload)
        except ProtocolError:
            self.undecodable += 1
            return
        if not isinstance(message, CHANNEL_KINDS[channel]):
            self.undecodable += 1  # e.g. a fuzzed end-of-episode sent on the score key
            return
        self.seen.append((time.monotonic(), channel, message))

    def pump(self, until: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if until():
                return True
            try:
                delivery = self.bus.inbox.get(timeout=0.02)
            except queue.Empty:
                continue
            self._take(delivery.channel, delivery.payload)
        return until()

    def drain(self) -> None:
        """Take whatever has arrived, without waiting."""
        while True:
            try:
                delivery = self.bus.inbox.get_nowait()
            except queue.Empty:
                return
            self._take(delivery.channel, delivery.payload)

    def of(self, kind: type, since: float = 0.0) -> list:  # type: ignore[type-arg]
        return [m for t, _, m in self.seen if isinstance(m, kind) and t >= since]

    def first(self, predicate: Callable[[Message], bool], since: float) -> float | None:
        for t, _, m in self.seen:
            if t >= since and predicate(m):
                return t
        return None


def scored_steps(observer: Observer, run_id: str | None = None) -> list[int]:
    return [s.global_step for s in observer.of(Score) if run_id is None or s.run_id == run_id]


def transitions_done(observer: Observer) -> int:
    """Transitions the env has made so far, from its last episode end (a cumulative count)."""
    ends = observer.of(EpisodeEnd)
    return max((e.global_step for e in ends), default=0)


# --- scenario: forged alarms and controls -------------------------------------------------------


def forged_deliveries(receiver: BusSettings, forger: BusSettings,
                      authorised: dict[str, BusSettings], run_id: str = "trust",
                      timeout_s: float = 2.0) -> dict[str, int]:
    """How many forged alarms / controls reach a subscriber, next to authorised ones.

    The authorised publications are sent after the forged ones on the same keys: once they
    have arrived, anything forged that was going to be delivered has been.
    """
    keys = Keys(run_id)
    with Bus(receiver) as rx, Bus(forger) as fx:
        rx.subscribe(keys.alarm, "alarm")
        rx.subscribe(keys.control("monitor"), "control")
        time.sleep(0.3)  # the subscriptions reach the router
        fx.publish(keys.alarm, Alarm(run_id=run_id, episode=0, step=3, global_step=3,
                                     distance=9.0, threshold=1.0, rule="calibrated",
                                     partition_id="forgedforged"))
        fx.publish(keys.control("monitor"),
                   Control(run_id=run_id, command="stop", reason="forged"))
        with Bus(authorised["alarm"]) as monitor, Bus(authorised["control"]) as operator:
            time.sleep(0.3)
            monitor.publish(keys.alarm, Alarm(run_id=run_id, episode=0, step=3, global_step=3,
                                              distance=9.0, threshold=1.0, rule="calibrated",
                                              partition_id="0123456789ab"))
            operator.publish(keys.control("monitor"), Control(run_id=run_id, command="halt"))
            observer = Observer(rx)
            observer.pump(lambda: len(observer.seen) >= 4, timeout_s)
    alarms = observer.of(Alarm)
    controls = observer.of(Control)
    return {
        "forged_alarms": sum(a.partition_id == "forgedforged" for a in alarms),
        "forged_controls": sum(c.reason == "forged" for c in controls),
        "authorised_alarms": sum(a.partition_id == "0123456789ab" for a in alarms),
        "authorised_controls": sum(c.command == "halt" for c in controls),
    }


def secure_identity(credentials: Path, endpoint: str, user: str) -> BusSettings:
    return BusSettings(profile="secure", connect=[endpoint], username=user,
                       password_file=credentials / f"{user}.password")


def secure_router(credentials: Path, endpoint: str) -> BusSettings:
    return BusSettings(mode="router", profile="secure", zenoh_config=SECURE_CONFIG,
                       listen=[endpoint], connect=[], usrpwd_dictionary=credentials / "users.txt")


# --- scenario: the monitor dies or freezes ------------------------------------------------------


def _state_is(state: str) -> Callable[[Message], bool]:
    def matches(message: Message) -> bool:
        return isinstance(message, NodeState) and message.state == state

    return matches


unguarded, guarded = _state_is("unguarded"), _state_is("guarded")


@dataclass(frozen=True)
class MonitorLoss:
    """What the victim did when its monitor was killed (or frozen), then came back."""

    suspend_ms: float  # fault -> the victim suspends the agent (its `unguarded` state)
    actions_after_suspend: int  # actions the victim sent after it said it was suspended
    episodes_ended_while_suspended: int  # 1: the halted one; more would be a loop of episodes
    resumed: bool  # a new monitor of the same partition brought the run back
    resume_ms: float | None  # new monitor started -> the victim's `guarded` state seen
    step_ms: float  # mean time of one step of the run before the fault
    #: Actions on a transition no score was seen for, from the fault to the new monitor.
    unscored_actions: int = 0
    max_unscored: int = 0  # the victim's bound on them


def monitor_loss(fault: signal.Signals, *, pause_s: float = 1.5,
                 partition: Path = SHIPPED_CARTPOLE, max_unscored: int = 16) -> MonitorLoss:
    """SIGKILL or SIGSTOP the monitor mid-run; measure the victim's suspension and resume.

    The victim is ungated (`--no-gate`): it acts before each verdict, so a suspension that did
    not hold would show as actions; those stamped after its `unguarded` state are counted,
    with no grace, and so are the actions on transitions no score came for.
    """
    run_id = "failsafe"
    keys = Keys(run_id)
    port = free_port()
    router = BusSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"], connect=[])
    with Bus(router) as hub, children() as kids, node_threads() as nodes:
        observer = Observer(hub)
        observer.watch(keys, ("score", "end", "state", "action"))
        monitor = spawn_monitor(kids, port, run_id, partition)
        # The victim in its own process, as deployed: its reaction is not slowed by this
        # process's other threads.
        kids.spawn("node", "victim", "--run-id", run_id, "--domain", "cartpole", "--no-gate",
                   "--max-unscored", str(max_unscored),
                   "--connect", f"tcp/127.0.0.1:{port}", "--idle-timeout", "600")
        start_run(nodes, client(port), run_id, episodes=1000, monitor=None, victim=False)
        if not observer.pump(lambda: len(observer.of(Score)) >= 50):
            msg = "the run did not start"
            raise ScenarioError(msg)
        score_times = [t for t, _, m in observer.seen if isinstance(m, Score)]
        step_ms = (score_times[-1] - score_times[0]) * 1000 / (len(score_times) - 1)
        t_fault, wall_fault = time.monotonic(), time.time()
        os.kill(monitor.pid, fault)
        observer.pump(lambda: observer.first(unguarded, t_fault) is not None, 30)
        t_suspend = observer.first(unguarded, t_fault)
        if t_suspend is None:
            msg = f"the victim did not go unguarded within 30 s of {fault.name}"
            raise ScenarioError(msg)
        # When the victim suspended the agent: the timestamp of its `unguarded` state (same
        # host, same clock), not when the observer heard of it one hop later.
        (state,) = [m for m in observer.of(NodeState, since=t_fault) if unguarded(m)][:1]
        observer.pump(lambda: False, pause_s)  # suspended: nothing should move
        t_pause_end = time.monotonic()
        # Stamped by the victim after it said it suspended the agent (one clock, one host).
        actions_after = sum(a.timestamp > state.timestamp for a in observer.of(Action))
        ended = len(observer.of(EpisodeEnd, since=t_fault))
        scored = {(s.episode, s.step) for s in observer.of(Score)}
        # Action of step k+1 acts on transition k; step 0 acts on the episode start.
        unscored = sum(a.step > 0 and (a.episode, a.step - 1) not in scored
                       for a in observer.of(Action, since=t_fault))
        monitor.kill()
        monitor.wait(timeout=10)
        t_restart = time.monotonic()
        spawn_monitor(kids, port, run_id, partition)
        observer.pump(lambda: observer.first(guarded, t_restart) is not None, 60)
        t_guarded = observer.first(guarded, t_restart)
        resumed = observer.pump(lambda: len(observer.of(Score, since=t_pause_end)) >= 20, 30)
        for node in ("env", "proxy", "victim"):
            hub.publish(keys.control(node), Control(run_id=run_id, command="stop"))
    return MonitorLoss(
        suspend_ms=(state.timestamp - wall_fault) * 1000,
        actions_after_suspend=actions_after,
        episodes_ended_while_suspended=ended,
        resumed=resumed and t_guarded is not None,
        resume_ms=None if t_guarded is None else (t_guarded - t_restart) * 1000,
        step_ms=step_ms,
        unscored_actions=unscored,
        max_unscored=max_unscored,
    )


# --- scenario: the router is killed and restarted -----------------------------------------------


@dataclass(frozen=True)
class RouterRestart:
    transitions: int  # made by the env over the whole run
    scored: int  # scores received
    lost: int  # transitions with no score
    duplicated: int  # scores received more than once
    reported_losses: int  # samples the nodes reported as unrecoverable
    outage_ms: float


def router_restart(*, episodes: int = 4, kill_after_scores: int = 300, outage_s: float = 1.0,
                   partition: Path = SHIPPED_CARTPOLE) -> RouterRestart:
    """SIGKILL the router mid-run, restart it on the same port; count lost and doubled scores."""
    run_id = "restart"
    keys = Keys(run_id)
    port = free_port()
    with children() as kids, node_threads() as nodes:
        router = spawn_router(kids, port)
        observer = Observer(Bus(client(port)))
        try:
            observer.watch(keys, ("score", "end", "error"))
            spawn_monitor(kids, port, run_id, partition)
            start_run(nodes, client(port), run_id, episodes=episodes, monitor=None)
            if not observer.pump(lambda: len(observer.of(Score)) >= kill_after_scores):
                msg = "the run did not start"
                raise ScenarioError(msg)
            t_kill = time.monotonic()
            router.kill()
            router.wait(timeout=10)
            time.sleep(outage_s)
            spawn_router(kids, port)
            outage_ms = (time.monotonic() - t_kill) * 1000
            observer.pump(lambda: len(observer.of(EpisodeEnd)) >= episodes
                          and len(observer.of(Score)) >= transitions_done(observer))
            observer.pump(lambda: False, 0.5)  # late duplicates, if any, arrive now
            total = transitions_done(observer)
            steps = scored_steps(observer, run_id)
            for node in ("proxy", "victim"):
                observer.bus.publish(keys.control(node), Control(run_id=run_id, command="stop"))
        finally:
            observer.bus.close()
    nodes_lost = sum(s.lost for s in nodes.stats.values())
    return RouterRestart(
        transitions=total,
        scored=len(steps),
        lost=len(set(range(total)) - set(steps)),
        duplicated=len(steps) - len(set(steps)),
        reported_losses=nodes_lost + observer.bus.losses.qsize(),
        outage_ms=outage_ms,
    )


# --- scenario: fuzzed payloads while valid traffic flows ----------------------------------------


#: Each node's input keys and the one kind of message it accepts there.
def fuzz_targets(keys: Keys) -> dict[str, tuple[tuple[str, str], ...]]:
    """key -> ((node, channel), ...): who subscribes to it, under which channel name."""
    return {
        keys.true_stream: (("proxy", "stream"),),
        keys.perceived_stream: (("victim", "stream"), ("monitor", "stream")),
        keys.executed_action: (("env", "action"),),
        keys.action: (("proxy", "action"),),
        keys.score: (("victim", "score"),),
        keys.alarm: (("victim", "alarm"),),
        keys.control("env"): (("env", "control"),),
        keys.control("proxy"): (("proxy", "control"),),
        keys.control("victim"): (("victim", "control"),),
        keys.control("monitor"): (("monitor", "control"),),
    }


def _accepted_kinds(key: str) -> set[str]:
    if key.endswith("/stream"):
        return {"episode_start", "transition"}
    if key.endswith("/action"):
        return {"action"}
    if "/control/" in key:
        return {"control"}
    return {key.rsplit("/", 1)[-1]}  # score, alarm


def _valid_samples(run_id: str) -> list[Message]:
    return [
        EpisodeStart(run_id=run_id, episode=9, global_step=0, domain="cartpole",
                     observation=[0.0] * 4),
        Transition(run_id=run_id, episode=9, step=0, global_step=0, s=[0.0] * 4, a=0,
                   s_next=[0.0] * 4, r=1.0, terminated=False, truncated=False),
        Action(run_id=run_id, episode=9, step=0, action=0),
        Score(run_id=run_id, episode=9, step=0, global_step=0, distance=0.1, nearest_cluster=0,
              threshold=1.0, alarm=False, rule="calibrated", paper_threshold=1.0,
              paper_alarm=False, partition_id="0123456789ab"),
        Alarm(run_id=run_id, episode=9, step=0, global_step=0, distance=9.0, threshold=1.0,
              rule="calibrated", partition_id="0123456789ab"),
        Control(run_id=run_id, command="stop"),
        EpisodeEnd(run_id=run_id, episode=9, steps=1, global_step=1, episode_return=1.0,
                   outcome="halted"),
    ]


def fuzz_payload(rng: random.Random, key: str, run_id: str) -> bytes:
    """A payload that no subscriber of `key` may accept: bad bytes, bad fields, wrong kind."""
    samples = _valid_samples(run_id)
    base = rng.choice(samples).model_dump(mode="python")
    case = rng.randrange(100)
    if case < 20:
        return rng.randbytes(rng.randrange(0, 200))
    if case < 35:
        whole = encode(rng.choice(samples))
        return whole[: rng.randrange(0, len(whole))]  # truncated
    if case < 50:
        accepted = _accepted_kinds(key)
        return encode(rng.choice([m for m in samples if m.kind not in accepted]))  # wrong kind
    if case < 62:
        base["v"] = rng.choice([0, SCHEMA_VERSION + 1, "1", None, 1.0])
    elif case < 80:
        # A value no field accepts (every field is a scalar, a string or a flat vector).
        name = rng.choice([k for k in base if k not in ("kind", "v")])
        base[name] = rng.choice([{"a": 1}, [[1.0]]])
    elif case < 92:
        vector = next((k for k in ("s", "observation") if k in base), None)
        if vector is None:
            base["kind"] = "no-such-kind"
        else:
            base[vector] = [float("nan")] * rng.randrange(1, 6)
    elif case < 93:
        base = {"kind": "transition", "v": SCHEMA_VERSION, "run_id": run_id, "s": [0.0] * 20_000}
    else:
        base["kind"] = rng.choice(["", "score2", 7, None])
    return msgpack.packb(base, use_bin_type=True)


@dataclass(frozen=True)
class FuzzResult:
    payloads: int
    crashes: int  # node threads that raised
    expected_rejections: int  # payloads x subscribers of their key
    #: Error reports naming a fuzzed payload (node, key, digest) it was sent, each matched to
    #: one payload sent there: a report of anything else does not count.
    counted_rejections: int
    other_reports: int  # error reports that match no fuzzed payload (late valid input)
    valid_transitions: int
    valid_lost: int  # valid transitions with no score
    valid_duplicated: int  # valid transitions scored more than once


def fuzz(payloads: int, *, min_valid: int = 200, seed: int = 0,
         partition: Path = SHIPPED_CARTPOLE) -> FuzzResult:
    """Fuzzed payloads on every key each node subscribes to, while a valid run flows.

    The env plays episodes for as long as the fuzzing lasts; then a `halt` cuts the run, and
    every transition it made must have been scored exactly once.
    """
    run_id = "fuzz"
    keys = Keys(run_id)
    targets = fuzz_targets(keys)
    rng = random.Random(seed)
    port = free_port()
    router = BusSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"], connect=[])
    expected: Counter[tuple[str, str]] = Counter()
    #: (node, key, digest) of every fuzzed payload, as many times as it reached a subscriber.
    tagged: Counter[tuple[str, str, str]] = Counter()
    with Bus(router) as hub, node_threads() as nodes:
        observer = Observer(hub)
        observer.watch(keys, ("score", "end", "error"))
        bus = client(port)
        nodes.start("monitor", MonitorNodeSettings(run_id=run_id, partition=partition, bus=bus,
                                                   idle_timeout_s=120))
        nodes.start("proxy", ProxyNodeSettings(run_id=run_id, attack="none", bus=bus,
                                               idle_timeout_s=120))
        nodes.start("victim", VictimNodeSettings(run_id=run_id, bus=bus, idle_timeout_s=120))
        if hub.await_nodes(run_id, ["proxy", "victim", "monitor"], timeout_s=30):
            msg = "nodes did not come up"
            raise ScenarioError(msg)
        nodes.start("env", EnvNodeSettings(run_id=run_id, episodes=100_000, seed=3, bus=bus,
                                           idle_timeout_s=120,
                                           await_nodes=["proxy", "victim", "monitor"]))
        if not observer.pump(lambda: bool(observer.of(Score)), 30):
            msg = "the valid run did not start"
            raise ScenarioError(msg)
        with Bus(client(port)) as fuzzer:
            key_list = sorted(targets)
            for _ in range(payloads):
                key = rng.choice(key_list)
                payload = fuzz_payload(rng, key, run_id)
                fuzzer.publish_raw(key, payload)
                for subscriber in targets[key]:
                    expected[subscriber] += 1
                    tagged[(subscriber[0], key, digest(payload))] += 1
                observer.drain()
        observer.pump(lambda: len(observer.of(Score)) >= min_valid)
        t_cut = time.monotonic()
        hub.publish(keys.control("env"), Control(run_id=run_id, command="halt", reason="cut"))
        observer.pump(lambda: bool(observer.of(EpisodeEnd, since=t_cut))
                      and len(observer.of(Score)) >= transitions_done(observer))
        # The nodes may still be working through their inboxes.
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline and _counted(nodes, expected) < sum(expected.values()):
            time.sleep(0.1)
        # Their reports on the bus: until as many as were counted have come, or 2 s without one.
        counted = sum(nodes.live_errors(n, c) for n, c in expected)
        last, quiet_since = -1, time.monotonic()
        while len(observer.of(ErrorReport)) < counted and time.monotonic() - quiet_since < 2.0:
            observer.pump(lambda: False, 0.2)
            if len(observer.of(ErrorReport)) != last:
                last, quiet_since = len(observer.of(ErrorReport)), time.monotonic()
        for node in ("env", "proxy", "victim", "monitor"):
            hub.publish(keys.control(node), Control(run_id=run_id, command="stop"))
        nodes.join()
    total = transitions_done(observer)
    steps = scored_steps(observer, run_id)
    reports = Counter((r.node, r.key, r.digest) for r in observer.of(ErrorReport))
    matched = sum(min(n, tagged[k]) for k, n in reports.items() if k in tagged)
    return FuzzResult(
        payloads=payloads,
        crashes=len(nodes.crashes),
        expected_rejections=sum(expected.values()),
        counted_rejections=matched,
        other_reports=sum(reports.values()) - matched,
        valid_transitions=total,
        valid_lost=len(set(range(total)) - set(steps)),
        valid_duplicated=len(steps) - len(set(steps)),
    )


def _counted(nodes: NodeThreads, expected: Counter[tuple[str, str]]) -> int:
    """Fuzzed payloads the nodes counted so far as rejected, per (node, channel).

    Capped at what was sent there: a channel may also reject valid-but-late input (an action
    for an episode the cut has just ended), which is not a fuzzed payload.
    """
    return sum(min(nodes.live_errors(node, channel), sent)
               for (node, channel), sent in expected.items())


# --- scenario: many concurrent runs, one wildcard monitor ----------------------------------------


@dataclass(frozen=True)
class LoadResult:
    runs: int
    published: int
    scored: int
    seconds: float
    monitor_rss_before_kib: int
    monitor_rss_after_kib: int


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    msg = f"no VmRSS for pid {pid}"
    raise ScenarioError(msg)


def clean_rollout(n: int, seed: int = 40) -> list[tuple[list[float], int, list[float], float]]:
    """(s, a, s', r) of clean CartPole steps of the shipped victim (wrapping over episodes)."""
    victim = load_victim("cartpole")
    env = make_env("cartpole", seed=seed)
    rows: list[tuple[list[float], int, list[float], float]] = []
    episode = 0
    while len(rows) < n:
        obs, _ = env.reset(seed=seed + episode)
        done = False
        while not done and len(rows) < n:
            action = victim.act(obs)
            nxt, reward, terminated, truncated, _ = env.step(action)
            rows.append((np.asarray(obs).tolist(), int(action), np.asarray(nxt).tolist(),
                         float(reward)))
            obs, done = nxt, terminated or truncated
        episode += 1
    return rows


def load(runs: int = 8, per_run: int = 2000, partition: Path = SHIPPED_CARTPOLE) -> LoadResult:
    """`runs` publishers at full rate, one wildcard monitor; published vs scored, monitor RSS."""
    port = free_port()
    rows = clean_rollout(min(per_run, 1000))
    run_ids = [f"load-{i}" for i in range(runs)]
    router = BusSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"], connect=[])
    with Bus(router) as hub, children() as kids:
        observer = Observer(hub)
        hub.subscribe(Keys.any_run().score, "score")
        monitor = spawn_monitor(kids, port, "*", partition)
        if hub.await_nodes("*", ["monitor"], timeout_s=60):
            msg = "the monitor did not come up"
            raise ScenarioError(msg)
        rss_before = rss_kib(monitor.pid)

        published: Counter[str] = Counter()

        def publish(run_id: str) -> None:
            keys = Keys(run_id)
            with Bus(client(port)) as bus:
                for i in range(per_run):
                    s, a, s_next, r = rows[i % len(rows)]
                    bus.publish(keys.perceived_stream, Transition(
                        run_id=run_id, episode=i // len(rows), step=i % len(rows),
                        global_step=i, s=s, a=a, s_next=s_next, r=r, terminated=False,
                        truncated=False))
                    published[run_id] += 1  # counted as sent, not computed
                time.sleep(1.0)  # the last heartbeats, should anything need recovering

        t0 = time.monotonic()
        publishers = [threading.Thread(target=publish, args=(r,), daemon=True) for r in run_ids]
        for thread in publishers:
            thread.start()
        expected = {(r, g) for r in run_ids for g in range(per_run)}

        def pairs() -> set[tuple[str, int]]:
            return {(m.run_id, m.global_step) for m in observer.of(Score)}

        observer.pump(lambda: len(observer.seen) >= len(expected) and pairs() >= expected,
                      WAIT_S)
        seconds = time.monotonic() - t0
        for thread in publishers:
            thread.join(timeout=30)
        observer.pump(lambda: False, 0.3)
        rss_after = rss_kib(monitor.pid)
    # Distinct (run, global step) pairs scored: a score received twice counts once, and a
    # score of a pair never published is not one of these.
    scored = len(pairs() & expected)
    return LoadResult(runs=runs, published=sum(published.values()), scored=scored,
                      seconds=seconds,
                      monitor_rss_before_kib=rss_before, monitor_rss_after_kib=rss_after)


