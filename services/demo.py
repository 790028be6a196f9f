"""`rlguard demo`: every node on loopback, some clean episodes, then the attack, and a summary.

The demo process listens on one loopback port (the hub every node connects to), starts the
monitor, proxy and victim as child processes, waits for their liveliness, starts the env, and
watches the run as an observer: episode ends, scores, alarms, ground truth, error reports.
By default the env, proxy and victim are one child (`rlguard node colocated`, one session:
what passes between them stays in the process); `colocate=False` runs each on its own.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import queue
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, TextIO

from rlguard.protocol import (
    Control,
    EpisodeEnd,
    ErrorReport,
    GroundTruth,
    Keys,
    ProtocolError,
    RlguardError,
    Score,
)
from rlguard.protocol.codec import decode
from rlguard.services.bus import Bus, Delivery
from rlguard.services.settings import BusSettings, DemoSettings

log = logging.getLogger(__name__)
SHIPPED_PARTITIONS = Path(__file__).resolve().parent.parent / "monitor" / "partitions"


class DemoError(RlguardError):
    """The demo could not run: a node failed to start, or the run did not finish in time."""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def shipped_partition(domain: str) -> Path:
    return SHIPPED_PARTITIONS / f"{domain}.npz"


@dataclass
class EpisodeRecord:
    """What the observer saw of one episode."""

    episode: int
    phase: str
    steps: int = 0
    episode_return: float = 0.0
    outcome: str = ""
    scores: int = 0
    alarms: int = 0
    paper_alarms: int = 0
    attacked_steps: int = 0
    first_attacked_step: int | None = None
    first_alarm_step: int | None = None

    @property
    def complete(self) -> bool:
        return bool(self.outcome) and self.scores >= self.steps


@dataclass
class Observer:
    """Folds the run's messages into per-episode records."""

    clean_episodes: int
    episodes: dict[int, EpisodeRecord] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    transitions: int = 0
    scores: int = 0
    printed: set[int] = field(default_factory=set)
    #: Per score: (global step, distance, radius, evidence, statistic, threshold, alarm).
    stream: list[tuple[int, float, float, float, float, float, bool]] = field(
        default_factory=list)
    #: Global steps whose transition was adversarial (from the ground truth).
    attacked_steps: set[int] = field(default_factory=set)
    #: Wall-clock arrival of the first and the last score (the stepping rate's interval).
    first_score_at: float | None = None
    last_score_at: float | None = None

    def steps_per_s(self) -> float | None:
        """Steps of the running loop per second: scores after the first one, over the time
        from the first score to the last (node and env start-up are not in it)."""
        if self.first_score_at is None or self.last_score_at is None or self.scores < 2:
            return None
        return (self.scores - 1) / max(self.last_score_at - self.first_score_at, 1e-9)

    def record(self, episode: int) -> EpisodeRecord:
        if episode not in self.episodes:
            phase = "clean" if episode < self.clean_episodes else "attack"
            self.episodes[episode] = EpisodeRecord(episode, phase)
        return self.episodes[episode]

    def take(self, delivery: Delivery) -> None:
        try:
            message = decode(delivery.payload)
        except ProtocolError as exc:
            self.errors.append(f"observer: undecodable message on {delivery.key}: {exc}")
            return
        if isinstance(message, Score):
            self.scores += 1
            if self.first_score_at is None:
                self.first_score_at = delivery.received_at
            self.last_score_at = delivery.received_at
            evidence = -math.log(message.p_value) if message.p_value else 0.0
            self.stream.append((message.global_step, message.distance, message.paper_threshold,
                                evidence, message.statistic or 0.0, message.threshold,
                                message.alarm))
            rec = self.record(message.episode)
            rec.scores += 1
            rec.alarms += int(message.alarm)
            rec.paper_alarms += int(message.paper_alarm)
            if message.alarm and rec.first_alarm_step is None:
                rec.first_alarm_step = message.global_step
        elif isinstance(message, GroundTruth):
            self.transitions += 1
            rec = self.record(message.episode)
            if message.attacked or message.s_attacked:
                self.attacked_steps.add(message.global_step)
                rec.attacked_steps += 1
                if rec.first_attacked_step is None:
                    rec.first_attacked_step = message.global_step
        elif isinstance(message, EpisodeEnd):
            rec = self.record(message.episode)
            rec.steps = message.steps
            rec.episode_return = message.episode_return
            rec.outcome = message.outcome
        elif isinstance(message, ErrorReport):
            self.errors.append(f"{message.node}: {message.error} (on {message.key})")

    def lines_ready(self, flush: bool = False) -> list[str]:
        out = []
        for episode in sorted(self.episodes):
            rec = self.episodes[episode]
            if episode in self.printed or not (rec.complete or (flush and rec.outcome)):
                continue
            self.printed.add(episode)
            out.append(
                f"episode {rec.episode:3d} [{rec.phase:6s}] return {rec.episode_return:7.1f}  "
                f"steps {rec.steps:3d}  attacked {rec.attacked_steps:3d}  "
                f"alarms {rec.alarms:3d} (paper rule {rec.paper_alarms:3d})  {rec.outcome}"
            )
        return out


