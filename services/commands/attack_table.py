"""`rlguard attack-table`: the victim's mean return clean vs under each attack, per domain."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

DOMAIN_ORDER = ("grid", "cartpole", "mountaincar", "acrobot")


def register(subparsers: Any) -> None:
    from simulators.attacks.evaluate import TABLE_ATTACKS, TABLE_SEED

    p = subparsers.add_parser(
        "attack-table",
        help="victim's mean return, clean vs attacked, and the fraction of steps attacked",
        description="Run every attack against every shipped victim (in-process, AttackedEnv) and "
        "write a flat JSON list of {domain, attack, episodes, clean_return, attacked_return, "
        "attacked_fraction}. Gradient attacks are skipped on the tabular grid victim.",
    )
    p.add_argument("--json", required=True, type=Path, metavar="OUT", help="output JSON file")
    p.add_argument("--episodes", type=int, default=20, help="episodes per cell (default 20)")
    p.add_argument("--seed", type=int, default=TABLE_SEED, help="env and attack seed")
    p.add_argument("--domains", nargs="+", default=list(DOMAIN_ORDER), choices=DOMAIN_ORDER)
    p.add_argument("--attacks", nargs="+", default=list(TABLE_ATTACKS), choices=TABLE_ATTACKS)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from protocol.errors import RlguardError
    from simulators.attacks.evaluate import attack_table

    torch.set_num_threads(1)
    if args.episodes < 1:
        print("rlguard attack-table: --episodes must be >= 1", file=sys.stderr)
        return 2

    def show(rec: dict[str, Any], clean: Any, attacked: Any) -> None:
        # Episode lengths too: the grid's return (10 or 0) hides delays short of a miss.
        print(
            f"{rec['domain']:12s} {rec['attack']:10s} clean {rec['clean_return']:9.2f}  "
            f"attacked {rec['attacked_return']:9.2f}  fraction {rec['attacked_fraction']:.3f}  "
            f"length {clean.mean_length:6.1f} -> {attacked.mean_length:6.1f}",
            flush=True,
        )

    from simulators.attacks.domain_stats import DOMAIN_STATS
    from simulators.attacks.stats import victim_checksum

    for domain in args.domains:
        # Thresholds, epsilons and MO attackers were measured on one victim checkpoint.
        if DOMAIN_STATS.get(domain, {}).get("victim_sha256") != victim_checksum(domain):
            print(
                f"rlguard attack-table: warning: {domain} victim checkpoint changed since its "
                "attack statistics were measured; rerun `python -m simulators.attacks.stats` "
                "and retrain its MO attackers",
                file=sys.stderr,
            )
    try:
        records = attack_table(args.domains, args.attacks, args.episodes, args.seed, show)
    except RlguardError as exc:
        print(f"rlguard attack-table: {exc}", file=sys.stderr)
        return 2
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(records, indent=1) + "\n")
    print(f"wrote {len(records)} records to {args.json}")
    return 0
