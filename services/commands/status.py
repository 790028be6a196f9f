"""`rlguard status`: the routers, the monitors (single, and pool members) and who owns which run."""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from typing import Any

from rlguard.protocol import Keys, ProtocolError, RunState, decode
from rlguard.protocol.pool import MonitorToken, owner_of, parse_monitor_token
from rlguard.services.bus import Bus, BusError
from rlguard.services.commands.node import add_bus_arguments, bus_settings


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "status", help="list the routers, the monitors and the runs each owns")
    parser.add_argument("--timeout", type=float, default=2.0,
                        help="seconds to wait for the answers (default: 2)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    add_bus_arguments(parser)
    parser.set_defaults(func=run)


def status(bus: Bus, timeout_s: float) -> dict[str, Any]:
    """What the bus shows now: routers, monitors, runs (with their pool owners)."""
    any_run = Keys.any_run()
    routers = sorted({key.rsplit("/", 1)[-1]
                      for key in bus.tokens(any_run.alive("router", "*"), timeout_s)})
    monitors: list[MonitorToken] = []
    for key in bus.tokens(any_run.alive_monitors, timeout_s):
        try:
            monitors.append(parse_monitor_token(key))
        except ProtocolError:
            continue  # not ours to list
    runs = set()
    for node in ("agent", "victim", "env"):
        runs |= {key.split("/")[1] for key in bus.tokens(any_run.alive(node), timeout_s)}
    # Each pool member answers with the evidence of the runs it owns now.
    owned: dict[str, list[str]] = defaultdict(list)
    for _, payload in bus.query(any_run.run_state, timeout_s):
        try:
            state = decode(payload)
        except ProtocolError:
            continue
        if isinstance(state, RunState):
            owned[f"{state.pool}/{state.member}"].append(state.run_id)
            runs.add(state.run_id)
    pools: dict[str, list[str]] = defaultdict(list)
    for m in monitors:
        if m.pool is not None and m.member is not None:
            pools[m.pool].append(m.member)
    return {
        "routers": routers,
        "monitors": [{"partition_id": m.partition_id, "run": m.key.split("/")[1],
                      "pool": m.pool, "member": m.member,
                      "owns": sorted(owned.get(f"{m.pool}/{m.member}", []))}
                     for m in sorted(monitors, key=lambda t: t.key)],
        "runs": {run: {pool: owner_of(run, members) for pool, members in sorted(pools.items())}
                 for run in sorted(runs)},
    }


def run(args: argparse.Namespace) -> int:
    try:
        with Bus(bus_settings(args)) as bus:
            found = status(bus, args.timeout)
    except BusError as exc:
        print(f"rlguard status: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(found, indent=2))
        return 0
    print(f"routers ({len(found['routers'])}): {' '.join(found['routers']) or '-'}")
    print(f"monitors ({len(found['monitors'])}):")
    for m in found["monitors"]:
        who = (f"pool {m['pool']} member {m['member']}" if m["pool"] is not None
               else f"single, run {m['run']}")
        owns = f"; owns {', '.join(m['owns'])}" if m["owns"] else ""
        print(f"  partition {m['partition_id']}  {who}{owns}")
    print(f"runs ({len(found['runs'])}):")
    for run_id, owners in found["runs"].items():
        shown = ", ".join(f"{pool}/{member}" for pool, member in owners.items())
        print(f"  {run_id}  owner {shown or '(a single monitor, if any)'}")
    return 0
