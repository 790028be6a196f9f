"""`rlguard elbow`: distortion vs k over random initialisations (Section 6.5, Fig. 6, Table 4)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from rlguard.protocol.errors import RlguardError
from rlguard.services.arguments import positive_ints


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "elbow",
        help="k-means distortion vs k (mean +- std over initialisations)",
        description=(
            "Elbow analysis on clean transitions: a transition batch (.npz) or a file in the "
            "authors' text format (.txt). Distortion = k-means inertia (sum of squared distances "
            "to the nearest centroid)."
        ),
    )
    p.add_argument("data", type=Path, help="clean transitions: batch .npz or authors' .txt")
    p.add_argument("--ks", type=positive_ints, default=(8, 16, 32, 64, 128, 256, 512, 1024))
    p.add_argument("--runs", type=int, default=10, help="random initialisations per k")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-iter", type=int, default=300)
    p.add_argument("--no-reward", action="store_true", help="leave the reward column out")
    p.add_argument("--scaling", choices=("raw", "standard"), default="raw")
    p.add_argument("--json", type=Path, default=None, help="write the points as JSON")
    p.add_argument("--plot", type=Path, default=None, help="write the elbow plot (PNG)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from rlguard.evaluation.elbow import elbow
    from rlguard.evaluation.harness import PAPER_TABLE4, paper_domain
    from rlguard.evaluation.paper_data import read_paper_file
    from rlguard.monitor.features import Scaling, TransitionLayout
    from rlguard.protocol.batch import TransitionBatch

    try:
        if args.runs < 1:
            msg = f"--runs must be >= 1, got {args.runs}"
            raise RlguardError(msg)
        if args.data.suffix == ".npz":
            batch = TransitionBatch.load(args.data)
        else:
            batch = read_paper_file(args.data, labelled=False).batch
        layout = TransitionLayout(batch.state_dim, include_reward=not args.no_reward)
        X = layout.from_batch(batch)
        if args.scaling == "standard":
            X = Scaling.fit(X).apply(X)
        with tqdm(
            total=len(args.ks) * args.runs, disable=args.quiet, file=sys.stderr, unit="run"
        ) as bar:
            points = elbow(
                X,
                args.ks,
                runs=args.runs,
                seed=args.seed,
                max_iter=args.max_iter,
                on_run=lambda k, r: (bar.set_description(f"k={k}"), bar.update(1)),
            )
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps([pt.to_dict() for pt in points], indent=1))
        if args.plot is not None:
            from rlguard.evaluation.plots import plot_elbow

            plot_elbow(args.plot, f"Elbow {args.data}", points)
    except (RlguardError, OSError) as exc:
        print(f"rlguard elbow: error: {exc}", file=sys.stderr)
        return 2
    names = (args.data.parent.parent.name, args.data.parent.name, args.data.stem)
    domain = next((d for d in (paper_domain(n) for n in names) if d), None)
    ref = PAPER_TABLE4.get(domain or "", {})
    print(
        f"{args.data}: {len(X)} rows ({layout.describe()}, {args.scaling}), {args.runs} runs per k"
    )
    print(f"{'k':>6} {'distortion mean':>16} {'std':>10}   {'paper (' + (domain or '-') + ')':>22}")
    for pt in points:
        paper = ref.get(pt.k)
        paper_txt = f"{paper[0]:.1f} +- {paper[1]:.1f}" if paper else "-"
        print(f"{pt.k:>6} {pt.mean:>16.3f} {pt.std:>10.3f}   {paper_txt:>22}")
    return 0
