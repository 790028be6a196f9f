"""How far each shipped policy-independent partition's thresholds were raised so that a clean
episode of the data's longest length holds the target under every behaviour it was fitted on.

`python benchmarks/full_length.py [--json OUT]` (from the repo root) reads the record every
`rlguard fit --policy-independent` stores (`partition.selection["full_length"]`,
`rlguard.monitor.fitting`, docstring item 5) and writes one record per shipped `-any` file and
behaviour: the behaviour's mean episode length, the threshold at which an episode of the
longest length made of its steps is halted at the target, and the deployed detector's pooled
and deployed thresholds. Nothing is refitted: a refit (`make partitions-any`) changes it.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.stored_figure import run
from rlguard.monitor.partition import Partition

PARTITIONS = Path(__file__).resolve().parents[1] / "monitor" / "partitions"
DOMAINS = ("grid", "cartpole", "mountaincar", "acrobot")


def records(path: Path) -> list[dict[str, Any]]:
    partition = Partition.load(path)
    full = partition.selection["full_length"]
    deployed = partition.calibrated(partition.deployed)
    assert deployed is not None
    sources = partition.meta["data"].split(", ")
    per = full["thresholds"][deployed.name]
    return [{"file": path.name, "partition": path.name, "partition_id": partition.partition_id,
             "deployed": deployed.name, "behaviour": int(g), "data": sources[int(g)],
             "mean_episode_steps": float(full["behaviour_episode_steps"][g]),
             "longest_episode_steps": int(full["episode_steps"]),
             "full_length_threshold": float(per[g]),
             "pooled_threshold": float(full["pooled_thresholds"][deployed.name]),
             "deployed_threshold": float(deployed.threshold)} for g in per]


def _line(r: dict[str, Any]) -> str:
    return (f"{r['file']:22s} {r['deployed']:20s} behaviour {r['behaviour']} ({r['data']}): "
            f"{r['mean_episode_steps']:6.1f} of {r['longest_episode_steps']} steps -> "
            f"{r['full_length_threshold']:.4g} (pooled {r['pooled_threshold']:.4g}, "
            f"deployed {r['deployed_threshold']:.4g})")


def main() -> int:
    return run(__doc__, lambda: [r for d in DOMAINS
                                 for r in records(PARTITIONS / f"{d}-any.npz")], _line)


if __name__ == "__main__":
    sys.exit(main())
