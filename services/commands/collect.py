"""`rlguard collect`: Algorithm 1's clean transitions of a victim, written as a batch file."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from protocol.errors import RlguardError
from simulators.domains import DOMAINS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "collect",
        help="record clean transitions of a victim (Algorithm 1) to an .npz batch",
        description="Run the victim's greedy policy for H attack-free episodes and save every"
        " transition <s, a, s', r> (label 0) as a transition-batch .npz.",
    )
    parser.add_argument("--env", required=True, choices=sorted(DOMAINS), help="domain name")
    parser.add_argument(
        "--episodes", type=int, default=200, help="H, episodes (default: the paper's 200)"
    )
    parser.add_argument("--seed", type=int, default=0, help="env seed (default 0)")
    parser.add_argument(
        "--checkpoint", type=Path, default=None, help="victim checkpoint (default: shipped)"
    )
    parser.add_argument("--out", type=Path, required=True, help="output .npz path")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from simulators.collect import collect_clean
    from simulators.victims import load_victim

    torch.set_num_threads(1)
    if args.episodes < 1:
        print("collect: --episodes must be >= 1", file=sys.stderr)
        return 2
    try:
        victim = load_victim(args.env, args.checkpoint)
        batch = collect_clean(
            victim, args.env, args.episodes, args.seed, progress=not args.no_progress
        )
        out = batch.save(args.out)
    except (RlguardError, OSError) as exc:
        print(f"collect: {exc}", file=sys.stderr)
        return 2
    print(f"collected {len(batch)} clean transitions in {batch.n_episodes} episodes -> {out}")
    return 0
