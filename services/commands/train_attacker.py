"""`rlguard train-attacker --env NAME --w W`: train the MO attacker against the shipped victim."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

DOMAIN_ORDER = ("grid", "cartpole", "mountaincar", "acrobot")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "train-attacker",
        help="train a multi-objective (MO) attacker, or the detector-aware evasive-learned one",
        description="Double-DQN attacker over {no attack, vector 1..N} against the domain's "
        "shipped victim; writes simulators/checkpoints/attackers/<env>-w<w>.pt unless --out. "
        "With --evasive: the evasive-learned attacker (a menu of budgeted moves kept under "
        "kappa x the threshold of <env>-any.npz's deployed detector), written to "
        "<env>-evasive-learned.pt.",
    )
    p.add_argument("--env", required=True, choices=DOMAIN_ORDER, help="domain")
    p.add_argument("--w", type=float, default=None,
                   help="damage weight in [0, 1] (0.2, 0.7); required unless --evasive")
    p.add_argument("--evasive", action="store_true",
                   help="train evasive-learned (rlguard.simulators.attacks.learned) instead")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None, help="env steps (default per domain)")
    p.add_argument("--out", type=Path, default=None, help="checkpoint path")
    p.add_argument(
        "--damage-unit",
        choices=("flip", "victim"),
        default="flip",
        help="damage divided by the mean loss of a harmful action flip (flip, default) or in "
        "raw victim reward units (victim, the former reward)",
    )
    p.add_argument(
        "--damage",
        choices=("td", "reward"),
        default="td",
        help="per-step damage: the victim's TD shortfall (td) or the zero-sum -r (reward)",
    )
    p.add_argument(
        "--inputs",
        choices=("flips", "state"),
        default="flips",
        help="attacker input beyond the state and t/K: each vector's flip loss (flips, default) "
        "or nothing (state, the paper's attacker)",
    )
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rlguard.protocol.errors import RlguardError
    from rlguard.simulators.attacks.train_mo import train_mo_attacker

    if args.evasive:
        return _train_evasive(args)
    if args.w is None:
        print("rlguard train-attacker: --w is required (or --evasive)", file=sys.stderr)
        return 2
    if not 0.0 <= args.w <= 1.0:
        print("rlguard train-attacker: --w must lie in [0, 1]", file=sys.stderr)
        return 2
    try:
        result = train_mo_attacker(
            args.env,
            args.w,
            seed=args.seed,
            steps=args.steps,
            path=args.out,
            progress=not args.no_progress,
            unit=args.damage_unit,
            inputs=args.inputs,
            damage=args.damage,
        )
    except RlguardError as exc:
        print(f"rlguard train-attacker: {exc}", file=sys.stderr)
        return 2
    ev = result.eval
    print(
        f"wrote {result.path} after {result.steps} steps in {result.seconds:.0f} s; greedy eval: "
        f"victim return {ev.get('victim_return', float('nan')):.1f}, attacked fraction "
        f"{ev.get('attacked_fraction', float('nan')):.3f}"
    )
    return 0


def _train_evasive(args: argparse.Namespace) -> int:
    from rlguard.protocol.errors import RlguardError
    from rlguard.simulators.attacks.learned import train_evasive_attacker

    if args.steps is not None and args.steps < 1:
        print("rlguard train-attacker: --steps must be >= 1", file=sys.stderr)
        return 2
    try:
        result = train_evasive_attacker(args.env, seed=args.seed, steps=args.steps,
                                        path=args.out, progress=not args.no_progress)
    except RlguardError as exc:
        print(f"rlguard train-attacker: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {result.path} after {result.steps} steps ({result.episodes} episodes, "
          f"{result.caught_episodes} ended by the monitor) in {result.seconds:.0f} s")
    return 0
