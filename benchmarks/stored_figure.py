"""The command line of a figure read from what the repository stores (partitions, checkpoints):
`--json OUT` writes the records, one printed line each."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any


def run(doc: str | None, rows: Callable[[], list[dict[str, Any]]],
        line: Callable[[dict[str, Any]], str]) -> int:
    ap = argparse.ArgumentParser(description=doc)
    ap.add_argument("--json", type=Path, default=None, help="write the records here")
    args = ap.parse_args()
    records = rows()
    for r in records:
        print(line(r))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(records, indent=1) + "\n")
    return 0
