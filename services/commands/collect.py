"""`rlguard collect`: Algorithm 1's clean transitions of a victim, written as a batch file.

With several checkpoints or epsilons it records a mixture of behaviours (every checkpoint
under every epsilon, the episodes split evenly): the clean data of a policy-independent
partition. The batch records the identity of every policy that acted.
"""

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
        " transition <s, a, s', r> (label 0) as a transition-batch .npz, with the policy's"
        " identity (its checkpoint's sha256, or --policy-name). Several --checkpoint or"
        " --epsilon values collect a mixture: each checkpoint under each epsilon (1 is random"
        " play), the episodes split evenly.",
    )
    parser.add_argument("--env", required=True, choices=sorted(DOMAINS), help="domain name")
    parser.add_argument(
        "--episodes", type=int, default=200, help="H, episodes in all (default: the paper's 200)"
    )
    parser.add_argument("--seed", type=int, default=0, help="env seed (default 0)")
    parser.add_argument(
        "--checkpoint", type=Path, action="append", default=None,
        help="victim checkpoint (repeatable; default: the shipped one)",
    )
    parser.add_argument(
        "--epsilon", type=float, action="append", default=None,
        help="random-action probability around each checkpoint (repeatable; default 0)",
    )
    parser.add_argument(
        "--hold", type=float, default=1.0,
        help="mean steps a random action is held (default 1: plain epsilon-greedy)",
    )
    parser.add_argument(
        "--policy-name", default=None,
        help="the policy's identity to record instead of its checkpoint hash (one checkpoint)",
    )
    parser.add_argument("--out", type=Path, required=True, help="output .npz path")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from simulators.collect import Behaviour, EpsilonGreedy, collect_mixture
    from simulators.victims import load_victim, policy_identity

    torch.set_num_threads(1)
    checkpoints: list[Path | None] = list(args.checkpoint or [None])
    epsilons: list[float] = list(args.epsilon or [0.0])
    n_parts = len(checkpoints) * len(epsilons)
    if args.episodes < n_parts:
        print(f"collect: --episodes must be >= {n_parts} (one per behaviour)", file=sys.stderr)
        return 2
    if args.policy_name is not None and (len(checkpoints) > 1 or not args.policy_name.strip()):
        print("collect: --policy-name names one policy: give one --checkpoint at most",
              file=sys.stderr)
        return 2
    if any(not 0.0 <= e <= 1.0 for e in epsilons) or args.hold < 1.0:
        print("collect: --epsilon must be in [0, 1] and --hold >= 1", file=sys.stderr)
        return 2
    try:
        behaviours = []
        for path in checkpoints:
            victim = load_victim(args.env, path)
            base = args.policy_name or policy_identity(args.env, path)
            for eps in epsilons:
                part = len(behaviours)
                episodes = args.episodes // n_parts + (part < args.episodes % n_parts)
                policy = victim if eps == 0.0 else EpsilonGreedy(victim, eps, args.seed + part,
                                                                 args.hold)
                hold = f",hold={args.hold:g}" if args.hold != 1.0 else ""
                identity = base if eps == 0.0 else f"{base}@epsilon={eps:g}{hold}"
                behaviours.append(Behaviour(identity, policy, episodes))
        batch = collect_mixture(behaviours, args.env, args.seed, progress=not args.no_progress)
        out = batch.save(args.out)
    except (RlguardError, OSError) as exc:
        print(f"collect: {exc}", file=sys.stderr)
        return 2
    print(f"collected {len(batch)} clean transitions in {batch.n_episodes} episodes of "
          f"{len(behaviours)} behaviour(s) -> {out}")
    for b in behaviours:
        print(f"  {b.episodes:5d} episodes  {b.identity}")
    return 0
