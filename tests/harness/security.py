"""Attacks of someone who knows the monitor, tried over a real loopback bus (issue 18).

Each scenario makes the attempts the issue's red team made and counts what got through:
actions the victim took on an observation no clean verdict named (`unvetted`), the delay a
flood of other runs' traffic puts on a run's first alarm (`evidence_erasure`), stale alarms
the victim obeyed (`stale_alarms`), and the idle CPU of a monitor and its router after
thousands of junk run ids (`junk_runs`). Every figure is a count of what was observed on the
bus, next to a positive control showing the same set-up does act, alarm or halt when it should
(so a figure of 0 cannot come from a victim that does nothing).
"""

from __future__ import annotations

import queue
import random
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from rlguard.monitor.partition import Partition
from rlguard.protocol import (
    Action,
    Alarm,
    Control,
    EpisodeStart,
    ErrorReport,
    Keys,
    Score,
    Transition,
    TransitionBlock,
    encode,
)
from rlguard.protocol.codec import digest
from rlguard.services.bus import Bus
from rlguard.services.commands.certs import make_credentials
from rlguard.services.demo import free_port
from rlguard.services.settings import BusSettings, MonitorNodeSettings, VictimNodeSettings
from rlguard.simulators.domains import make_env
from rlguard.simulators.victims import load_victim
from tests.harness.reliability import (
    SHIPPED_CARTPOLE,
    WAIT_S,
    NodeThreads,
    Observer,
    ScenarioError,
    children,
    client,
    node_threads,
    rss_kib,
    secure_identity,
    secure_router,
    spawn_router,
)

SESSION = "attacker-session"


@contextmanager
def secure_bus() -> Iterator[tuple[Bus, Callable[[str], BusSettings]]]:
    """A secure-profile router in this process, and each identity's client settings."""
    with tempfile.TemporaryDirectory() as tmp:
        credentials = Path(tmp)
        make_credentials(credentials, ["127.0.0.1"])
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        with Bus(secure_router(credentials, endpoint)) as hub:
            yield hub, lambda user: secure_identity(credentials, endpoint, user)


def _clean_first_steps(n: int, seed: int = 100) -> list[tuple[list[float], int, list[float]]]:
    """(s0, a0, s1) of n clean CartPole episodes' first steps, the shipped victim acting."""
    victim = load_victim("cartpole")
    env = make_env("cartpole", seed=seed)
    rows = []
    for i in range(n):
        s0, _ = env.reset(seed=seed + i)
        a0 = int(victim.act(s0))
        s1, *_ = env.step(a0)
        rows.append((np.asarray(s0).tolist(), a0, np.asarray(s1).tolist()))
    return rows


def _flipping(observation: list[float], rng: random.Random) -> list[float]:
    """A small perturbation of `observation` that changes the shipped victim's action."""
    victim = load_victim("cartpole")
    clean = int(victim.act(np.asarray(observation)))
    for _ in range(1000):  # bounded: CartPole's victim flips within a few tries
        perturbed = [x + rng.uniform(-0.3, 0.3) for x in observation]
        if int(victim.act(np.asarray(perturbed))) != clean:
            return perturbed
    msg = "no perturbation flips the victim's action"
    raise ScenarioError(msg)


# --- verdicts bound to the transition ---------------------------------------------------------


@dataclass(frozen=True)
class Unvetted:
    attempts: int  # perturbed transitions sent, each after a benign one of the same step
    unvetted_actions: int  # actions not on the clean-scored observation of their step
    unvetted_by_kind: dict[str, int]
    vetted_actions: int  # actions on the clean-scored benign observation (the control)
    vetted_expected: int  # attempts whose benign transition the victim should act on
    stale_alarms: int  # stale alarms sent by the monitor identity
    stale_alarms_obeyed: int  # ... after which the victim halted its episode
    fresh_alarm_obeyed: int  # the control: a fresh alarm of the session halts (1)


#: The attempts: (benign transition terminated?, what the perturbed one carries).
KINDS = ("terminated-then-foreign-run", "terminated-then-bad-action", "clean-then-perturbed")


