"""`rlguard pool`: a partition's clean halts and detection beside the agent pools."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    from rlguard.evaluation.pool_config import PoolConfig
    from rlguard.simulators.pool import POOL_DIR, POOLS

    defaults = PoolConfig()
    p = subparsers.add_parser(
        "pool",
        help="clean halts and detection of a partition beside agents nobody designed it on",
        description="Every agent of the validation, test and unseen pools (simulators/"
        "checkpoints/pool/manifest.json, make agent-pool) of the partition's domain plays fresh "
        "clean episodes and episodes under each attack, scored offline by the partition's deployed "
        "detector. Per agent and per pool, the pools always apart: clean episodes halted with "
        "a Clopper-Pearson 95% interval, attacked episodes stopped and the median delay.",
    )
    p.add_argument("--partition", type=Path, action="append", required=True,
                   help="partition file (repeatable; any domains)")
    p.add_argument("--pools", nargs="+", default=list(defaults.pools), choices=POOLS)
    p.add_argument("--agent", action="append", default=None,
                   help="only this pool agent (repeatable; default every agent of the pools)")
    p.add_argument("--attacks", nargs="+", default=list(defaults.attacks))
    p.add_argument("--clean-episodes", type=int, default=defaults.clean_episodes,
                   help=f"clean episodes per agent (default {defaults.clean_episodes})")
    p.add_argument("--attack-episodes", type=int, default=defaults.attack_episodes,
                   help=f"episodes per attack and agent (default {defaults.attack_episodes})")
    p.add_argument("--seed", type=int, default=defaults.seed,
                   help=f"env, attack and agent-noise seed (default {defaults.seed}, used by "
                        "no fit)")
    p.add_argument("--pool-dir", type=Path, default=POOL_DIR, help=argparse.SUPPRESS)
    p.add_argument("--json", type=Path, default=None, metavar="OUT", help="output JSON file")
    p.add_argument("--png", type=Path, default=None, metavar="OUT",
                   help="bar chart of clean halts per agent, one panel per partition and pool")
    p.set_defaults(func=run)


def _check(args: argparse.Namespace) -> str | None:
    from rlguard.simulators.attacks.factory import ATTACK_NAMES

    if args.clean_episodes < 1 or args.attack_episodes < 1:
        return "episode counts must be >= 1"
    unknown = [a for a in args.attacks if a not in ATTACK_NAMES or a == "none"]
    if unknown:
        return f"unknown attack {', '.join(unknown)}; known: {', '.join(ATTACK_NAMES[1:])}"
    missing = [str(p) for p in args.partition if not p.is_file()]
    if missing:
        return f"no such partition file {', '.join(missing)}"
    return None


def run(args: argparse.Namespace) -> int:
    import torch

    from rlguard.evaluation.pool_transfer import (
        PoolConfig,
        evaluate_pools,
        format_pool_tables,
        plot_pools,
        pool_records,
    )
    from rlguard.protocol.errors import RlguardError

    torch.set_num_threads(1)
    problem = _check(args)
    if problem is not None:
        print(f"rlguard pool: {problem}", file=sys.stderr)
        return 2
    config = PoolConfig(clean_episodes=args.clean_episodes,
                        attack_episodes=args.attack_episodes, attacks=tuple(args.attacks),
                        seed=args.seed, pools=tuple(dict.fromkeys(args.pools)))
    try:
        records = evaluate_pools(
            args.partition, config, root=args.pool_dir, names=args.agent,
            progress=lambda m: print(f"rlguard pool: {m} ...", file=sys.stderr, flush=True))
    except (RlguardError, OSError) as exc:
        print(f"rlguard pool: error: {exc}", file=sys.stderr)
        return 2
    flat = pool_records(records)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = {"config": {**vars(config), "partitions": [str(p) for p in args.partition]},
                   "records": flat}
        args.json.write_text(json.dumps(payload, indent=1) + "\n")
    if args.png is not None:
        plot_pools(records, args.png)
    print(format_pool_tables(flat, config.attacks))
    return 0
