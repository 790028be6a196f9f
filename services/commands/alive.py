"""`rlguard alive`: are these nodes alive on the bus for this run? (Healthchecks, operators.)"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from rlguard.services.bus import Bus
from rlguard.services.commands.node import add_bus_arguments, bus_settings


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "alive", help="exit 0 if the given nodes' liveliness tokens are on the bus")
    parser.add_argument("--run-id", default="run-0", help="the run, or '*' for every run")
    parser.add_argument("--nodes", required=True,
                        help="comma-separated nodes that must be alive, e.g. monitor,victim")
    parser.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for them")
    add_bus_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    wanted = [n for n in args.nodes.split(",") if n]
    settings = bus_settings(args)
    with Bus(settings) as bus:
        missing = bus.await_nodes(args.run_id, wanted, args.timeout)
    if missing:
        print(f"not alive for run {args.run_id}: {', '.join(sorted(missing))}", file=sys.stderr)
        return 1
    print(f"alive for run {args.run_id}: {', '.join(wanted)}")
    return 0
