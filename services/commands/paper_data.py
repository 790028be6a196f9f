"""`rlguard paper-data DIR --json OUT [--plots DIR]`: the whole evaluation on the authors' data.

For each folder holding `standard_transitions.txt` and each attack file: k in --ks, with and
without the reward column, raw and standardised, the state-only baseline, and every rule.
Fit on standard_transitions, calibrate on one part of validation (by episode), count false
halts on the rest. Prints the results beside the paper's published values.

JSON: a flat list, one record per domain/folder/attack/k/rule/variant (features, reward_column,
scaling). Metrics (null where undefined):
  auc                  ROC area of one global threshold over the attack file's transitions
  auc_vs_clean         the same, adversarial transitions against the clean test transitions
  tpr, fpr             per step: adversarial transitions alarmed / clean test transitions alarmed
  fpr_attack_file      per step, non-adversarial transitions of the attack file
  accuracy             (TP + TN) / N on the attack file (Table 3 compares to this)
  episode_detection_rate   attacked episodes whose first alarm is at/after the first attacked step
  false_halts_per_100_clean_episodes   clean test episodes with any alarm, per 100
  false_halts_per_100_clean_and_unattacked_episodes   also counting unattacked episodes of the
                       attack files (same policy; their reward encoding differs, see README)
  median_delay_steps, p90_delay_steps   first attacked step -> first alarm
An adversarial transition is one whose s or s' is perturbed: label != 0, or the previous row of
the same episode has label != 0 (its perturbed s' is this row's s).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from rlguard.protocol.errors import RlguardError
from rlguard.services.arguments import positive_ints


def _names(text: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in text.split(",") if v.strip())


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "paper-data",
        help="evaluate the detector on the authors' published transitions",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("root", type=Path, help="folder tree in the authors' text format")
    p.add_argument("--json", required=True, type=Path, help="flat list of records (JSON)")
    p.add_argument("--plots", type=Path, default=None, help="folder for ROC/elbow/Gamma PNGs")
    p.add_argument("--markdown", type=Path, default=None,
                   help="also write the deployed / oracle / paper and per-score AUC tables here")
    p.add_argument("--ks", type=positive_ints, default=(1024,), help="k values (default 1024)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-iter", type=int, default=100, help="k-means iterations (n_init=1)")
    p.add_argument("--scalings", type=_names, default=("standard", "raw"))
    p.add_argument(
        "--reward",
        choices=("both", "with", "without"),
        default="both",
        help="variants with/without the reward column",
    )
    p.add_argument("--no-state-baseline", action="store_true", help="skip the s'-only detector")
    p.add_argument(
        "--calibration-fraction",
        type=float,
        default=0.5,
        help="share of validation episodes used to calibrate (the rest: clean test)",
    )
    p.add_argument(
        "--target-false-halts",
        type=float,
        default=0.5,
        help="false halts per 100 clean episodes every detector is calibrated for (default 0.5)",
    )
    p.add_argument("--elbow-ks", type=positive_ints, default=(8, 16, 32, 64, 128, 256, 512, 1024))
    p.add_argument(
        "--elbow-runs",
        type=int,
        default=3,
        help="initialisations per k (the paper used 10; 0 = no elbow)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _json_safe(x: Any) -> Any:
    """NaN and inf become null, so the file is strict JSON."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    return x


def _fmt(x: float | None, spec: str = ".3f") -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return format(x, spec)