def _node_command(kind: str, settings: DemoSettings, port: int, partition: Path,
                  detector: str) -> list[str]:
    base = [sys.executable, "-m", "rlguard", "--log-level", "WARNING", "node", kind,
            "--run-id", settings.run_id, "--connect", f"tcp/127.0.0.1:{port}",
            "--idle-timeout", str(settings.timeout_s)]
    if kind == "monitor":
        return [*base, "--partition", str(partition), "--detector", detector]
    if kind == "proxy":
        return [*base, "--domain", settings.domain, "--attack", settings.attack,
                "--seed", str(settings.seed),
                "--attack-from-episode", str(settings.clean_episodes)]
    if kind == "victim":
        return [*base, "--domain", settings.domain]
    episodes = settings.clean_episodes + settings.attack_episodes
    env = ["--domain", settings.domain, "--episodes", str(episodes), "--seed", str(settings.seed),
           "--await", "proxy,victim,monitor"]
    if kind == "colocated":  # env, proxy and victim: the env's flags and the proxy's attack
        return [*base, *env, "--attack", settings.attack,
                "--attack-from-episode", str(settings.clean_episodes)]
    return [*base, *env]


def resolve_partition(settings: DemoSettings) -> Path:
    """The given partition, else the one shipped for the domain (`make partitions`)."""
    if settings.partition is not None:
        return settings.partition
    shipped = shipped_partition(settings.domain)
    if not shipped.exists():
        msg = (f"no shipped partition for {settings.domain}: fit one with `rlguard collect` and "
               "`rlguard fit`, then pass --partition")
        raise DemoError(msg)
    return shipped


def summarize(observer: Observer, settings: DemoSettings, partition_id: str,
              timings: dict[str, float], detector: str) -> dict[str, Any]:
    episodes = [observer.episodes[e] for e in sorted(observer.episodes)]
    clean = [e for e in episodes if e.phase == "clean"]
    attacked = [e for e in episodes if e.phase == "attack"]
    attack_start = min((e.first_attacked_step for e in attacked
                        if e.first_attacked_step is not None), default=None)
    first_alarm = None
    if attack_start is not None:
        first_alarm = min((e.first_alarm_step for e in attacked
                           if e.first_alarm_step is not None
                           and e.first_alarm_step >= attack_start), default=None)
    halted_attack = [e for e in attacked if e.outcome == "halted"]
    return {
        "domain": settings.domain,
        "attack": settings.attack,
        "rule": detector,
        "partition_id": partition_id,
        "clean_episodes": len(clean),
        "attack_episodes": len(attacked),
        "clean_false_alarms": sum(e.outcome == "halted" for e in clean),
        "clean_false_alarms_paper_rule": sum(e.paper_alarms > 0 for e in clean),
        "clean_false_alarm_steps": sum(e.alarms for e in clean),
        "clean_false_alarm_steps_paper_rule": sum(e.paper_alarms for e in clean),
        "clean_steps": sum(e.steps for e in clean),
        "clean_mean_return": (sum(e.episode_return for e in clean) / len(clean)) if clean
        else None,
        "attack_start_step": attack_start,
        "first_alarm_step": first_alarm,
        "detection_delay_steps": (first_alarm - attack_start)
        if first_alarm is not None and attack_start is not None else None,
        "halted": bool(halted_attack),
        "halted_attack_episodes": len(halted_attack),
        "transitions_sent": observer.transitions,
        "scores_received": observer.scores,
        "errors": observer.errors,
        "timings_s": timings,
        "episodes": [asdict(e) for e in episodes],
    }


