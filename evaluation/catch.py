"""`python -m rlguard.evaluation.catch [--json OUT] [--minimax] [DOMAIN ...]`:
`rlguard.monitor.sensitivity.catch_limits` of every shipped partition's deployed detector, on clean
episodes of the shipped victim; with `--minimax`, of every admissible candidate (threshold
holds out of sample), and the one `rlguard fit --choose minimax` would deploy among them.

The episodes are new ones (seed `CATCH_SEED`), not the partition's fit or calibration data.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

CATCH_SEED = 31_000
CATCH_EPISODES = 30


def measure(domain: str, kinds: tuple[str, ...] = ("policy", "any"),
            episodes: int = CATCH_EPISODES, seed: int = CATCH_SEED, minimax: bool = False
            ) -> list[dict[str, Any]]:
    from rlguard.evaluation.adaptive import partition_path
    from rlguard.monitor.detector import Detector
    from rlguard.monitor.partition import Partition
    from rlguard.monitor.sensitivity import catch_limits, minimax_choice
    from rlguard.simulators.attacks.domain_stats import DOMAIN_STATS
    from rlguard.simulators.collect import collect_clean
    from rlguard.simulators.victims import load_victim

    batch = collect_clean(load_victim(domain), domain, episodes, seed, progress=False)
    out = []
    for kind in kinds:
        path = partition_path(domain, kind)
        part = Partition.load(path)
        det = Detector(part)
        X = part.layout.from_batch(batch)
        sigma = DOMAIN_STATS[domain]["state_std"]
        if minimax:
            best, every = minimax_choice(part, X, batch.episode, sigma=sigma)
            for name, lim in every.items():
                mark = " <- minimax" if name == best else ""
                mark += " (deployed)" if name == part.deployed else ""
                print(f"{domain} {path.name} {name:26s} worst offset {lim.worst('offset'):8.3g}"
                      f"  worst drift {lim.worst('drift'):8.3g}{mark}", flush=True)
            out.append({"domain": domain, "partition": path.name, "deployed": part.deployed,
                        "minimax": best, "limits": {n: v.to_dict() for n, v in every.items()}})
            continue
        limits = catch_limits(det, X, batch.episode, sigma=sigma)  # type: ignore[arg-type]
        print(f"{domain} {path.name}")
        print("\n".join(limits.lines()), flush=True)
        out.append({"domain": domain, "partition": path.name, **limits.to_dict()})
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m rlguard.evaluation.catch", description=__doc__)
    ap.add_argument("domains", nargs="*", default=["grid", "cartpole", "mountaincar", "acrobot"])
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--minimax", action="store_true",
                    help="every admissible candidate's limits and the minimax choice")
    args = ap.parse_args(argv)
    records = [r for d in args.domains for r in measure(d, minimax=args.minimax)]
    if args.json is not None:
        args.json.write_text(json.dumps(records, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