def _table(results: list[Any], k: int) -> list[str]:
    from rlguard.evaluation.harness import (
        PAPER_TABLE3,
        oracle_best,
        paper_attack_column,
        paper_domain,
    )
    from rlguard.monitor.scores import SCORE_NAMES

    lines = [
        f"Detection at k = {k}. det = attacked episodes detected, FH = false halts per 100 clean "
        "test episodes [95% CI], med = median delay in steps (attacked steps in brackets).",
        "deployed: the one configuration per folder chosen on clean data and synthetic "
        "perturbations (no attack file read); oracle: the best calibrated detector with FH <= 1 "
        "for this attack file, with hindsight; paper: eq. 6 (accuracy beside Table 3's, T3).",
        "",
        f"{'domain/folder':24} {'attack':9} | {'deployed':30} {'det':>5} {'FH':>13} {'med':>7} | "
        f"{'oracle':30} {'det':>5} | {'paper acc':>9} {'T3':>4} {'FH':>4}",
    ]
    for res in results:
        f = res.folder
        dom = paper_domain(f.domain)
        recs = [r for r in res.records if r["k"] == k or r["deployed"]]
        for a in dict.fromkeys(r["attack"] for r in recs):
            mine = [r for r in recs if r["attack"] == a]
            dep = next((r for r in mine if r["deployed"]), None)
            best = oracle_best(mine)
            paper = next((r for r in mine if r["rule"] == "centroid/paper"
                          and r["features"] == "transition"), None)
            t3 = PAPER_TABLE3.get(dom or "", {}).get(paper_attack_column(a, f.folder) or "")

            def cell(r: dict[str, Any] | None) -> str:
                if r is None:
                    return f"{'-':30} {'-':>5}"
                where = f"{r['rule']} {'r' if r['reward_column'] else 'nr'}-{r['scaling'][:3]}"
                return f"{where:30} {_fmt(r['episode_detection_rate'], '.2f'):>5}"

            if dep is not None:
                lo, hi = dep["false_halts_ci95_per_100"]
                fh = (f"{_fmt(dep['false_halts_per_100_clean_episodes'], '.1f')} "
                      f"[{lo:.1f},{hi:.1f}]")
                med = (f"{_fmt(dep['median_delay_steps'], '.0f')}"
                       f"({_fmt(dep['median_delay_attacked_steps'], '.0f')})")
            else:
                fh, med = "-", "-"
            lines.append(
                f"{f.domain + '/' + f.folder:24} {a:9} | {cell(dep)} {fh:>13} {med:>7} | "
                f"{cell(best)} | {_fmt(paper['accuracy'] if paper else None, '.3f'):>9} "
                f"{_fmt(t3, '.2f'):>4} "
                f"{_fmt(paper['false_halts_per_100_clean_episodes'] if paper else None, '.0f'):>4}"
            )
    lines += ["", "Per-step AUC of each score against the clean test transitions, same rows "
              "(deployed variant):",
              f"{'domain/folder':24} {'attack':9} "
              + " ".join(f"{s[:9]:>9}" for s in SCORE_NAMES)]
    for res in results:
        f = res.folder
        dep = next((r for r in res.records if r["deployed"]), None)
        if dep is None:
            continue
        same = [r for r in res.records if r["k"] == dep["k"] and r["scaling"] == dep["scaling"]
                and r["reward_column"] == dep["reward_column"] and r["features"] == "transition"]
        for a in dict.fromkeys(r["attack"] for r in same):
            by_score = {r["score"]: r["auc_vs_clean"] for r in same if r["attack"] == a}
            lines.append(f"{f.domain + '/' + f.folder:24} {a:9} " + " ".join(
                f"{_fmt(by_score.get(s), '.3f'):>9}"
                for s in SCORE_NAMES))
    return lines


def _elbow_table(results: list[Any]) -> list[str]:
    from rlguard.evaluation.harness import PAPER_TABLE4, paper_domain

    lines = ["", "Elbow (distortion = k-means inertia, mean +- std) beside Table 4:"]
    for res in results:
        if not res.elbow:
            continue
        dom = paper_domain(res.folder.domain) or ""
        ref = PAPER_TABLE4.get(dom, {})
        lines.append(f"  {res.folder.domain}/{res.folder.folder} (reward, raw):")
        for pt in res.elbow:
            paper = ref.get(pt.k)
            paper_txt = f"{paper[0]:.1f} +- {paper[1]:.1f}" if paper else "-"
            lines.append(
                f"    k={pt.k:5d}  ours {pt.mean:12.3f} +- {pt.std:9.3f} ({len(pt.runs)} runs, "
                f"{pt.n_distinct} distinct rows)   paper {paper_txt}"
            )
    return lines


