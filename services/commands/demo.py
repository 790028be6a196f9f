"""`rlguard demo`: the main job, with no arguments: the whole system once, end to end."""

from __future__ import annotations

import argparse
import sys
from argparse import SUPPRESS
from pathlib import Path
from typing import Any

from rlguard.protocol import RlguardError
from rlguard.services.arguments import detector_help, detector_name
from rlguard.services.commands.node import default_help
from rlguard.services.demo import print_summary, run_demo, write_summary
from rlguard.services.settings import DemoSettings, load_settings


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "demo", help="run env, attacker-proxy, victim and monitor on loopback, then summarise"
    )
    d = DemoSettings
    parser.add_argument("--config", type=Path, default=None,
                        help="TOML settings file (top-level keys and a [demo] table)")
    parser.add_argument("--domain", default=SUPPRESS, help=f"domain {default_help(d, 'domain')}")
    parser.add_argument("--attack", default=SUPPRESS, help=f"attack {default_help(d, 'attack')}")
    parser.add_argument("--clean-episodes", type=int, default=SUPPRESS,
                        help=default_help(d, "clean_episodes"))
    parser.add_argument("--attack-episodes", type=int, default=SUPPRESS,
                        help=default_help(d, "attack_episodes"))
    parser.add_argument("--detector", type=detector_name, default=SUPPRESS,
                        help=detector_help())
    parser.add_argument("--partition", type=Path, default=SUPPRESS,
                        help="fitted partition (default: the shipped one for the domain)")
    parser.add_argument("--seed", type=int, default=SUPPRESS, help=default_help(d, "seed"))
    parser.add_argument("--run-id", default=SUPPRESS, help=default_help(d, "run_id"))
    parser.add_argument("--port", type=int, default=SUPPRESS,
                        help="hub port (default: 0, a free one)")
    parser.add_argument("--timeout", type=float, default=SUPPRESS, dest="timeout_s",
                        help=default_help(d, "timeout_s"))
    parser.add_argument("--separate", dest="colocate", action="store_false", default=SUPPRESS,
                        help="run the env, proxy and victim each in its own process (default:"
                        " the three in one, `rlguard node colocated`, and only the monitor's"
                        " hops through the router)")
    parser.add_argument("--json", type=Path, default=None, dest="json_path",
                        help="write the summary as JSON here")
    parser.add_argument("--plot", type=Path, default=None, dest="plot_path",
                        help="write the run's scores (distance, evidence, threshold) as a PNG")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        given = {name: getattr(args, name) for name in DemoSettings.model_fields
                 if hasattr(args, name)}
        settings = load_settings(DemoSettings, args.config, **given)
        summary = run_demo(settings, plot_path=args.plot_path)
    except RlguardError as exc:
        print(f"rlguard demo: {exc}", file=sys.stderr)
        return 1
    print_summary(summary)
    if args.json_path is not None:
        write_summary(summary, args.json_path)
        print(f"summary written to {args.json_path}")
    if args.plot_path is not None:
        print(f"scores plotted to {args.plot_path}")
    return 0
