"""What each shipped partition's fit saw of its deployed detector on synthetic perturbations.

`python benchmarks/selection.py [--json OUT]` (from the repo root) reads the selection table
every `rlguard fit` stores in its partition (`partition.selection`) and writes one flat record a
shipped file: the deployed detector, how many selection episodes the families perturbed, and
per synthetic family (`rlguard.monitor.synthetic.FAMILIES`) the share of perturbed episodes it
detected. Nothing is refitted: the figure is what the shipped files' fits measured, so a refit
(`make partitions`, `make partitions-any`) changes it.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.stored_figure import run
from rlguard.monitor.partition import Partition
from rlguard.monitor.synthetic import FAMILIES

PARTITIONS = Path(__file__).resolve().parents[1] / "monitor" / "partitions"
DOMAINS = ("grid", "cartpole", "mountaincar", "acrobot")


def record(path: Path) -> dict[str, Any]:
    partition = Partition.load(path)
    selection = partition.selection
    deployed = selection["deployed"]
    per_family = selection["candidates"][deployed]["per_family"]
    # `partition` and `partition_id` let tests/unit/test_figures.py see a refit file.
    return {"file": path.name, "partition": path.name, "partition_id": partition.partition_id,
            "deployed": deployed,
            "selection_episodes": selection["selection_episodes"],
            "detection": {f: per_family[f]["detection"] for f in FAMILIES if f in per_family}}


def _line(r: dict[str, Any]) -> str:
    return f"{r['file']:22s} {r['deployed']:26s} " + " ".join(
        f"{f} {v:.0%}" for f, v in r["detection"].items())


def main() -> int:
    return run(__doc__, lambda: [record(PARTITIONS / f"{d}{kind}.npz") for d in DOMAINS
                                 for kind in ("", "-any")], _line)


if __name__ == "__main__":
    sys.exit(main())
