"""`rlguard control`, `rlguard alarms`, `rlguard watch`: operating a run and watching it."""

from __future__ import annotations

import argparse
import json
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from rlguard.protocol import (
    Alarm,
    Control,
    EpisodeEnd,
    EpisodeStart,
    ErrorReport,
    Keys,
    ProtocolError,
    RlguardError,
    Score,
    ScoreBlock,
    Transition,
    TransitionBlock,
    decode,
)
from rlguard.services.bus import Bus
from rlguard.services.commands.node import add_bus_arguments, bus_settings

#: Lanes `rlguard watch` lists on its line for them (a vector env may have many).
_LANES_SHOWN = 8
#: Which node a command goes to unless --node says otherwise.
_TARGETS: dict[str, tuple[str, ...]] = {
    "halt": ("victim",),
    "resume": ("victim",),
    "attack_on": ("proxy",),
    "attack_off": ("proxy",),
    "stop": ("env", "proxy", "victim", "monitor"),
}


def register(subparsers: Any) -> None:
    control = subparsers.add_parser(
        "control", help="send a run's nodes a command (halt, resume, attack on/off, stop)",
        description="Publish a Control message on rlguard/<run>/control/<node>. halt and resume"
        " go to the victim (halt with --episode: that episode; without: the agent, until"
        " resume), attack-on / attack-off to the proxy (from the next episode), stop to every"
        " node. Fails if no such node listens.")
    control.add_argument("run_id", metavar="RUN")
    control.add_argument("command", choices=[c.replace("_", "-") for c in _TARGETS])
    control.add_argument("--episode", type=int, default=None, help="only this episode")
    control.add_argument("--node", choices=["env", "proxy", "victim", "monitor"], default=None,
                         help="send to this node instead")
    control.add_argument("--reason", default="", help="why (logged by the node)")
    control.add_argument("--wait", type=float, default=5.0,
                         help="seconds to wait for the node to listen")
    add_bus_arguments(control)
    control.set_defaults(func=run_control)

    alarms = subparsers.add_parser(
        "alarms", help="print alarms as they happen (the reference alarm subscriber)",
        description="Subscribe to rlguard/<run>/monitor/alarm and print each alarm: a line for"
        " people, or with --json one JSON object a line, for pipelines.")
    alarms.add_argument("--run-id", default="*", help="the run to watch ('*': every run)")
    alarms.add_argument("--json", action="store_true", help="JSON lines")
    alarms.add_argument("--count", type=int, default=None, help="stop after this many alarms")
    alarms.add_argument("--duration", type=float, default=None, help="stop after this long")
    alarms.add_argument(
        "--since", type=float, default=5.0, metavar="SECONDS",
        help="alarms that arrive in the first seconds after subscribing and are stamped more"
        " than this long before the subscriber started are a publisher's cache replaying an"
        " earlier session's: counted on stderr, not printed (default 5: the clock difference"
        " allowed between the monitor and this machine)")
    add_bus_arguments(alarms)
    alarms.set_defaults(func=run_alarms)

    watch = subparsers.add_parser(
        "watch", help="a live terminal view of a run",
        description="Show a run as it goes: the episode and its steps, the last distance"
        " against the threshold, alarms, episode ends, rejected inputs. Redraws in place on a"
        " terminal; prints one status line a second otherwise.")
    watch.add_argument("run_id", metavar="RUN")
    watch.add_argument("--duration", type=float, default=None, help="stop after this long")
    watch.add_argument("--interval", type=float, default=None,
                       help="seconds between views (default: 0.25 on a terminal, else 1)")
    add_bus_arguments(watch)
    watch.set_defaults(func=run_watch)


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def run_control(args: argparse.Namespace) -> int:
    command = args.command.replace("-", "_")
    nodes = (args.node,) if args.node else _TARGETS[command]
    keys = Keys(args.run_id)
    with Bus(bus_settings(args)) as bus:
        sent = []
        for node in nodes:
            key = keys.control(node)  # type: ignore[arg-type]
            if not bus.await_subscribers(key, args.wait):
                if args.node or command != "stop":
                    msg = f"no {node} node of run {args.run_id!r} listens on {key}"
                    raise RlguardError(msg)
                continue  # stop: to every node there is
            # Stamped once the node listens: a node ignores controls older than itself.
            bus.publish(key, Control(run_id=args.run_id, command=command,
                                     episode=args.episode,
                                     reason=args.reason or f"rlguard control {args.command}"))
            sent.append(key)
    if not sent:
        print(f"rlguard control: no node of run {args.run_id!r} listens", file=sys.stderr)
        return 2
    for key in sent:
        print(f"sent {command} to {key}")
    return 0


