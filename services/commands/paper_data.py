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

from protocol.errors import RlguardError
from services.arguments import positive_ints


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
    p.add_argument(
        "--ks", type=positive_ints, default=(64, 256, 1024), help="k values (default 64,256,1024)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-iter", type=int, default=100, help="k-means iterations (n_init=1)")
    p.add_argument("--scalings", type=_names, default=("raw", "standard"))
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
    p.add_argument("--target-fpr", type=float, default=0.001, help="per-step target, 'calibrated'")
    p.add_argument(
        "--target-false-halts",
        type=float,
        default=1.0,
        help="false halts per 100 clean episodes targeted by the episode-level rules",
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
    from monitor.evaluation import (
        DEPLOYABLE_RULES,
        PAPER_AUC_FLOOR,
        PAPER_TABLE3,
        best_deployable,
        closest_deployable,
        paper_attack_column,
        paper_domain,
    )

    lines = [
        f"Detection at k = {k}. variant: reward column yes/no, raw/standardised features.",
        "AUC: one global threshold swept over the attack file's transitions (paper Fig. 5: "
        "> 0.8 for grid and CartPole; '!' marks a miss); AUCst: the state-only baseline (6.2).",
        "paper rule (eq. 6): TPR and accuracy on the attack file, FH = false halts per 100 clean "
        "test episodes; T3 = Table 3's accuracy.",
        "best: the deployable rule (calibrated / sequential) with FH <= 1 and the highest episode "
        "detection rate (det); FHp = false halts per 100 over clean test + unattacked episodes of "
        "the attack files; med / p90 = detection delay in steps; '*': no rule met FH <= 1, the "
        "one with the fewest false halts is shown.",
        "",
        f"{'domain/folder':26} {'attack':9} {'variant':17} {'AUC':>6} {'AUCst':>6} "
        f"{'TPR':>5} {'acc':>5} {'FH':>4} {'T3':>4} | {'best':14} {'det':>5} {'FH':>4} "
        f"{'FHp':>5} {'med':>3} {'p90':>4} {'clean':>5}",
    ]
    for res in results:
        f = res.folder
        dom = paper_domain(f.domain)
        recs = [r for r in res.records if r["k"] == k]
        attacks = list(dict.fromkeys(r["attack"] for r in recs))
        for a in attacks:
            for reward in (True, False):
                for scaling in ("raw", "standard"):
                    sel = [
                        r
                        for r in recs
                        if r["attack"] == a
                        and r["features"] == "transition"
                        and r["reward_column"] == reward
                        and r["scaling"] == scaling
                    ]
                    if not sel:
                        continue
                    paper = next((r for r in sel if r["rule"] == "paper"), sel[0])
                    state = [
                        r
                        for r in recs
                        if r["attack"] == a and r["features"] == "state" and r["scaling"] == scaling
                    ]
                    t3 = PAPER_TABLE3.get(dom or "", {}).get(paper_attack_column(a, f.folder) or "")
                    deployable = [r for r in sel if r["rule"] in DEPLOYABLE_RULES]
                    best = best_deployable(deployable)
                    mark = ""
                    if best is None:  # nothing within budget: show the closest, marked '*'
                        best, mark = closest_deployable(deployable), "*"
                    floor = PAPER_AUC_FLOOR.get(dom or "")
                    auc_txt = _fmt(paper["auc"])
                    if floor is not None and paper["auc"] is not None and paper["auc"] < floor:
                        auc_txt += "!"
                    if best:
                        fh_pool = best["false_halts_per_100_clean_and_unattacked_episodes"]
                        det = _fmt(best["episode_detection_rate"])[:5]
                        best_txt = (
                            f"{best['rule'] + mark:14} {det:>5} "
                            f"{_fmt(best['false_halts_per_100_clean_episodes'], '.0f'):>4} "
                            f"{_fmt(fh_pool, '.1f'):>5} "
                            f"{_fmt(best['median_delay_steps'], '.0f'):>3} "
                            f"{_fmt(best['p90_delay_steps'], '.0f'):>4}"
                        )
                    else:
                        best_txt = f"{'(no detection)':14} {'':>5} {'':>4} {'':>5} {'':>3} {'':>4}"
                    variant = f"{'reward' if reward else 'no-reward'}/{scaling}"
                    lines.append(
                        f"{f.domain + '/' + f.folder:26} {a:9} {variant:17} {auc_txt:>6} "
                        f"{_fmt(state[0]['auc'] if state else None):>6} "
                        f"{_fmt(paper['tpr'])[:5]:>5} {_fmt(paper['accuracy'])[:5]:>5} "
                        f"{_fmt(paper['false_halts_per_100_clean_episodes'], '.0f'):>4} "
                        f"{_fmt(t3, '.2f'):>4} | {best_txt} {paper['clean_test_episodes']:>5}"
                    )
    return lines


def _elbow_table(results: list[Any]) -> list[str]:
    from monitor.evaluation import PAPER_TABLE4, paper_domain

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
    from monitor.plots import plot_elbow, plot_gamma, plot_roc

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

    from monitor.evaluation import (
        EvalConfig,
        default_variants,
        evaluate_folder,
        units_of_work,
    )
    from monitor.paper_data import discover_folders

    rewards = {"both": (True, False), "with": (True,), "without": (False,)}[args.reward]
    try:
        bad = [s for s in args.scalings if s not in ("raw", "standard")]
        if bad:
            msg = f"unknown scaling {bad[0]!r}: use raw and/or standard"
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
            target_fpr=args.target_fpr,
            target_false_halt_rate=args.target_false_halts / 100.0,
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