def _plots(results: list[Any], out: Path, window: int) -> list[Path]:
    from rlguard.evaluation.plots import plot_elbow, plot_gamma, plot_roc

    written = []
    for res in results:
        f = res.folder
        stem = f"{f.domain}_{f.folder}".replace("/", "_")
        for variant, panels in res.roc.items():
            if variant.endswith("-standard"):  # figures for raw features; JSON has both
                continue
            written.append(
                plot_roc(
                    out / f"roc_{stem}_{variant}.png",
                    f"ROC {f.domain}/{f.folder} {variant}",
                    panels,
                )
            )
        if res.elbow:
            written.append(
                plot_elbow(out / f"elbow_{stem}.png", f"Elbow {f.domain}/{f.folder}", res.elbow)
            )
        for variant, (clean, attacked) in res.gamma.items():
            if variant.endswith("-standard"):
                continue
            total = len(clean) + max((len(d) for d in attacked.values()), default=0)
            w = max(1, min(window, total // 20))
            written.append(
                plot_gamma(
                    out / f"gamma_{stem}_{variant}.png",
                    f"Gamma^C {f.domain}/{f.folder} {variant}",
                    clean,
                    attacked,
                    w,
                )
            )
    return written


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from rlguard.evaluation.harness import (
        EvalConfig,
        default_variants,
        evaluate_folder,
        units_of_work,
    )
    from rlguard.evaluation.paper_data import discover_folders

    rewards = {"both": (True, False), "with": (True,), "without": (False,)}[args.reward]
    try:
        bad = [s for s in args.scalings if s not in ("raw", "standard")]
        if bad:
            msg = f"unknown scaling {bad[0]!r}: use raw and/or standard"
            raise RlguardError(msg)
        if not 0.0 < args.target_false_halts < 100.0:
            msg = f"--target-false-halts must be in (0, 100), got {args.target_false_halts}"
            raise RlguardError(msg)
        if not 0.0 < args.calibration_fraction < 1.0:
            msg = f"--calibration-fraction must be in (0, 1), got {args.calibration_fraction}"
            raise RlguardError(msg)
        config = EvalConfig(
            ks=args.ks,
            variants=default_variants(args.scalings, rewards, not args.no_state_baseline),
            seed=args.seed,
            max_iter=args.max_iter,
            calibration_fraction=args.calibration_fraction,
            target_rate=args.target_false_halts / 100.0,
            elbow_ks=args.elbow_ks if args.elbow_runs > 0 else (),
            elbow_runs=max(args.elbow_runs, 0),
        )
        folders = discover_folders(args.root)
        results = []
        with tqdm(
            total=units_of_work(config, len(folders)),
            disable=args.quiet,
            file=sys.stderr,
            unit="fit",
            dynamic_ncols=True,
        ) as bar:
            for folder in folders:
                results.append(
                    evaluate_folder(folder, config, progress=bar.set_description, tick=bar.update)
                )
        records = [r for res in results for r in res.records]
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(_json_safe(records), indent=1, allow_nan=False))
        elbow_path = args.json.with_suffix(".elbow.json")
        points = [
            {"domain": res.folder.domain, "folder": res.folder.folder, **pt.to_dict()}
            for res in results
            for pt in res.elbow
        ]
        elbow_path.write_text(json.dumps(_json_safe(points), indent=1, allow_nan=False))
        plots = _plots(results, args.plots, config.sma_window) if args.plots else []
        if args.markdown is not None:
            from rlguard.evaluation.report import markdown_tables

            args.markdown.parent.mkdir(parents=True, exist_ok=True)
            args.markdown.write_text(markdown_tables(_json_safe(records)))
    except (RlguardError, OSError) as exc:
        print(f"rlguard paper-data: error: {exc}", file=sys.stderr)
        return 2
    k_top = max(config.ks)
    for line in _table(results, k_top):
        print(line)
    for line in _elbow_table(results):
        print(line)
    print("")
    for res in results:
        print(f"{res.folder.domain}/{res.folder.folder}: {res.seconds:.1f} s")
        for note in res.notes:
            print(f"  note: {note}")
    print(f"{len(records)} records -> {args.json}; elbow -> {elbow_path}")
    if plots:
        print(f"{len(plots)} plots -> {args.plots}")
    return 0