def alarm_text(alarm: Alarm) -> str:
    value = alarm.distance if alarm.statistic is None else alarm.statistic
    what = "distance" if alarm.statistic is None else "statistic"
    lane = "" if alarm.lane is None else f" lane {alarm.lane}"
    return (f"ALARM run {alarm.run_id}{lane} episode {alarm.episode} step {alarm.step} "
            f"(global {alarm.global_step}): {what} {value:.4g} > threshold "
            f"{alarm.threshold:.4g} [{alarm.rule}, partition {alarm.partition_id}]")


#: A publisher's cache reaches a subscriber within a heartbeat or two of joining (~10 ms
#: measured): alarms after this long are live, whatever their stamp.
_CACHE_BURST_S = 3.0


def run_alarms(args: argparse.Namespace) -> int:
    if not args.since >= 0:
        raise RlguardError(f"--since must be >= 0 seconds, got {args.since}")
    stop = _stop_on_signals()
    seen = rejected = replayed = 0
    # A late subscriber is offered the publishers' caches: alarms raised before it started
    # (by the monitor's clock, with `--since` of slack for clocks that differ) are history.
    oldest = time.time() - args.since
    subscribed = time.monotonic()
    with Bus(bus_settings(args)) as bus:
        bus.subscribe(Keys(args.run_id).alarm, "alarm")
        bus.announce(args.run_id, "alarms")
        deadline = None if args.duration is None else time.monotonic() + args.duration
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline) \
                and (args.count is None or seen < args.count):
            try:
                delivery = bus.inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                message = decode(delivery.payload)
            except ProtocolError as exc:
                rejected += 1
                print(f"rlguard alarms: rejected a message on {delivery.key}: {exc}",
                      file=sys.stderr)
                continue
            if not isinstance(message, Alarm):
                rejected += 1
                continue
            # Only the burst a cache sends on joining: a monitor whose clock is behind loses
            # no live alarm after it.
            if message.timestamp < oldest and time.monotonic() - subscribed < _CACHE_BURST_S:
                replayed += 1
                continue
            seen += 1
            line = (json.dumps(message.model_dump(exclude={"v"})) if args.json
                    else alarm_text(message))
            print(line, flush=True)
    if rejected:
        print(f"rlguard alarms: {rejected} messages rejected", file=sys.stderr)
    if replayed:
        print(f"rlguard alarms: {replayed} alarms raised before this subscriber started were"
              f" not printed (a publisher's cache; --since to see them)", file=sys.stderr)
    return 0


