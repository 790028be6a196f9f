"""`rlguard transfer`: every domain partition against every victim, shipped and retrained."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

DOMAIN_ORDER = ("grid", "cartpole", "mountaincar", "acrobot")


def register(subparsers: Any) -> None:
    from rlguard.evaluation.transfer import TransferConfig

    defaults = TransferConfig()
    p = subparsers.add_parser(
        "transfer",
        help="false halts and detection of each partition on victims it was not fitted on",
        description="For every (partition, victim) pair of each domain (partitions "
        "monitor/partitions/<domain>.npz and <domain>-any.npz; the shipped victim, those in "
        "simulators/checkpoints/transfer/ and the domain's hand-written controller): clean false "
        "halts per 100 episodes with their Clopper-Pearson 95% interval, attacked-episode "
        "detection and median delay per attack, scored with each partition's deployed "
        "detector. Writes JSON, prints a Markdown table.",
    )
    p.add_argument("--json", type=Path, default=None, metavar="OUT", help="output JSON file")
    p.add_argument("--domains", nargs="+", default=list(DOMAIN_ORDER), choices=DOMAIN_ORDER)
    p.add_argument("--attacks", nargs="+", default=list(defaults.attacks))
    p.add_argument("--clean-episodes", type=int, default=defaults.clean_episodes,
                   help=f"clean test episodes per victim (default {defaults.clean_episodes})")
    p.add_argument("--attack-episodes", type=int, default=defaults.attack_episodes,
                   help=f"episodes per attack and victim (default {defaults.attack_episodes})")
    p.add_argument("--seed", type=int, default=defaults.seed, help="env and attack seed")
    p.add_argument("--partition", type=Path, action="append", default=None,
                   help="score with these partitions instead (one domain only; repeatable)")
    p.add_argument("--victim", type=Path, action="append", default=None,
                   help="evaluate these victim checkpoints instead, e.g. one this repository "
                        "does not contain, or 'heuristic' (the domain's hand-written "
                        "controller); one domain only; repeatable")
    p.set_defaults(func=run)


def _victim(domain: str, path: Path) -> Any:
    from rlguard.evaluation.transfer import VictimRef
    from rlguard.simulators.heuristics import HEURISTIC
    from rlguard.simulators.victims import default_checkpoint_path

    if str(path) == HEURISTIC:
        return VictimRef(HEURISTIC, path)
    shipped = path.resolve() == default_checkpoint_path(domain).resolve()
    return VictimRef("shipped" if shipped else path.stem, path)


def run(args: argparse.Namespace) -> int:
    import torch

    from rlguard.evaluation.transfer import TransferConfig, evaluate_domain, format_table
    from rlguard.protocol.errors import RlguardError

    torch.set_num_threads(1)
    if args.clean_episodes < 1 or args.attack_episodes < 1:
        print("rlguard transfer: episode counts must be >= 1", file=sys.stderr)
        return 2
    if (args.partition or args.victim) and len(args.domains) != 1:
        print("rlguard transfer: --partition and --victim need exactly one --domains",
              file=sys.stderr)
        return 2
    victims = None if args.victim is None else [_victim(args.domains[0], p) for p in args.victim]
    config = TransferConfig(clean_episodes=args.clean_episodes,
                            attack_episodes=args.attack_episodes, attacks=tuple(args.attacks),
                            seed=args.seed)
    records: list[dict[str, Any]] = []
    try:
        for domain in args.domains:
            records += evaluate_domain(
                domain, config, partitions=args.partition, victims=victims,
                progress=lambda m: print(f"rlguard transfer: {m} ...", file=sys.stderr,
                                         flush=True),
            )
    except (RlguardError, OSError) as exc:
        print(f"rlguard transfer: error: {exc}", file=sys.stderr)
        return 2
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(records, indent=1) + "\n")
    print(format_table(records, config.attacks))
    return 0
