"""`rlguard router`, `rlguard replay`, `rlguard record`: the bus itself and recorded streams."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from protocol import RlguardError
from protocol.batch import TransitionBatch
from services.bus import Bus
from services.commands.node import add_bus_arguments, bus_settings, settings_error
from services.recording import record, replay
from services.settings import DEFAULT_ENDPOINT, BusSettings


def register(subparsers: Any) -> None:
    router = subparsers.add_parser("router", help="run the zenoh router every node connects to")
    router.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help=f"endpoint to listen on (repeatable; default {DEFAULT_ENDPOINT})")
    router.add_argument("--duration", type=float, default=None,
                        help="stop after this many seconds (default: until SIGINT/SIGTERM)")
    router.set_defaults(func=run_router)

    rep = subparsers.add_parser("replay", help="publish a recorded batch as a perceived stream")
    rep.add_argument("batch", type=Path, help="transition batch (.npz)")
    rep.add_argument("--run-id", default="replay")
    rep.add_argument("--rate", type=float, default=None, help="transitions per second")
    rep.add_argument("--wait", type=float, default=10.0, help="seconds to wait for the monitor")
    rep.add_argument("--json", type=Path, default=None, dest="json_path")
    add_bus_arguments(rep)
    rep.set_defaults(func=run_replay)

    rec = subparsers.add_parser("record", help="record a run's perceived stream to a batch")
    rec.add_argument("--run-id", required=True)
    rec.add_argument("--domain", required=True, help="domain name stored in the batch")
    rec.add_argument("--duration", type=float, required=True, help="seconds to record")
    rec.add_argument("--out", type=Path, required=True)
    add_bus_arguments(rec)
    rec.set_defaults(func=run_record)


def run_router(args: argparse.Namespace) -> int:
    try:
        settings = BusSettings(mode="router", listen=args.listen or [DEFAULT_ENDPOINT],
                               connect=[])
    except ValidationError as exc:
        print(f"rlguard router: {settings_error(exc)}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with Bus(settings):
        print(f"rlguard router listening on {', '.join(settings.listen)}", flush=True)
        stop.wait(args.duration)
    return 0


def run_replay(args: argparse.Namespace) -> int:
    try:
        batch = TransitionBatch.load(args.batch)
        report = replay(batch, bus_settings(args), args.run_id, rate_hz=args.rate,
                        wait_s=args.wait)
    except ValidationError as exc:
        print(f"rlguard replay: {settings_error(exc)}", file=sys.stderr)
        return 2
    except RlguardError as exc:
        print(f"rlguard replay: {exc}", file=sys.stderr)
        return 2
    summary = report.as_dict()
    print(json.dumps(summary, indent=2))
    if args.json_path is not None:
        args.json_path.write_text(json.dumps(summary, indent=2) + "\n")
    return 0 if report.missing_scores == 0 else 1


def run_record(args: argparse.Namespace) -> int:
    try:
        batch = record(bus_settings(args), args.run_id, args.domain, duration_s=args.duration)
        batch.save(args.out)
    except ValidationError as exc:
        print(f"rlguard record: {settings_error(exc)}", file=sys.stderr)
        return 2
    except RlguardError as exc:
        print(f"rlguard record: {exc}", file=sys.stderr)
        return 2
    attacked = int((batch.label != 0).sum())
    print(f"recorded {len(batch)} transitions ({batch.n_episodes} episodes, {attacked} attacked)"
          f" -> {args.out}")
    return 0