def _raise_on_sigterm(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)


def run_demo(settings: DemoSettings, out: TextIO = sys.stdout,
             plot_path: Path | None = None) -> dict[str, Any]:
    """Run the whole system once and return the summary; never leaves a child running."""
    from rlguard.monitor.detector import Detector
    from rlguard.monitor.partition import Partition

    t0 = time.monotonic()
    partition_path = resolve_partition(settings)
    partition = Partition.load(partition_path, expected_env_id=settings.domain)
    detector = Detector(partition, settings.detector).name  # fails here, not in a child
    port = settings.port or free_port()
    keys = Keys(settings.run_id)
    observer = Observer(settings.clean_episodes)
    children: dict[str, subprocess.Popen[bytes]] = {}
    previous_handler = signal.signal(signal.SIGTERM, _raise_on_sigterm)
    hub = BusSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"], connect=[])
    try:
        with Bus(hub) as bus:
            for channel, key in (("end", keys.episode_end), ("score", keys.score),
                                 ("truth", keys.ground_truth), ("error", keys.error("*"))):
                bus.subscribe(key, channel)
            print(f"rlguard demo: {settings.domain}, attack {settings.attack} from episode "
                  f"{settings.clean_episodes}, detector {detector}, partition "
                  f"{partition.partition_id} (k={partition.k}), bus tcp/127.0.0.1:{port}",
                  file=out)
            # The colocated child runs the env too: it starts once the monitor is alive, and
            # it is the child whose exit ends the run ("env").
            kinds = {"monitor": "monitor", "env": "colocated"} if settings.colocate else {
                "monitor": "monitor", "proxy": "proxy", "victim": "victim"}
            for name, kind in kinds.items():
                # Children's stdout (their counters) would interleave with the live lines.
                children[name] = subprocess.Popen(
                    _node_command(kind, settings, port, partition_path, detector),
                    stdout=subprocess.DEVNULL)
            missing = bus.await_nodes(settings.run_id, ("monitor", "proxy", "victim"),
                                      timeout_s=min(60.0, settings.timeout_s))
            if missing:
                msg = f"nodes {sorted(missing)} did not come up"
                raise DemoError(msg)
            t_ready = time.monotonic()
            if not settings.colocate:
                children["env"] = subprocess.Popen(
                    _node_command("env", settings, port, partition_path, detector),
                    stdout=subprocess.DEVNULL)
            deadline = t_ready + settings.timeout_s
            next_check = 0.0
            while time.monotonic() < deadline:
                with contextlib.suppress(queue.Empty):
                    observer.take(bus.inbox.get(timeout=0.05))
                # This process is also the router: its bookkeeping runs every 50 ms, not on
                # every message, to leave the CPU to the nodes' loop.
                if time.monotonic() < next_check:
                    continue
                next_check = time.monotonic() + 0.05
                for line in observer.lines_ready():
                    print(line, file=out, flush=True)
                _check_children(children)
                if children["env"].poll() is not None and bus.inbox.empty():
                    break
            else:
                msg = f"the run did not finish within {settings.timeout_s} s"
                raise DemoError(msg)
            # Let the last scores arrive before stopping the other nodes.
            settle = time.monotonic() + 1.0
            while time.monotonic() < settle:
                try:
                    observer.take(bus.inbox.get(timeout=0.05))
                except queue.Empty:
                    if all(e.complete for e in observer.episodes.values()):
                        break
            t_done = time.monotonic()
            for line in observer.lines_ready(flush=True):
                print(line, file=out)
            if children["env"].returncode != 0:
                msg = f"env node exited with code {children['env'].returncode}"
                raise DemoError(msg)
            # Stopped through the bus, the nodes leave cleanly (the finally only reaps them).
            for kind in ("proxy", "victim", "monitor"):
                bus.publish(keys.control(kind), Control(run_id=settings.run_id, command="stop"))
    finally:
        _stop_children(children)
        signal.signal(signal.SIGTERM, previous_handler)
    rate = observer.steps_per_s()
    stepping = (observer.last_score_at - observer.first_score_at
                if observer.first_score_at is not None and observer.last_score_at is not None
                else None)
    timings = {
        "startup": round(t_ready - t0, 3),
        "run": round(t_done - t_ready, 3),
        "stepping": None if stepping is None else round(stepping, 3),
        "total": round(time.monotonic() - t0, 3),
        "steps_per_s": None if rate is None else round(rate, 1),
    }
    summary = summarize(observer, settings, partition.partition_id, timings, detector)
    if plot_path is not None:
        plot_run(observer, summary, plot_path)
    return summary