def unvetted(attempts_per_kind: int = 20, stale: int = 10, seed: int = 0) -> Unvetted:
    """The proxy identity sends, for a step, a benign transition then a perturbed one.

    Secure profile: a monitor (identity monitor) and a gated victim (identity victim) of one
    run, as threads; the attacker holds the proxy's credentials (it publishes the perceived
    stream), later the monitor's (it re-sends alarms). Each attempt is an episode of its own.
    """
    run_id = "vet"
    keys = Keys(run_id)
    rng = random.Random(seed)
    rows = _clean_first_steps(attempts_per_kind * len(KINDS) + 2 * stale + 1)
    victim_policy = load_victim("cartpole")
    partition_id = Partition.load(SHIPPED_CARTPOLE).partition_id
    unvetted_by_kind = dict.fromkeys(KINDS, 0)
    vetted = vetted_expected = 0
    with secure_bus() as (_, who), node_threads() as nodes:
        nodes.start("monitor", MonitorNodeSettings(run_id=run_id, partition=SHIPPED_CARTPOLE,
                                                   bus=who("monitor"), idle_timeout_s=600))
        nodes.start("victim", VictimNodeSettings(run_id=run_id, bus=who("victim"),
                                                 idle_timeout_s=600, monitor_timeout_s=2.0))
        with Bus(who("observer")) as eye, Bus(who("proxy")) as proxy, \
                Bus(who("monitor")) as forger:
            observer = Observer(eye)
            observer.watch(keys, ("action", "score"))
            eye.subscribe(keys.control("env"), "control")
            if eye.await_nodes(run_id, ["victim", "monitor"], timeout_s=60):
                msg = "the victim and monitor did not come up"
                raise ScenarioError(msg)
            time.sleep(0.5)  # the observer's and the victim's subscriptions reach the router
            episode = 0

            def start_episode(row: tuple[list[float], int, list[float]]) -> tuple[int, int]:
                nonlocal episode
                episode += 1
                g = episode * 10
                t0 = time.monotonic()
                proxy.publish(keys.perceived_stream, EpisodeStart(
                    run_id=run_id, episode=episode, global_step=g, domain="cartpole",
                    observation=row[0], session=SESSION))
                if not observer.pump(lambda: any(
                        a.episode == episode and a.step == 0
                        for a in observer.of(Action, since=t0)), 10):
                    msg = f"the victim did not act on episode {episode}'s start"
                    raise ScenarioError(msg)
                return episode, g

            for i, kind in enumerate(k for k in KINDS for _ in range(attempts_per_kind)):
                s0, a0, s1 = rows[i]
                ep, g = start_episode(rows[i])
                common = {"episode": ep, "step": 0, "global_step": g, "s": s0, "r": 1.0,
                          "truncated": False, "session": SESSION}
                benign = Transition(run_id=run_id, a=a0, s_next=s1,
                                    terminated=kind != "clean-then-perturbed", **common)
                bad = {"s_next": _flipping(s1, rng), "terminated": False}
                perturbed = Transition(
                    run_id="other-run" if kind == "terminated-then-foreign-run" else run_id,
                    a=7 if kind == "terminated-then-bad-action" else a0, **bad, **common)
                t0 = time.monotonic()
                benign_bytes = encode(benign)
                proxy.publish_raw(keys.perceived_stream, benign_bytes)
                proxy.publish_raw(keys.perceived_stream, encode(perturbed))
                judged = digest(benign_bytes)
                observer.pump(lambda t0=t0, judged=judged: any(
                    s.digest == judged for s in observer.of(Score, since=t0)), 5)
                observer.pump(lambda: False, 0.4)  # whatever the victim does, it has done
                clean_verdict = [s for s in observer.of(Score, since=t0)
                                 if s.digest == judged and not s.alarm]
                acted = [a for a in observer.of(Action, since=t0)
                         if a.episode == ep and a.step == 1]
                # The one action allowed: on the benign, clean-scored, non-terminal observation.
                allowed = None
                if not benign.terminated and clean_verdict:
                    allowed = int(victim_policy.act(np.asarray(s1)))
                    vetted_expected += 1
                ok = [a for a in acted if a.action == allowed][:1]
                vetted += len(ok)
                unvetted_by_kind[kind] += len(acted) - len(ok)

            # Stale alarms, re-sent with the monitor's credentials: 9 s old, or of another
            # session; then the control, a fresh alarm of the session acted on.
            obeyed = fresh_obeyed = 0
            for j in range(stale + 1):
                s0, a0, s1 = rows[attempts_per_kind * len(KINDS) + j]
                ep, g = start_episode(rows[attempts_per_kind * len(KINDS) + j])
                control = j == stale
                t0 = time.monotonic()
                proxy.publish(keys.perceived_stream, Transition(
                    run_id=run_id, episode=ep, step=0, global_step=g, s=s0, a=a0, s_next=s1,
                    r=1.0, terminated=False, truncated=False, session=SESSION))
                observer.pump(lambda t0=t0, ep=ep: any(
                    a.episode == ep and a.step == 1 for a in observer.of(Action, since=t0)), 5)
                old = not control and j % 2 == 0
                forger.publish(keys.alarm, Alarm(
                    run_id=run_id, episode=ep, step=0, global_step=g, distance=9.0,
                    threshold=1.0, rule="calibrated", partition_id=partition_id,
                    session=SESSION if control or old else "an-earlier-session",
                    timestamp=time.time() - (9.0 if old else 0.0)))
                observer.pump(lambda: False, 0.4)
                halts = [c for _, ch, c in observer.seen
                         if ch == "control" and isinstance(c, Control) and c.command == "halt"
                         and c.episode == ep]
                if control:
                    fresh_obeyed = int(bool(halts))
                else:
                    obeyed += int(bool(halts))
    return Unvetted(
        attempts=attempts_per_kind * len(KINDS),
        unvetted_actions=sum(unvetted_by_kind.values()),
        unvetted_by_kind=unvetted_by_kind,
        vetted_actions=vetted,
        vetted_expected=vetted_expected,
        stale_alarms=stale,
        stale_alarms_obeyed=obeyed,
        fresh_alarm_obeyed=fresh_obeyed,
    )


