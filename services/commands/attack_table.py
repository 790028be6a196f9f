"""`rlguard attack-table`: the victim's mean return clean vs under each attack, per domain."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

DOMAIN_ORDER = ("grid", "cartpole", "mountaincar", "acrobot")


def register(subparsers: Any) -> None:
    from rlguard.evaluation.adaptive import ADAPTIVE_EPSILONS, PARTITION_KINDS
    from rlguard.simulators.attacks.adaptive import ADAPTIVE_ATTACKS, DEFAULT_KAPPA
    from rlguard.simulators.attacks.evaluate import TABLE_ATTACKS, TABLE_SEED

    p = subparsers.add_parser(
        "attack-table",
        help="victim's mean return, clean vs attacked, and the fraction of steps attacked",
        description="Run every attack against every shipped victim (in-process, AttackedEnv) and "
        "write a flat JSON list of {domain, attack, episodes, clean_return, attacked_return, "
        "attacked_fraction, clean_return_std, return_drop, return_drop_se, hurts, clean_length, "
        "attacked_length} (grid also {clean,attacked}_goal_fraction and _steps_to_goal). "
        "Episodes are paired (same env seeds); hurts = drop > 2 paired standard errors. "
        "Gradient attacks are skipped on the tabular grid victim.",
    )
    p.add_argument("--json", required=True, type=Path, metavar="OUT", help="output JSON file")
    p.add_argument(
        "--markdown", type=Path, default=None, metavar="OUT", help="also write the docs' table"
    )
    p.add_argument("--episodes", type=int, default=20, help="episodes per cell (default 20)")
    p.add_argument("--seed", type=int, default=TABLE_SEED, help="env and attack seed")
    p.add_argument("--domains", nargs="+", default=list(DOMAIN_ORDER), choices=DOMAIN_ORDER)
    p.add_argument("--attacks", nargs="+", default=None, choices=TABLE_ATTACKS + ADAPTIVE_ATTACKS,
                   help="default: every attack of the table (with --adaptive: every adaptive one;"
                   " with --recover: both)")
    p.add_argument("--plot", type=Path, default=None, metavar="PNG",
                   help="with --recover: return against attack length, per domain; with "
                   "--adaptive: damage against epsilon, one panel a domain")
    g = p.add_argument_group("recovery (on_alarm=recover), docs/recovery.md")
    g.add_argument(
        "--recover", action="store_true",
        help="guard the victim with the domain's partition (its deployed detector) and compare, "
        "per domain and attack on paired episodes, the clean, unguarded, halted (at the first "
        "alarm) and recovered (on_alarm=recover) returns; records {domain, attack, episodes, "
        "clean_return, unguarded_return, halted_return, recovered_return, meets_bar, "
        "halts_per_episode, reconstructed_steps, clean_identical, ...}; the adaptive attacks at "
        "eps 0.5 against the partition's deployed detector",
    )
    g.add_argument("--partition-dir", type=Path, default=None, metavar="DIR",
                   help="with --recover: folder of <domain>.npz partitions (default: shipped)")
    g = p.add_argument_group("adaptive (detector-aware) attackers, docs/attacks.md")
    g.add_argument("--adaptive", action="store_true",
                   help="domain x partition x adaptive attack x epsilon: clean, unguarded "
                   "(no stealth) and guarded-undetected returns, detection rate, damage")
    g.add_argument("--eps", nargs="+", type=float, default=list(ADAPTIVE_EPSILONS),
                   help="budgets in clean std (default %(default)s)")
    g.add_argument("--kappa", type=float, default=DEFAULT_KAPPA,
                   help="stealth: statistic <= kappa x threshold (default %(default)s)")
    g.add_argument("--partitions", nargs="+", default=list(PARTITION_KINDS),
                   choices=PARTITION_KINDS, help="shipped <domain>.npz and/or <domain>-any.npz")
    g.add_argument("--detector", default=None, metavar="SCORE/RULE",
                   help="the partitions' detector the attackers target and the monitor runs "
                   "(default: each partition's deployed one)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from rlguard.protocol.errors import RlguardError
    from rlguard.simulators.attacks.evaluate import GOAL_DOMAINS, attack_table, markdown_table

    torch.set_num_threads(1)
    if args.episodes < 1:
        print("rlguard attack-table: --episodes must be >= 1", file=sys.stderr)
        return 2
    if args.recover and args.adaptive:
        print("rlguard attack-table: --recover and --adaptive are two tables: pick one",
              file=sys.stderr)
        return 2
    if not args.recover and args.partition_dir is not None:
        print("rlguard attack-table: --partition-dir goes with --recover", file=sys.stderr)
        return 2
    if not args.adaptive and args.detector is not None:
        print("rlguard attack-table: --detector goes with --adaptive", file=sys.stderr)
        return 2
    if not (args.recover or args.adaptive) and args.plot is not None:
        print("rlguard attack-table: --plot goes with --recover or --adaptive", file=sys.stderr)
        return 2
    if args.adaptive:
        return run_adaptive(args)
    from rlguard.simulators.attacks.evaluate import TABLE_ATTACKS

    if args.recover:
        from rlguard.evaluation.recovery import table_attacks

        # Recovery is judged against the adaptive attacks too (at their judged budget).
        if args.attacks is None:
            args.attacks = list(table_attacks())
        return _run_recover(args)
    if args.attacks is None:
        args.attacks = list(TABLE_ATTACKS)
    wrong = [a for a in args.attacks if a not in TABLE_ATTACKS]
    if wrong:
        print(f"rlguard attack-table: {', '.join(wrong)} need --adaptive or --recover",
              file=sys.stderr)
        return 2

    def show(rec: dict[str, Any]) -> None:
        # Episode lengths too: the grid's return (10 or 0) hides delays short of a miss.
        steps = f"length {rec['clean_length']:6.1f} -> {rec['attacked_length']:6.1f}"
        if rec["domain"] in GOAL_DOMAINS:
            to_goal = rec["attacked_steps_to_goal"]
            steps = (
                f"steps to goal {rec['clean_steps_to_goal']} -> "
                f"{'-' if to_goal is None else to_goal} (goal reached "
                f"{rec['clean_goal_fraction']:.0%} -> {rec['attacked_goal_fraction']:.0%})"
            )
        print(
            f"{rec['domain']:12s} {rec['attack']:10s} clean {rec['clean_return']:9.2f}  "
            f"attacked {rec['attacked_return']:9.2f}  drop {rec['return_drop']:8.2f} +- "
            f"{rec['return_drop_se'] or 0:6.2f} {'HURTS' if rec['hurts'] else 'no   '}  "
            f"fraction {rec['attacked_fraction']:.3f}  {steps}",
            flush=True,
        )

    from rlguard.simulators.attacks.domain_stats import DOMAIN_STATS
    from rlguard.simulators.attacks.stats import victim_checksum

    for domain in args.domains:
        # Thresholds, epsilons and MO attackers were measured on one victim checkpoint.
        if DOMAIN_STATS.get(domain, {}).get("victim_sha256") != victim_checksum(domain):
            print(
                f"rlguard attack-table: warning: {domain} victim checkpoint changed since its "
                "attack statistics were measured; rerun "
                "`python -m rlguard.simulators.attacks.stats` "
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
    if args.markdown is not None:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(markdown_table(records))
        print(f"wrote the table to {args.markdown}")
    return 0


def _run_recover(args: argparse.Namespace) -> int:
    """`--recover`: the guarded table (`rlguard.evaluation.recovery`)."""
    from rlguard.evaluation.recovery import recovery_table
    from rlguard.monitor.partition import Partition
    from rlguard.protocol.errors import RlguardError

    folder = args.partition_dir or Path(__file__).resolve().parents[2] / "monitor" / "partitions"
    missing = [d for d in args.domains if not (folder / f"{d}.npz").exists()]
    if missing:
        print(f"rlguard attack-table: no partition for {', '.join(missing)} in {folder}",
              file=sys.stderr)
        return 2

    def show(rec: dict[str, Any]) -> None:
        print(f"{rec['domain']:12s} {rec['attack']:10s} clean {rec['clean_return']:8.2f}  "
              f"unguarded {rec['unguarded_return']:8.2f}  halted {rec['halted_return']:8.2f}  "
              f"recovered {rec['recovered_return']:8.2f} {'ok ' if rec['meets_bar'] else 'LOW'}"
              f"  halts/ep {rec['halts_per_episode']:.2f} -> "
              f"{rec['recover_halts_per_episode']:.2f}  reconstructed "
              f"{rec['reconstructed_steps']:6.1f}/{rec['steps']:6.1f}  clean "
              f"{'identical' if rec['clean_identical'] else 'CHANGED'}", flush=True)

    try:
        records = recovery_table(args.domains, args.attacks, args.episodes, args.seed,
                                 lambda d: Partition.load(folder / f"{d}.npz"), show)
    except RlguardError as exc:
        print(f"rlguard attack-table: {exc}", file=sys.stderr)
        return 2
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(records, indent=1) + "\n")
    print(f"wrote {len(records)} records to {args.json}")
    if args.plot is not None:
        from rlguard.evaluation.plots import plot_recovery

        print(f"wrote {plot_recovery(records, args.plot)}")
    if args.markdown is not None:
        from rlguard.evaluation.recovery import markdown_table

        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(markdown_table(records))
        print(f"wrote the table to {args.markdown}")
    return 0


def run_adaptive(args: argparse.Namespace) -> int:
    from rlguard.evaluation.adaptive import adaptive_table, judged_summary, plot_adaptive
    from rlguard.protocol.errors import RlguardError
    from rlguard.simulators.attacks.adaptive import ADAPTIVE_ATTACKS

    attacks = list(ADAPTIVE_ATTACKS) if args.attacks is None else args.attacks
    wrong = [a for a in attacks if a not in ADAPTIVE_ATTACKS]
    if wrong:
        print(f"rlguard attack-table: --adaptive takes adaptive attacks only "
              f"({', '.join(ADAPTIVE_ATTACKS)}), not {', '.join(wrong)}", file=sys.stderr)
        return 2

    def show(r: dict[str, Any]) -> None:
        print(f"{r['domain']:11s} {r['partition']:20s} {r['attack']:14s} eps {r['epsilon']:<5g} "
              f"clean {r['clean_return']:8.2f} unguarded {r['unguarded_return']:8.2f} "
              f"guarded {r['guarded_return']:8.2f} undetected {r['undetected_return']:8.2f} "
              f"detected {r['detection_rate']:.0%} damage {r['unguarded_damage']:+.2f} -> "
              f"{r['undetected_damage']:+.2f}", flush=True)

    try:
        records = adaptive_table(args.domains, attacks, args.eps, args.partitions,
                                 args.episodes, args.seed, args.kappa, show, args.detector)
    except RlguardError as exc:
        print(f"rlguard attack-table: {exc}", file=sys.stderr)
        return 2
    summary = judged_summary(records)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"records": records, "judged": summary}, indent=1) + "\n")
    print(f"judged cells (unguarded damage >= {summary['harmful']:.0%}): "
          f"{summary['judged_cells']}, worst undetected damage {summary['worst_undetected_damage']}"
          f", over the {summary['bar']:.0%} bar: {summary['cells_over_bar']}")
    print(f"wrote {len(records)} records to {args.json}")
    if args.plot is not None:
        print(f"wrote {plot_adaptive(records, args.plot)}")
    return 0
