"""`rlguard evaluate`: clean evaluation of a victim checkpoint (mean/std return, success)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rlguard.protocol.errors import RlguardError
from rlguard.simulators.domains import DEFAULT_EVAL_SEED, DOMAINS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "evaluate",
        help="evaluate a victim checkpoint on clean episodes",
        description="Run greedy clean episodes with the true reward; print mean/std return and"
        " the domain's success figure. Exit code 1 when the domain's bar is missed.",
    )
    parser.add_argument("--env", required=True, choices=sorted(DOMAINS), help="domain name")
    parser.add_argument(
        "--checkpoint", type=Path, default=None, help="checkpoint (default: the shipped one)"
    )
    parser.add_argument("--episodes", type=int, default=100, help="episodes (default 100)")
    parser.add_argument(
        "--seed", type=int, default=DEFAULT_EVAL_SEED, help=f"seed (default {DEFAULT_EVAL_SEED})"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from rlguard.simulators.evaluation import evaluate_victim
    from rlguard.simulators.victims import load_victim

    torch.set_num_threads(1)
    if args.episodes < 1:
        print("evaluate: --episodes must be >= 1", file=sys.stderr)
        return 2
    try:
        victim = load_victim(args.env, args.checkpoint)
    except RlguardError as exc:
        print(f"evaluate: {exc}", file=sys.stderr)
        return 2
    result = evaluate_victim(victim, args.env, args.episodes, args.seed)
    print(result.summary())
    return 0 if result.passes_bar else 1