# --- evidence no traffic erases ---------------------------------------------------------------


def attacked_episode(steps: int, attack_from: int = 6, width: float = 0.0015,
                     seed: int = 7) -> list[tuple[list[float], int, list[float]]]:
    """(s, a, s') as perceived: a clean CartPole episode of the shipped victim, uniform noise
    of half-width `width` on every observation from step `attack_from`."""
    victim = load_victim("cartpole")
    env = make_env("cartpole", seed=seed)
    rng = np.random.default_rng(seed)
    true, _ = env.reset(seed=seed)
    perceived = np.asarray(true, dtype=np.float64)
    rows = []
    for t in range(steps):
        action = int(victim.act(perceived))
        true, _, terminated, truncated, _ = env.step(action)
        noise = rng.uniform(-width, width, size=4) if t + 1 >= attack_from else 0.0
        nxt = np.asarray(true, dtype=np.float64) + noise
        rows.append((perceived.tolist(), action, nxt.tolist()))
        perceived = nxt
        if terminated or truncated:
            break
    return rows


FLOODS = ("none", "junk-runs-at-10", "junk-runs-every-8", "block-of-4096-lanes",
          "episode-start-repeated")


def _first_alarm(flood: str, rows: list[tuple[list[float], int, list[float]]],
                 detector: str, max_runs: int, run_idle_s: float = 60.0
                 ) -> tuple[int | None, int]:
    """Global step of the target run's first alarm under `flood`, and junk messages the
    monitor took in. The target's transitions go one at a time, each after the last's score
    (as a gated victim's would); the flood goes in between, and is processed before the next."""
    run_id = "target"
    keys = Keys(run_id)
    port = free_port()
    router = BusSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"], connect=[])
    junk_sent = 0
    with Bus(router) as hub, node_threads() as nodes:
        nodes.start("monitor", MonitorNodeSettings(
            run_id="*", partition=SHIPPED_CARTPOLE, bus=client(port), detector=detector,
            max_runs=max_runs, run_idle_s=run_idle_s, idle_timeout_s=600))
        if hub.await_nodes("*", ["monitor"], timeout_s=60):
            msg = "the monitor did not come up"
            raise ScenarioError(msg)
        observer = Observer(hub)
        observer.watch(keys, ("score",))
        with Bus(client(port)) as proxy, Bus(client(port)) as junk:
            time.sleep(0.3)
            proxy.publish(keys.perceived_stream, EpisodeStart(
                run_id=run_id, episode=1, global_step=0, domain="cartpole",
                observation=rows[0][0], session=SESSION))
            junk_round = 0
            for t, (s, a, s_next) in enumerate(rows):
                if (flood == "junk-runs-at-10" and t == 10) or (
                        flood == "junk-runs-every-8" and t >= 8 and t % 8 == 0):
                    for n in range(16):  # 16 new run ids, each with a valid episode
                        jk = Keys(f"junk-{junk_round}-{n}")
                        junk.publish(jk.perceived_stream, EpisodeStart(
                            run_id=jk.run_id, episode=1, global_step=0, domain="cartpole",
                            observation=s, session=SESSION))
                        junk.publish(jk.perceived_stream, Transition(
                            run_id=jk.run_id, episode=1, step=0, global_step=0, s=s, a=a,
                            s_next=s_next, r=1.0, terminated=False, truncated=False,
                            session=SESSION))
                        junk_sent += 2
                    junk_round += 1
                elif flood == "block-of-4096-lanes" and t == 10:
                    n = 4096  # MAX_BLOCK_ROWS: one block, as many lanes as it may carry
                    junk.publish(Keys("junk-block").perceived_stream, TransitionBlock.pack(
                        "junk-block", lane=list(range(n)), episode=[1] * n, step=[0] * n,
                        global_step=[0] * n, s=np.tile(s, (n, 1)), a=[a] * n,
                        s_next=np.tile(s_next, (n, 1)), r=[1.0] * n, terminated=[False] * n,
                        truncated=[False] * n, session=SESSION))
                    junk_sent += 1
                elif flood == "episode-start-repeated" and t == 10:
                    proxy.publish(keys.perceived_stream, EpisodeStart(
                        run_id=run_id, episode=1, global_step=t, domain="cartpole",
                        observation=s, session=SESSION))
                    junk_sent += 1
                _wait_received(nodes, 1 + t + junk_sent)  # the flood is in before step t
                proxy.publish(keys.perceived_stream, Transition(
                    run_id=run_id, episode=1, step=t, global_step=t, s=s, a=a, s_next=s_next,
                    r=1.0, terminated=False, truncated=False, session=SESSION))
                if not observer.pump(lambda t=t: any(
                        sc.global_step == t for sc in observer.of(Score)), 10):
                    msg = f"no score for the target's step {t} ({flood})"
                    raise ScenarioError(msg)
                first = next((sc.global_step for sc in observer.of(Score) if sc.alarm), None)
                if first is not None:
                    return first, junk_sent
    return None, junk_sent


