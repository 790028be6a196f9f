"""`rlguard record`, `replay`, `score`: recorded streams (the router is `rlguard router`)."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from rlguard.protocol import RlguardError, Score
from rlguard.services.arguments import detector_help, detector_name
from rlguard.services.bus import Bus
from rlguard.services.commands.node import add_bus_arguments, bus_settings
from rlguard.services.demo import free_port
from rlguard.services.recording import ReplayStep, load_steps, record, replay, score_line
from rlguard.services.settings import BusSettings, MonitorNodeSettings


def register(subparsers: Any) -> None:
    rec = subparsers.add_parser(
        "record", help="record every bus message of a run to an MCAP file",
        description="Write every message under rlguard/<run>/ (episode starts, true and perceived"
        " transitions, ground truth, scores, alarms, controls, errors) to an MCAP file: one"
        " channel per key and message kind, log time = receive time, publish time = the"
        " message's timestamp. Stops after --duration, or on SIGINT/SIGTERM.")
    rec.add_argument("--run-id", required=True, help="the run to record ('*' for every run)")
    rec.add_argument("--out", type=Path, required=True, help="the .mcap file to write")
    rec.add_argument("--duration", type=float, default=None, help="seconds to record")
    add_bus_arguments(rec)
    rec.set_defaults(func=run_record)

    rep = subparsers.add_parser(
        "replay", help="replay a recorded perceived stream and print its scores as JSON lines",
        description="Publish the perceived stream of an MCAP recording (or an .npz batch) in"
        " order, and print each score the monitor returns as one JSON line (with the step's"
        " ground-truth label). With --partition, runs its own monitor (and, without --connect,"
        " its own loopback router). A summary goes to stderr.")
    _add_source_arguments(rep, partition_help="start a monitor on this partition")
    rep.add_argument("--as-run", default="replay", help="the run id to replay as")
    rep.add_argument("--speed", type=float, default=None,
                     help="1.0 keeps the recorded timing, 2.0 is twice as fast"
                     " (default: as fast as possible)")
    rep.add_argument("--wait", type=float, default=10.0, help="seconds to wait for the monitor")
    rep.add_argument("--json", type=Path, default=None, dest="json_path",
                     help="also write the summary here")
    add_bus_arguments(rep)
    rep.set_defaults(func=run_replay)

    score = subparsers.add_parser(
        "score", help="score a recording offline (no bus), as the live monitor would",
        description="Run the monitor's own scoring over a recording's perceived stream, without"
        " a bus, and write one JSON line per score: the same scores, bit for bit, that a live"
        " monitor with this partition and detector publishes.")
    _add_source_arguments(score, partition_help="the partition to score with (required)")
    score.add_argument("--out", type=Path, required=True, help="the .jsonl file to write")
    score.set_defaults(func=run_score)


def _add_source_arguments(parser: argparse.ArgumentParser, partition_help: str) -> None:
    """The recording, the run in it, and the monitor's partition and detector."""
    parser.add_argument("recording", type=Path, help="an .mcap recording or an .npz batch")
    parser.add_argument("--run-id", default=None, help="the recorded run (if it holds several)")
    parser.add_argument("--partition", type=Path, default=None, help=partition_help)
    parser.add_argument("--detector", type=detector_name, default=None, help=detector_help())


def run_record(args: argparse.Namespace) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    ready = threading.Event()
    threading.Thread(target=lambda: ready.wait() and print(
        f"recording run {args.run_id} to {args.out}", file=sys.stderr, flush=True),
        daemon=True).start()
    report = record(bus_settings(args), args.run_id, args.out, duration_s=args.duration,
                    stop=stop, ready=ready)
    kinds = ", ".join(f"{k}: {n}" for k, n in sorted(report.by_kind.items())) or "nothing"
    print(f"recorded {report.messages} messages ({kinds}; {report.rejected} undecodable)"
          f" -> {report.path}")
    return 0


def _monitor_settings(args: argparse.Namespace, run_id: str,
                      bus: BusSettings) -> MonitorNodeSettings:
    fields: dict[str, Any] = {"run_id": run_id, "partition": args.partition, "bus": bus}
    if args.detector is not None:
        fields["detector"] = args.detector
    return MonitorNodeSettings(**fields)


@contextmanager
def _own_monitor(args: argparse.Namespace) -> Iterator[BusSettings]:
    """The bus a replay publishes on: as given, or a private router with its own monitor."""
    from rlguard.services.runner import run_node

    if args.partition is None:
        yield bus_settings(args)
        return
    router: Bus | None = None
    if args.connect is None and not args.listen:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        router = Bus(BusSettings(mode="router", listen=[endpoint], connect=[]))
        client = BusSettings(connect=[endpoint])
    else:
        client = bus_settings(args)
    stop = threading.Event()
    settings = _monitor_settings(args, args.as_run, client)
    failure: list[BaseException] = []

    def monitor() -> None:
        try:
            run_node(settings, stop)
        except RlguardError as exc:
            failure.append(exc)

    thread = threading.Thread(target=monitor, name="replay-monitor", daemon=True)
    thread.start()
    try:
        yield client
    finally:
        stop.set()
        thread.join(timeout=10)
        if router is not None:
            router.close()
    if failure:
        raise failure[0]


def run_replay(args: argparse.Namespace) -> int:
    def emit(score: Score, step: ReplayStep) -> None:
        print(json.dumps(score_line(score, step)), flush=True)

    _, steps = load_steps(args.recording, args.run_id)
    with _own_monitor(args) as bus:
        report = replay(steps, bus, args.as_run, speed=args.speed, wait_s=args.wait,
                        on_score=emit)
    summary = report.as_dict()
    print(json.dumps(summary), file=sys.stderr)
    if args.json_path is not None:
        args.json_path.write_text(json.dumps(summary, indent=2) + "\n")
    return 0 if report.missing_scores == 0 else 1


def run_score(args: argparse.Namespace) -> int:
    from rlguard.monitor.partition import Partition
    from rlguard.protocol import Keys
    from rlguard.services.offline import score_stream

    if args.partition is None:
        print("rlguard score: --partition is required", file=sys.stderr)
        return 2
    source, steps = load_steps(args.recording, args.run_id)
    partition = Partition.load(args.partition)
    key = Keys(source).perceived_stream
    stream = [(key, s.message, s.payload) for s in steps]
    result = score_stream(stream, partition,
                          _monitor_settings(args, source, BusSettings()))
    truth = {g: row for s in steps for g, row in s.rows().items()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("w") as f:
        for score in result.scores:
            f.write(json.dumps(score_line(score, truth.get(score.global_step))) + "\n")
    print(f"scored {len(result.scores)} transitions of run {source}: {len(result.alarms)}"
          f" alarms, {result.errors} rejected -> {args.out}")
    return 0 if result.errors == 0 else 1
