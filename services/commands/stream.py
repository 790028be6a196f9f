"""`rlguard replay`, `rlguard record`: recorded streams on the bus."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from protocol import RlguardError
from protocol.batch import TransitionBatch
from services.commands.node import add_bus_arguments, bus_settings, settings_error
from services.recording import record, replay


def register(subparsers: Any) -> None:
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
