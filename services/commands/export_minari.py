"""`rlguard export-minari`: a batch's or a recording's clean episodes as a Minari dataset."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from rlguard.protocol.errors import RlguardError


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "export-minari",
        help="write the clean episodes of a batch (.npz) or a recording (.mcap) as a local "
             "Minari dataset",
        description=(
            "Write every clean episode (no perturbed row; rows chained from a reset, none lost)"
            " of a transition batch or of one run of a recording as a new local Minari dataset,"
            " the standard format of offline RL data, through Minari's own API. Datasets live "
            "under MINARI_DATASETS_PATH (default ~/.minari/datasets). `rlguard fit --minari "
            "DATASET_ID` fits on one. Needs rlguard[minari]."
        ),
    )
    p.add_argument("--data", required=True, type=Path,
                   help="a transition batch (.npz, rlguard collect) or a recording (.mcap)")
    p.add_argument("--run-id", default=None, help="the run to export, if a recording has several")
    p.add_argument("--dataset-id", required=True,
                   help="the new dataset's id, Minari's (namespace/)(env/)name-vN, "
                   "e.g. rlguard/pendulum/clean-v0")
    p.add_argument("--author", default=None, help="the dataset's author (Minari metadata)")
    p.add_argument("--description", default=None, help="the dataset's description")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rlguard.services.recording import load_batch

    try:
        try:
            from rlguard.services.integrations.minari import export_minari
        except ImportError as exc:  # the optional extra
            raise RlguardError(str(exc)) from exc
        batch = load_batch(args.data, args.run_id)
        done = export_minari(batch, args.dataset_id, author=args.author,
                             description=args.description)
    except RlguardError as exc:
        print(f"rlguard export-minari: error: {exc}", file=sys.stderr)
        return 2
    left = []
    if done.attacked:
        left.append(f"{done.attacked} with perturbed rows")
    if done.broken:
        left.append(f"{done.broken} not chained from a reset (lost rows or a late start)")
    print(f"Minari dataset {done.dataset_id}: {done.episodes} clean episodes, {done.steps} "
          f"steps" + (f"; left out {', '.join(left)}" if left else ""))
    return 0