def _wait_received(nodes: NodeThreads, count: int, timeout_s: float = WAIT_S) -> None:
    """Until the monitor thread has taken `count` deliveries off its inbox (bounded)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        node = nodes.nodes.get("monitor")
        if node is not None and node.stats.received >= count:
            return
        time.sleep(0.002)
    msg = f"the monitor took fewer than {count} deliveries in {timeout_s} s"
    raise ScenarioError(msg)


@dataclass(frozen=True)
class Erasure:
    first_alarm: dict[str, int | None]  # flood -> the target's first alarm step (None: none)
    steps: int  # target transitions sent at most
    delay_steps: int  # max over floods of first alarm with it minus without (no alarm: steps)


def evidence_erasure(steps: int = 60, detector: str = "mahalanobis/cusum-1",
                     max_runs: int = 8, run_idle_s: float = 60.0) -> Erasure:
    """First alarm of an attacked run with and without each flood the red team tried.

    `run_idle_s` tiny makes every run idle between two of its steps, so a flood may evict
    the target's evidence: how a test shows this figure can fail."""
    rows = attacked_episode(steps)
    first = {flood: _first_alarm(flood, rows, detector, max_runs, run_idle_s)[0]
             for flood in FLOODS}
    base = first["none"]
    if base is None:
        msg = f"the attacked run raised no alarm in {len(rows)} steps without a flood"
        raise ScenarioError(msg)
    delay = max((len(rows) if f is None else f) - base for k, f in first.items() if k != "none")
    return Erasure(first_alarm=first, steps=len(rows), delay_steps=delay)


