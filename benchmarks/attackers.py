"""What each shipped trained attacker's checkpoint records of its training (docs/attacks.md).

`python benchmarks/attackers.py [--json OUT]` (from the repo root) reads
`simulators/checkpoints/attackers/*.pt` and writes one flat record a checkpoint: the MO
attackers' inputs, damage unit, steps, wall time and greedy evaluation (5 episodes: the victim's
return and the fraction of steps attacked), and the evasive-learned attackers' steps, wall time,
training episodes and how many of them a monitor halted. Nothing is retrained: the figure is
what `rlguard train-attacker` wrote when it made the shipped files, so a retraining changes it.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.stored_figure import run
from rlguard.simulators.attacks.learned import learned_path
from rlguard.simulators.attacks.multiobjective import attacker_path

DOMAINS = ("grid", "cartpole", "mountaincar", "acrobot")


def _metadata(path: Path) -> dict[str, Any]:
    import torch

    return dict(torch.load(path, map_location="cpu", weights_only=True)["metadata"])


def records() -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for domain in DOMAINS:
        for w in (0.2, 0.7):
            m = _metadata(attacker_path(domain, w))
            rows.append({"domain": domain, "attacker": f"mo-{w:g}", "inputs": m["inputs"],
                         "damage_unit": m["damage_unit"], "steps": m["steps"],
                         "train_seconds": m["train_seconds"],
                         "eval_victim_return": m["eval_victim_return"],
                         "eval_attacked_fraction": m["eval_attacked_fraction"]})
    for domain in DOMAINS:
        m = _metadata(learned_path(domain))
        rows.append({"domain": domain, "attacker": "evasive-learned", "steps": m["steps"],
                     "train_seconds": m["train_seconds"], "episodes": m["episodes"],
                     "caught_episodes": m["caught_episodes"], "detector": m["detector"]})
    return rows


def _line(r: dict[str, Any]) -> str:
    return (f"{r['domain']:12s} {r['attacker']:16s} {r['steps']:>7,} steps "
            f"{r['train_seconds']:7.1f} s")


def main() -> int:
    return run(__doc__, records, _line)


if __name__ == "__main__":
    sys.exit(main())
