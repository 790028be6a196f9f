"""A monitor pool behind a mesh of routers, under faults: the figures of docs/scale-out.md.

Two routers (a mesh: each `--connect`s to the other), two monitors sharing every run (`--share-
runs`, member ids `a` and `b`, monitor `a` on router 1, `b` on router 2), all child processes;
`runs` guarded agents (`services.client.Guard`, threads of this process, half on each router)
stepping clean CartPole transitions and waiting for each verdict. Then, in turn: kill -9 monitor
`a`, restart it with the same member id, kill -9 router 1, restart it on its port. Observers on
both routers record every score published.

Every figure is counted against what the agents published: a verdict's statistic is compared
with the same detector run offline over that agent's published stream (an unbroken one: the
same rows, the same episodes), bit for bit. Loopback only; every wait bounded; every child
killed by its pid at the end.
"""

from __future__ import annotations

import logging
import os
import queue
import signal
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rlguard.monitor.detector import Detector
from rlguard.monitor.partition import Partition
from rlguard.protocol import Keys, ProtocolError, Score, decode
from rlguard.protocol.pool import owner_of
from rlguard.services.bus import Bus
from rlguard.services.client import Guard
from rlguard.services.demo import free_port
from tests.harness.reliability import (
    SHIPPED_CARTPOLE,
    Children,
    ScenarioError,
    children,
    clean_rollout,
    client,
    wait_for_port,
)

log = logging.getLogger(__name__)
POOL = "bench"
MEMBERS = ("a", "b")
#: A rule with memory (16 steps): a restarted statistic would show.
DETECTOR = "mahalanobis/window-16"
EPISODE_STEPS = 60


@dataclass
class AgentLog:
    """What one guarded agent published and got back."""

    run_id: str
    router: int
    session: str = ""
    #: global step -> (episode, feature row) of every transition published.
    rows: dict[int, tuple[int, list[float]]] = field(default_factory=dict)
    #: global step -> the verdict's statistic.
    verdicts: dict[int, float] = field(default_factory=dict)
    #: global step -> wall time the agent gave up on its verdict.
    abandoned: dict[int, float] = field(default_factory=dict)
    #: Episodes begun while no monitor served the run that ended at their first step for
    #: want of a verdict (an agent looping through them is blind and stuck).
    junk_episodes: int = 0
    #: Episodes cut short by a step given up on (a router outage caught them in flight).
    cut_episodes: int = 0
    guard: Guard | None = None
    error: BaseException | None = None


@dataclass
class PoolFaults:
    """The figures of one run of the scenario (see `pool_faults`)."""

    runs: int
    verdicts: int
    step_ms: float
    kill_suspend_ms: float  # kill -9 of a member -> its runs' agents see the new owner (max)
    kill_lost_verdicts: int  # steps given up on while a member was killed and restarted
    duplicate_scores: int  # (run, session, step) scored more than once, whole scenario
    statistic_mismatch_steps: int  # verdicts whose statistic differs from an unbroken stream
    router_kill_junk_episodes: int  # begun unserved, ended at their first step, unscored
    router_kill_cut_episodes: int  # episodes cut short by a step given up on
    #: Scores stamped after the heal (the router back) for steps their agent gave up on before
    #: it: transitions recovered from a cache and scored as live. Judged (0).
    heal_stale_scored: int
    #: Scores for steps given up on, stamped after the agent gave up but before the heal: the
    #: step in flight at the break, which a member received before the link died (reported).
    break_in_flight_scored: int
    router_outage_ms: float
    moved_runs: int  # runs the killed member owned