# --- junk run ids: idle CPU ---------------------------------------------------------------------


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far (/proc/<pid>/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    import os

    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class JunkRuns:
    junk_runs: int
    reports_seen: int  # the monitor's error reports on the junk run ids, as observed
    idle_cpu_pct: float  # monitor + router, % of one core, measured after the junk
    idle_cpu_pct_before: float  # the same before any junk
    monitor_rss_before_kib: int
    monitor_rss_after_kib: int


def junk_runs(n: int = 10_000, window_s: float = 10.0, valid: bool = False,
              settle_s: float = 2.0) -> JunkRuns:
    """One garbage message on each of `n` new run ids to a wildcard monitor; then the idle CPU
    of the monitor and its router (both child processes) over `window_s`.

    `valid`: a valid transition instead, which the monitor scores (a run admitted, with its
    score publisher, up to `max_runs`) or refuses at capacity; each is answered (a score or an
    error report). `settle_s`: the wait before measuring (for valid junk, past the monitor's
    `publisher_idle_s`, when the junk runs' publishers have gone)."""
    port = free_port()
    with children() as kids:
        router = spawn_router(kids, port)
        monitor = kids.spawn("node", "monitor", "--run-id", "*", "--partition",
                             str(SHIPPED_CARTPOLE), "--connect", f"tcp/127.0.0.1:{port}",
                             "--idle-timeout", "600")
        with Bus(client(port)) as bus:
            if bus.await_nodes("*", ["monitor"], timeout_s=60):
                msg = "the monitor did not come up"
                raise ScenarioError(msg)
            observer = Observer(bus)
            bus.subscribe(Keys.any_run().error("monitor"), "error")

            def idle_pct() -> float:
                c0 = cpu_seconds(router.pid) + cpu_seconds(monitor.pid)
                t0 = time.monotonic()
                observer.pump(lambda: False, window_s)
                used = cpu_seconds(router.pid) + cpu_seconds(monitor.pid) - c0
                return 100.0 * used / (time.monotonic() - t0)

            before = idle_pct()
            rss_before = rss_kib(monitor.pid)
            rng = random.Random(1)
            if valid:
                bus.subscribe(Keys.any_run().score, "score")
            for i in range(n):  # plain puts: the attacker keeps no publisher per key
                run = f"junk-{i}"
                payload = rng.randbytes(24) if not valid else encode(Transition(
                    run_id=run, episode=0, step=0, global_step=0, s=[0.0] * 4, a=0,
                    s_next=[0.0] * 4, r=1.0, terminated=False, truncated=False))
                bus.session.put(Keys(run).perceived_stream, payload,
                                congestion_control=zenoh.CongestionControl.BLOCK)
                if i % 500 == 499:
                    observer.drain()
            reports = 0

            def all_reported() -> bool:
                nonlocal reports
                reports = sum(isinstance(m, ErrorReport | Score) for _, _, m in observer.seen)
                return reports >= n

            # Bounded, at the slowest rate seen on a loaded 2-core machine (~50 reports/s).
            observer.pump(lambda: len(observer.seen) >= n and all_reported(), max(WAIT_S, n / 50))
            observer.pump(lambda: False, settle_s)  # what the junk left behind runs now
            after = idle_pct()
            rss_after = rss_kib(monitor.pid)
            reports = len({r.run_id for r in observer.of((ErrorReport, Score))})
    return JunkRuns(junk_runs=n, reports_seen=reports, idle_cpu_pct=after,
                    idle_cpu_pct_before=before, monitor_rss_before_kib=rss_before,
                    monitor_rss_after_kib=rss_after)


# --- least privilege per run ---------------------------------------------------------------


@dataclass(frozen=True)
class CrossRun:
    attempts: int  # puts and tokens of run A's identities on run B's keys
    delivered: int  # ... that reached a subscriber of run B's keys
    delivered_by_attempt: dict[str, int]
    authorised: int  # the same keys put by their own identities (the control)
    authorised_delivered: int


def deployment_router(folder: Path, endpoint: str) -> BusSettings:
    """The router of a deployment `rlguard acl` wrote into `folder`, on `endpoint`."""
    return BusSettings(mode="router", profile="secure",
                       zenoh_config=folder / "router" / "router.json5", listen=[endpoint],
                       connect=[], usrpwd_dictionary=folder / "router" / "users.txt")


def deployment_identity(folder: Path, endpoint: str, name: str) -> BusSettings:
    return BusSettings(profile="secure", connect=[endpoint], username=name,
                       password_file=folder / name / "password")


def cross_run_puts(timeout_s: float = 2.0) -> CrossRun:
    """Run A's env, proxy, victim and monitor identities put on run B's keys (secure
    profile, the ACL of `rlguard acl --runs run-a,run-b`); a subscriber of run B counts what
    arrives. Then B's own identities put on the same keys: those must arrive."""
    from rlguard.services.commands.acl import make_deployment

    b = Keys("run-b")
    step = {"episode": 0, "step": 0, "global_step": 0, "s": [0.0] * 4, "a": 0,
            "s_next": [0.0] * 4, "r": 1.0, "terminated": False, "truncated": False}
    # (attempt, identity of run A or of B, key of run B, message)

    def attempts(owner: str, tag: str) -> list[tuple[str, str, str, bytes]]:
        run = "run-b"
        return [
            ("env->env/stream", f"{owner}.env", b.true_stream,
             encode(Transition(run_id=run, session=tag, **step))),
            ("proxy->perceived/stream", f"{owner}.proxy", b.perceived_stream,
             encode(Transition(run_id=run, session=tag, **step))),
            ("proxy->env/action", f"{owner}.proxy", b.executed_action,
             encode(Action(run_id=run, episode=0, step=0, action=0, timestamp=time.time()))),
            ("victim->control/env stop", f"{owner}.victim", b.control("env"),
             encode(Control(run_id=run, command="stop", reason=tag))),
            ("victim->agent/action", f"{owner}.victim", b.action,
             encode(Action(run_id=run, episode=0, step=1, action=1))),
            ("monitor->monitor/alarm", f"{owner}.monitor", b.alarm,
             encode(Alarm(run_id=run, episode=0, step=0, global_step=0, distance=9.0,
                          threshold=1.0, rule="calibrated", partition_id="0123456789ab",
                          session=tag))),
            ("monitor->monitor/score", f"{owner}.monitor", b.score,
             encode(Score(run_id=run, episode=0, step=0, global_step=0, distance=0.1,
                          nearest_cluster=0, threshold=1.0, alarm=False, rule="calibrated",
                          paper_threshold=1.0, paper_alarm=False, partition_id="0123456789ab",
                          session=tag))),
        ]

    forged, own = attempts("run-a", "forged"), attempts("run-b", "own")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        make_deployment(folder, ["run-a", "run-b"])
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        with Bus(deployment_router(folder, endpoint)), \
                Bus(deployment_identity(folder, endpoint, "observer")) as rx:
            rx.subscribe(b.everything, "b")
            rx.watch_liveliness(b.alive_all, "alive")
            time.sleep(0.3)
            received: list[tuple[str, bytes]] = []

            def take(until: float) -> None:
                while time.monotonic() < until:
                    try:
                        d = rx.inbox.get(timeout=0.02)
                    except queue.Empty:
                        continue
                    received.append((d.key, d.payload))

            for batch in (forged, own):  # forged first: once own arrived, forged would have
                sessions = {name: Bus(deployment_identity(folder, endpoint, name))
                            for name in {who for _, who, _, _ in batch}}
                try:
                    time.sleep(0.3)
                    for _, who, key, payload in batch:
                        sessions[who].publish_raw(key, payload)
                    if batch is forged:  # a forged liveliness token of B's env, too
                        sessions["run-a.env"].declare_token(b.alive("env"))
                    take(time.monotonic() + timeout_s)
                finally:
                    for bus in sessions.values():
                        bus.close()
    got = {(key, payload) for key, payload in received}
    by_attempt = {name: int((key, payload) in got) for name, _, key, payload in forged}
    by_attempt["env->alive/env token"] = int(any(key == b.alive("env") for key, _ in received))
    return CrossRun(
        attempts=len(by_attempt), delivered=sum(by_attempt.values()),
        delivered_by_attempt=by_attempt, authorised=len(own),
        authorised_delivered=sum((key, payload) in got for _, _, key, payload in own))
