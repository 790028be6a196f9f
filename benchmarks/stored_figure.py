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
    write_records(args.json, records)
    return 0


def write_records(path: Path | None, records: list[dict[str, Any]]) -> None:
    """A benchmark's records as the JSON `--json PATH` asks for (nothing without a path)."""
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(records, indent=1) + "\n")


PARTITION_DIR = Path(__file__).resolve().parents[1] / "monitor" / "partitions"


def partition_files(ap: argparse.ArgumentParser, given: list[Path], pattern: str = "*.npz",
                    episodes: int | None = None) -> list[Path]:
    """The partition files a benchmark was given (default: the shipped ones matching
    `pattern`); a missing file, or `episodes` below 1, is the parser's error."""
    if episodes is not None and episodes < 1:
        ap.error(f"--episodes must be >= 1, got {episodes}")
    paths = given or sorted(PARTITION_DIR.glob(pattern))
    missing = [p for p in paths if not p.is_file()]
    if missing:
        ap.error(f"no such partition file: {missing[0]}")
    return paths
