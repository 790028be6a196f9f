"""`rlguard demo`: the main job, with no arguments: the whole system once, end to end."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from protocol import RlguardError
from services.arguments import detector_help, detector_name
from services.commands.node import settings_error
from services.demo import print_summary, run_demo, write_summary
from services.settings import DemoSettings


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "demo", help="run env, attacker-proxy, victim and monitor on loopback, then summarise"
    )
    parser.add_argument("--domain", default=DemoSettings.model_fields["domain"].default)
    parser.add_argument("--attack", default=DemoSettings.model_fields["attack"].default)
    parser.add_argument("--clean-episodes", type=int, default=5)
    parser.add_argument("--attack-episodes", type=int, default=3)
    parser.add_argument("--detector", type=detector_name, default=None, help=detector_help())
    parser.add_argument("--partition", type=Path, default=None,
                        help="fitted partition (default: the shipped one for the domain)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--run-id", default="demo")
    parser.add_argument("--port", type=int, default=0, help="hub port (default: a free one)")
    parser.add_argument("--timeout", type=float, default=120.0, dest="timeout_s")
    parser.add_argument("--json", type=Path, default=None, dest="json_path",
                        help="write the summary as JSON here")
    parser.add_argument("--plot", type=Path, default=None, dest="plot_path",
                        help="write the run's distance stream as a PNG here")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        settings = DemoSettings(
            domain=args.domain, attack=args.attack, clean_episodes=args.clean_episodes,
            attack_episodes=args.attack_episodes, detector=args.detector, partition=args.partition,
            seed=args.seed, run_id=args.run_id, port=args.port, timeout_s=args.timeout_s,
        )
        summary = run_demo(settings, plot_path=args.plot_path)
    except ValidationError as exc:
        print(f"rlguard demo: {settings_error(exc)}", file=sys.stderr)
        return 2
    except RlguardError as exc:
        print(f"rlguard demo: {exc}", file=sys.stderr)
        return 1
    print_summary(summary)
    if args.json_path is not None:
        write_summary(summary, args.json_path)
        print(f"summary written to {args.json_path}")
    if args.plot_path is not None:
        print(f"distance stream plotted to {args.plot_path}")
    return 0