@dataclass
class RunView:
    """What `rlguard watch` knows of a run (of a vector env's run: of each lane too)."""

    run_id: str
    episode: int | None = None
    steps: int = 0
    #: lane -> (episode, steps) of a run sending blocks (a vector env's sub-envs).
    lanes: dict[int, tuple[int, int]] = field(default_factory=dict)
    transitions: int = 0
    scores: int = 0
    last: Score | None = None
    alarms: int = 0
    last_alarm: Alarm | None = None
    ended: list[str] = field(default_factory=list)
    errors: int = 0

    def take(self, message: object) -> None:
        if isinstance(message, EpisodeStart):
            if message.lane is None:
                self.episode, self.steps = message.episode, 0
            else:
                self.lanes[message.lane] = (message.episode, 0)
        elif isinstance(message, Transition):
            self.transitions += 1
            self.episode, self.steps = message.episode, message.step + 1
        elif isinstance(message, TransitionBlock):
            self.transitions += message.rows
            cols = message.columns()
            for lane, episode, step in zip(cols["lane"].tolist(), cols["episode"].tolist(),
                                           cols["step"].tolist(), strict=True):
                self.lanes[lane] = (episode, step + 1)
        elif isinstance(message, Score):
            self.scores += 1
            self.last = message
        elif isinstance(message, ScoreBlock):
            rows = message.scores()
            self.scores += len(rows)
            # The block's alarmed row if any (the one to see), else its last.
            self.last = next((s for s in rows if s.alarm), rows[-1])
        elif isinstance(message, Alarm):
            self.alarms += 1
            self.last_alarm = message
        elif isinstance(message, EpisodeEnd):
            self.ended.append(f"{message.episode}: {message.outcome} after {message.steps}"
                              f" steps, return {message.episode_return:.4g}")
        elif isinstance(message, ErrorReport):
            self.errors += 1

    def lines(self) -> list[str]:
        episode = "-" if self.episode is None else str(self.episode)
        where = (f"{len(self.lanes)} lanes" if self.lanes and self.episode is None
                 else f"episode {episode}, step {self.steps}")
        out = [f"run {self.run_id}: {where}, {self.transitions} transitions, "
               f"{self.scores} scores, {self.alarms} alarms, {self.errors} rejected inputs"]
        if self.lanes:
            shown = sorted(self.lanes.items())[:_LANES_SHOWN]
            more = len(self.lanes) - len(shown)
            out.append(f"  {len(self.lanes)} lanes: " + ", ".join(
                f"{lane}: episode {ep} step {st}" for lane, (ep, st) in shown)
                + (f", ... ({more} more)" if more > 0 else ""))
        if self.last is not None:
            s = self.last
            value = s.distance if s.statistic is None else s.statistic
            width = 30
            filled = (max(0, min(width, round(width * value / s.threshold))) if s.threshold > 0
                      else width * int(s.alarm))
            bar = "#" * filled + "." * (width - filled)
            flag = "ALARM" if s.alarm else "ok"
            lane = "" if s.lane is None else f"lane {s.lane} "
            out.append(f"  last score: {lane}step {s.step} {value:.4g} / threshold "
                       f"{s.threshold:.4g} [{bar}] {flag} ({s.rule})")
        if self.last_alarm is not None:
            out.append("  last " + alarm_text(self.last_alarm))
        out.extend(f"  episode {text}" for text in self.ended[-3:])
        return out


def run_watch(args: argparse.Namespace) -> int:
    stop = _stop_on_signals()
    terminal = sys.stdout.isatty()
    interval = args.interval or (0.25 if terminal else 1.0)
    view = RunView(args.run_id)
    keys = Keys(args.run_id)
    with Bus(bus_settings(args)) as bus:
        for key in (keys.perceived_stream, keys.score, keys.alarm, keys.episode_end,
                    keys.error("*")):
            bus.subscribe(key, "watch")
        bus.announce(args.run_id, "watch")
        deadline = None if args.duration is None else time.monotonic() + args.duration
        next_view = time.monotonic() + interval
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            try:
                delivery = bus.inbox.get(timeout=0.05)
                view.take(decode(delivery.payload))
            except queue.Empty:
                pass
            except ProtocolError:
                view.errors += 1
            if time.monotonic() >= next_view:
                _show(view, terminal)
                next_view = time.monotonic() + interval
        _show(view, terminal)
    return 0


def _show(view: RunView, terminal: bool) -> None:
    lines = view.lines()
    if terminal:
        sys.stdout.write("\x1b[H\x1b[J" + "\n".join(lines) + "\n")
    else:
        shown = lines[1:3] if view.lanes else lines[1:2]  # a vector env's lanes, then its score
        sys.stdout.write(lines[0] + "\n" + "".join(line + "\n" for line in shown))
    sys.stdout.flush()
