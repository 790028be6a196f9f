"""`rlguard fit`: Algorithm 1 on recorded clean episodes, plus a calibrated global threshold."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from protocol.errors import RlguardError


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "fit",
        help="fit a transition-space partition (Algorithm 1) on clean episodes",
        description=(
            "Fit k-means over clean transitions <s, a, s', r>, compute the radii of eq. 6, and "
            "calibrate one global threshold on held-out clean episodes (split by episode)."
        ),
    )
    p.add_argument("--data", required=True, type=Path,
                   help="clean transitions: a batch (.npz) or a recording (.mcap)")
    p.add_argument("--run-id", default=None, help="the run to fit on, if the recording has several")
    p.add_argument("--k", required=True, type=int, help="number of clusters")
    p.add_argument("--seed", type=int, default=0, help="k-means and split seed")
    p.add_argument(
        "--holdout-fraction",
        type=float,
        default=0.2,
        help="fraction of clean EPISODES held out for calibration (0 = no calibration)",
    )
    p.add_argument(
        "--target-fpr",
        type=float,
        default=0.001,
        help="target false-alarm rate of the calibrated threshold",
    )
    p.add_argument(
        "--calibrate-per",
        choices=("step", "episode"),
        default="step",
        help="target-fpr is per transition (step) or per clean episode (false halts)",
    )
    p.add_argument(
        "--sequential-target",
        type=float,
        default=0.005,
        help="calibrate CUSUM and Page-Hinkley for this fraction of clean episodes halted",
    )
    p.add_argument(
        "--no-sequential", action="store_true", help="do not calibrate sequential detectors"
    )
    p.add_argument("--no-reward", action="store_true", help="leave the reward column out")
    p.add_argument("--scaling", choices=("raw", "standard"), default="raw")
    p.add_argument("--n-init", type=int, default=1, help="k-means restarts")
    p.add_argument("--max-iter", type=int, default=300, help="k-means iterations per restart")
    p.add_argument("--env-id", default=None, help="env id to record (default: the batch's domain)")
    p.add_argument("--out", required=True, type=Path, help="partition file to write (.npz)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from monitor.features import TransitionLayout
    from monitor.partition import fit_partition
    from monitor.splits import episode_masks
    from services.recording import load_batch
    from simulators.spaces import SPACES_KEY

    try:
        if not 0.0 <= args.holdout_fraction < 1.0:
            msg = f"--holdout-fraction must be in [0, 1), got {args.holdout_fraction}"
            raise RlguardError(msg)
        batch = load_batch(args.data, args.run_id)
        attacked = int(np.count_nonzero(batch.label))
        if attacked:
            msg = f"{args.data}: {attacked} rows carry a nonzero label; fit needs clean episodes"
            raise RlguardError(msg)
        layout = TransitionLayout(batch.state_dim, include_reward=not args.no_reward,
                                  action_dim=batch.action_dim)
        X = layout.from_batch(batch)
        fit_mask, hold_mask = episode_masks(
            batch.episode, (1 - args.holdout_fraction, args.holdout_fraction), args.seed
        )
        print(
            f"rlguard fit: k-means k={args.k} on {int(fit_mask.sum())} transitions ...",
            file=sys.stderr,
            flush=True,
        )
        t0 = time.perf_counter()
        partition = fit_partition(
            X[fit_mask],
            args.k,
            seed=args.seed,
            env_id=args.env_id or batch.domain,
            layout=layout,
            scaling=args.scaling,
            n_init=args.n_init,
            max_iter=args.max_iter,
            # The env's spaces, when the batch knows them: a client checks its env against them.
            meta={key: batch.meta[key] for key in (SPACES_KEY,) if key in batch.meta},
        )
        fit_s = time.perf_counter() - t0
        if hold_mask.any():
            episodes = batch.episode[hold_mask] if args.calibrate_per == "episode" else None
            partition = partition.with_calibration(X[hold_mask], args.target_fpr, episodes=episodes)
            if not args.no_sequential:
                partition = partition.with_sequential(
                    X[hold_mask], batch.episode[hold_mask], args.sequential_target
                )
        partition.save(args.out)
    except RlguardError as exc:
        print(f"rlguard fit: error: {exc}", file=sys.stderr)
        return 2
    st = partition.fit_stats
    n_fit_ep = len(np.unique(batch.episode[fit_mask]))
    print(f"partition {partition.partition_id} -> {args.out}")
    print(f"  env {partition.env_id}, layout {layout.describe()}, scaling {args.scaling}")
    print(
        f"  fit on {st.n_train} transitions ({n_fit_ep} episodes, {st.n_distinct} distinct) "
        f"in {fit_s:.1f} s"
    )
    capped = " (capped: k exceeds the distinct rows)" if st.capped else ""
    print(f"  k requested {st.k_requested}, used {st.k_used}{capped}; inertia {st.inertia:.4g}")
    radii = partition.radii
    print(
        f"  radii (eq. 6): median {np.median(radii):.4g}, max {radii.max():.4g}, "
        f"zero {int((radii == 0).sum())}/{len(radii)}"
    )
    cal = partition.calibration
    if cal is None:
        print("  no calibration (no held-out episodes): only rule 'paper' is available")
    else:
        n_hold_ep = len(np.unique(batch.episode[hold_mask]))
        print(
            f"  calibrated threshold {cal.threshold:.6g} on {cal.holdout_size} held-out "
            f"transitions ({n_hold_ep} episodes): target {cal.target_fpr:g} per {cal.unit}, "
            f"achieved {cal.achieved_fpr:.4g}"
        )
        for seq in partition.sequential:
            print(
                f"  {seq.name}: allowance {seq.allowance:g} clean std, threshold "
                f"{seq.threshold:.6g}, target {seq.target_rate:g} of clean episodes halted"
            )
        n_units = n_hold_ep if cal.unit == "episode" else cal.holdout_size
        if cal.target_fpr * n_units < 1:
            print(
                "  note: the holdout is too small to resolve the target rate; "
                "the threshold is the held-out maximum"
            )
    return 0
