"""`rlguard train`: train a domain's victim, save its checkpoint, print a clean evaluation."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rlguard.protocol.errors import RlguardError
from rlguard.simulators.domains import DOMAINS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train",
        help="train a victim (Dyna-Q on grid, DQN otherwise) and save its checkpoint",
        description="Train a domain's victim with its tuned defaults, save the checkpoint, and"
        " print a 100-episode clean evaluation. Exit code 1 when the domain's bar is missed.",
    )
    parser.add_argument("--env", required=True, choices=sorted(DOMAINS), help="domain name")
    parser.add_argument(
        "--episodes", type=int, default=None, help="episode budget (default: the paper's 1000)"
    )
    parser.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="checkpoint path (default: the shipped one in simulators/checkpoints/)",
    )
    parser.add_argument(
        "--hidden-sizes", type=_sizes, default=None,
        help="DQN hidden layer sizes, e.g. 64,64 (default: the domain's, Table 1)",
    )
    parser.add_argument(
        "--planning-steps", type=int, default=None,
        help="Dyna-Q planning updates per step (grid; 0 is plain Q-learning; default 20)",
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.set_defaults(func=run)


def _sizes(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(v) for v in text.split(","))
    except ValueError as exc:
        msg = f"expected comma-separated integers, got {text!r}"
        raise argparse.ArgumentTypeError(msg) from exc
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"hidden sizes must be >= 1, got {text!r}")
    return sizes


def run(args: argparse.Namespace) -> int:
    # torch loads here, not when the CLI assembles its sub-commands
    from rlguard.simulators.evaluation import DEFAULT_EVAL_SEED, evaluate_victim
    from rlguard.simulators.training import train_victim
    from rlguard.simulators.victims import default_checkpoint_path

    if args.planning_steps is not None and args.planning_steps < 0:
        print("train: --planning-steps must be >= 0", file=sys.stderr)
        return 2
    if args.episodes is not None and args.episodes < 1:
        print("train: --episodes must be >= 1", file=sys.stderr)
        return 2
    try:
        result = train_victim(
            args.env, seed=args.seed, episodes=args.episodes, progress=not args.no_progress,
            hidden_sizes=args.hidden_sizes, planning_steps=args.planning_steps,
        )
        out = args.out if args.out is not None else default_checkpoint_path(args.env)
        result.victim.save(out)
    except (RlguardError, OSError) as exc:
        print(f"train: {exc}", file=sys.stderr)
        return 2
    print(
        f"trained {args.env} (seed {args.seed}): {result.episodes_run} episodes,"
        f" {result.env_steps} env steps, {result.seconds:.0f} s; saved {out}"
    )
    evaluation = evaluate_victim(result.victim, args.env, 100, DEFAULT_EVAL_SEED)
    print(evaluation.summary())
    return 0 if evaluation.passes_bar else 1