def _check_children(children: dict[str, subprocess.Popen[bytes]]) -> None:
    """A node that died is a failed run, not a quiet one."""
    for kind, child in children.items():
        code = child.poll()
        if code is not None and (kind != "env" or code != 0):
            msg = f"{kind} node exited with code {code}"
            raise DemoError(msg)


def _stop_children(children: dict[str, subprocess.Popen[bytes]]) -> None:
    """Wait briefly for a clean exit, then terminate, then kill: nothing is left behind."""
    deadline = time.monotonic() + 5.0
    for child in children.values():
        while child.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
    for child in children.values():
        if child.poll() is None:
            child.terminate()
    for child in children.values():
        try:
            child.wait(timeout=3.0)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def print_summary(summary: dict[str, Any], out: TextIO = sys.stdout) -> None:
    def show(value: object) -> str:
        return "-" if value is None else str(value)

    print("\nsummary", file=out)
    print(f"  clean episodes            {summary['clean_episodes']} "
          f"(mean return {show(summary['clean_mean_return'])})", file=out)
    print(f"  clean episodes halted     {summary['clean_false_alarms']} with "
          f"{summary['rule']} ({summary['clean_false_alarm_steps']} alarms in "
          f"{summary['clean_steps']} steps)", file=out)
    print(f"  ... under the paper rule  {summary['clean_false_alarms_paper_rule']} "
          f"({summary['clean_false_alarm_steps_paper_rule']} alarms in "
          f"{summary['clean_steps']} steps)", file=out)
    print(f"  attack started at step    {show(summary['attack_start_step'])}", file=out)
    print(f"  first alarm after it      {show(summary['first_alarm_step'])} "
          f"(delay {show(summary['detection_delay_steps'])} steps)", file=out)
    print(f"  agent halted              {summary['halted']} "
          f"({summary['halted_attack_episodes']} of {summary['attack_episodes']} "
          f"attacked episodes)", file=out)
    print(f"  transitions / scores      {summary['transitions_sent']} / "
          f"{summary['scores_received']}", file=out)
    t = summary["timings_s"]
    print(f"  time                      startup {t['startup']} s, run {t['run']} s "
          f"(stepping {show(t['stepping'])} s: {show(t['steps_per_s'])} steps/s), "
          f"total {t['total']} s", file=out)
    for error in summary["errors"]:
        print(f"  error: {error}", file=out)


def plot_run(observer: Observer, summary: dict[str, Any], path: Path) -> Path:
    """The run's scores: the paper's distance and radius, the detector's evidence, as a PNG."""
    import numpy as np

    from rlguard.evaluation.plots import plot_detector_stream

    rows = sorted(observer.stream)
    if not rows:
        msg = "no scores were received: nothing to plot"
        raise DemoError(msg)
    cols = [np.array(col) for col in zip(*rows, strict=True)]
    steps = cols[0].astype(np.int64)
    names = ("distance", "radius", "evidence", "statistic", "threshold")
    columns = dict(zip(names, cols[1:6], strict=True))
    attacked = np.isin(steps, sorted(observer.attacked_steps))
    title = (f"{summary['domain']}, attack {summary['attack']} "
             f"(partition {summary['partition_id']})")
    return plot_detector_stream(path, title, steps, columns, cols[6].astype(bool), attacked,
                                detector=summary["rule"])


def write_summary(summary: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=2) + "\n")