class _ScoreWatch:
    """Every score seen through one router: (run, session, global step) -> (count, stamp)."""

    def __init__(self, port: int) -> None:
        self.bus = Bus(client(port))
        self.bus.subscribe(Keys.any_run().score, "score")
        self.seen: Counter[tuple[str, str | None, int]] = Counter()
        self.stamps: dict[tuple[str, str | None, int], float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        while not self._stop.is_set():
            try:
                delivery = self.bus.inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                score = decode(delivery.payload)
            except ProtocolError:
                continue
            if isinstance(score, Score):
                key = (score.run_id, score.session, score.global_step)
                self.seen[key] += 1
                self.stamps.setdefault(key, score.timestamp)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.bus.close()


def _drive(agent: AgentLog, port: int, rows: list[tuple[list[float], int, list[float], float]],
           partition: Partition, stop: threading.Event, step_s: float,
           score_timeout_s: float) -> None:
    """One guarded agent: episodes of EPISODE_STEPS clean steps, each waiting for its verdict."""
    layout = partition.layout
    try:
        with Guard(run_id=agent.run_id, connect=[f"tcp/127.0.0.1:{port}"],
                   score_timeout_s=score_timeout_s, await_monitor_s=60.0) as guard:
            agent.guard, agent.session = guard, guard.session
            k = 97 * int(agent.run_id.rsplit("-", 1)[-1])  # each agent its own rows
            while not stop.is_set():
                episode = guard.start_episode(rows[k % len(rows)][0], "cartpole")
                served = guard.monitor_alive
                for step in range(EPISODE_STEPS):
                    if stop.is_set():
                        break
                    s, a, s_next, r = rows[k % len(rows)]
                    k += 1
                    g = guard.publish(s, a, s_next, r, False, False)
                    agent.rows[g] = (episode, layout.row(s, a, s_next, r).tolist())
                    score = guard.verdict(g)
                    if score is None:
                        agent.abandoned[g] = time.time()
                        agent.junk_episodes += int(step == 0 and not served)
                        agent.cut_episodes += 1
                        break
                    agent.verdicts[g] = float(score.statistic or 0.0)
                    time.sleep(step_s)
    except BaseException as exc:  # counted by the scenario, which then fails
        agent.error = exc


def _mismatches(agent: AgentLog, detector: Detector) -> int:
    """Verdicts whose statistic is not the unbroken stream's (the same rows and episodes)."""
    steps = sorted(agent.rows)
    if not steps:
        return 0
    X = np.asarray([agent.rows[g][1] for g in steps])
    episodes = np.asarray([agent.rows[g][0] for g in steps])
    expected = dict(zip(steps, detector.score_episodes(X, episodes).statistic.tolist(),
                        strict=True))
    return sum(1 for g, stat in agent.verdicts.items() if stat != expected[g])


def _spawn_router(kids: Children, port: int, other: int) -> None:
    kids.spawn("router", "--listen", f"tcp/127.0.0.1:{port}", "--connect",
               f"tcp/127.0.0.1:{other}")
    wait_for_port(port)


def _spawn_member(kids: Children, port: int, member: str, partition_path: Path) -> int:
    proc = kids.spawn("node", "monitor", "--run-id", "*", "--partition", str(partition_path),
                      "--detector", DETECTOR, "--share-runs", "--pool", POOL, "--member-id",
                      member, "--connect", f"tcp/127.0.0.1:{port}", "--idle-timeout", "600")
    return proc.pid


def _await(predicate: object, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():  # type: ignore[operator]
        if time.monotonic() > deadline:
            msg = f"{what} within {timeout_s:g} s"
            raise ScenarioError(msg)
        time.sleep(0.02)


def pool_faults(*, runs: int = 8, step_s: float = 0.01, score_timeout_s: float = 2.0,
                after_fault_s: float = 2.0, faults: tuple[str, ...] = ("monitor", "router"),
                partition_path: Path = SHIPPED_CARTPOLE) -> PoolFaults:
    """Run the scenario (`faults`: "monitor" kills and restarts member `a`, "router" kills and
    restarts router 1); see the module's docstring."""
    partition = Partition.load(partition_path)
    detector = Detector(partition, DETECTOR)
    rows = clean_rollout(2000)
    ports = (free_port(), free_port())
    agents = [AgentLog(f"pool-{i}", i % 2) for i in range(runs)]
    stop = threading.Event()
    watches: list[_ScoreWatch] = []
    threads: list[threading.Thread] = []
    with children() as kids:
        _spawn_router(kids, ports[0], ports[1])
        _spawn_router(kids, ports[1], ports[0])
        pids = {m: _spawn_member(kids, ports[i], m, partition_path)
                for i, m in enumerate(MEMBERS)}
        watches = [_ScoreWatch(p) for p in ports]
        try:
            members_key = Keys.any_run().monitor_member(partition.partition_id, POOL, "*")
            _await(lambda: len(watches[1].bus.tokens(members_key)) == 2, 120,
                   "the two pool members did not come up")
            threads += [threading.Thread(
                target=_drive, args=(a, ports[a.router], rows, partition, stop, step_s,
                                     score_timeout_s), daemon=True) for a in agents]
            for thread in threads:
                thread.start()

            def progressed(n: int, since: dict[str, int]) -> bool:
                if any(a.error is not None for a in agents):
                    raise ScenarioError(f"an agent failed: {[a.error for a in agents]}")
                return all(len(a.verdicts) >= since.get(a.run_id, 0) + n for a in agents)

            _await(lambda: progressed(30, {}), 120, "the agents did not get verdicts")
            t0, n0 = time.monotonic(), sum(len(a.verdicts) for a in agents)
            time.sleep(1.0)
            step_ms = 1000 * (time.monotonic() - t0) * runs / max(
                1, sum(len(a.verdicts) for a in agents) - n0)
            suspend_ms, lost, moved = 0.0, 0, 0
            if "monitor" in faults:
                moved_runs = [a for a in agents if owner_of(a.run_id, MEMBERS) == "a"]
                moved = len(moved_runs)
                given_up = sum(len(a.abandoned) for a in agents)
                t_kill = time.monotonic()
                os.kill(pids["a"], signal.SIGKILL)
                time.sleep(after_fault_s)
                changes = []
                for a in moved_runs:
                    guard = a.guard
                    if guard is None:
                        raise ScenarioError(f"agent {a.run_id} has no guard")
                    seen = [t for t, _, _ in guard.owner_changes if t >= t_kill]
                    if not seen:
                        msg = f"agent {a.run_id} did not see its owner go"
                        raise ScenarioError(msg)
                    changes.append((seen[0] - t_kill) * 1000)
                suspend_ms = max(changes, default=0.0)
                mark = {a.run_id: len(a.verdicts) for a in agents}
                _spawn_member(kids, ports[0], "a", partition_path)
                _await(lambda: len(watches[1].bus.tokens(members_key)) == 2, 120,
                       "member a did not come back")
                _await(lambda: progressed(30, mark), 60, "the agents stalled after a's restart")
                lost = sum(len(a.abandoned) for a in agents) - given_up
            outage_ms = 0.0
            healed_at: float | None = None
            if "router" in faults:
                router_pid = kids.procs[0].pid
                t_kill = time.monotonic()
                os.kill(router_pid, signal.SIGKILL)
                time.sleep(score_timeout_s + 1.0)  # agents on it give their step up
                healed_at = time.time()  # the scores' own (wall-clock) stamps
                _spawn_router(kids, ports[0], ports[1])
                outage_ms = (time.monotonic() - t_kill) * 1000
                mark = {a.run_id: len(a.verdicts) for a in agents}
                _await(lambda: progressed(30, mark), 90, "the agents stalled after the heal")
            time.sleep(0.5)
        finally:
            stop.set()
            for thread in threads:
                thread.join(timeout=score_timeout_s + 5)
            time.sleep(0.3)  # the last scores reach the observers
            for watch in watches:
                watch.close()
    duplicates = max(sum(n - 1 for n in w.seen.values() if n > 1) for w in watches)
    stale = in_flight = 0
    for a in agents:
        for g, when in a.abandoned.items():
            stamp = next((w.stamps[k] for w in watches
                          if (k := (a.run_id, a.session, g)) in w.stamps), None)
            if stamp is None or stamp <= when:
                continue
            if healed_at is not None and stamp <= healed_at and when <= healed_at:
                in_flight += 1  # scored at the break, before anything could be recovered
            else:
                stale += 1
    return PoolFaults(
        runs=runs,
        verdicts=sum(len(a.verdicts) for a in agents),
        step_ms=step_ms,
        kill_suspend_ms=suspend_ms,
        kill_lost_verdicts=lost,
        duplicate_scores=duplicates,
        statistic_mismatch_steps=sum(_mismatches(a, detector) for a in agents),
        router_kill_junk_episodes=sum(a.junk_episodes for a in agents),
        router_kill_cut_episodes=sum(a.cut_episodes for a in agents),
        heal_stale_scored=stale,
        break_in_flight_scored=in_flight,
        router_outage_ms=outage_ms,
        moved_runs=moved,
    )


def main(argv: list[str] | None = None) -> int:
    """`python -m tests.harness.pool_faults [--faults monitor,router]`: the figures, as JSON."""
    import argparse
    import json
    from dataclasses import asdict

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faults", default="monitor,router",
                        help="comma-separated: monitor, router (default: both)")
    parser.add_argument("--runs", type=int, default=8)
    args = parser.parse_args(argv)
    faults = tuple(f for f in args.faults.split(",") if f)
    unknown = set(faults) - {"monitor", "router"}
    if unknown:
        parser.error(f"unknown faults {sorted(unknown)}: use monitor, router")
    logging.basicConfig(level=logging.ERROR)
    print(json.dumps(asdict(pool_faults(runs=args.runs, faults=faults)), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
