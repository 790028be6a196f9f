"""False halts of partitions on fresh clean episodes of the shipped victims, beside the rate
each partition promises.

For every partition given (default: every file in monitor/partitions/), N clean episodes of its
domain's shipped victim are collected with a seed no fit used, and scored by the deployed
detector (`Detector.score_episodes`, what the monitor serves). Printed and written per file:
halted episodes per 100 with their 95% Clopper-Pearson interval, the partition's own promise
(target rate, threshold episodes, whether resolved, its 95% rate bound), and per base score the
fraction of fresh per-step p-values below 0.01 and 0.001 (1% and 0.1% if calibrated).

    python benchmarks/fresh_halts.py --episodes 400 --seed 77000 --json out/fresh.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.stored_figure import partition_files, write_records  # noqa: E402
from rlguard.monitor.conformal import clopper_pearson  # noqa: E402
from rlguard.monitor.detector import Detector, step_scores  # noqa: E402
from rlguard.monitor.partition import Partition  # noqa: E402
from rlguard.monitor.scores import BASE_SCORES  # noqa: E402
from rlguard.simulators.collect import collect_clean  # noqa: E402
from rlguard.simulators.victims import load_victim  # noqa: E402


def judge(path: Path, episodes: int, seed: int) -> dict[str, Any]:
    """One partition on `episodes` fresh clean episodes of its domain's shipped victim."""
    p = Partition.load(path)
    domain = p.env_id
    batch = collect_clean(load_victim(domain), domain, episodes, seed=seed, progress=False)
    X, ep = p.layout.from_batch(batch), batch.episode
    det = Detector(p)
    halted = int(np.unique(ep[det.score_episodes(X, ep).alarm]).size)
    lo, hi = clopper_pearson(halted, episodes)
    cal = p.calibrated(p.deployed)
    present = tuple(s for s in BASE_SCORES if s in p.score_models)
    steps = step_scores(p, X, present)
    below = {s: {"p<0.01": float(np.mean(steps[s].p_value < 0.01)),
                 "p<0.001": float(np.mean(steps[s].p_value < 0.001))} for s in present}
    return {
        "file": path.name, "domain": domain, "deployed": p.deployed, "episodes": episodes,
        "seed": seed, "halted": halted, "per_100": 100.0 * halted / episodes,
        "ci95_per_100": [100.0 * lo, 100.0 * hi],
        "target_per_100": None if cal is None else 100.0 * cal.target_rate,
        "threshold_episodes": None if cal is None else cal.episodes,
        "resolved": None if cal is None else cal.resolved,
        "bound95_per_100": None if cal is None else 100.0 * cal.rate_bound,
        "p_values": below,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("partitions", nargs="*", type=Path,
                    help="partition files (default: monitor/partitions/*.npz)")
    ap.add_argument("--episodes", type=int, default=400, help="fresh clean episodes per file")
    ap.add_argument("--seed", type=int, default=77000, help="collection seed (no fit used it)")
    ap.add_argument("--json", type=Path, default=None, help="write the rows here")
    args = ap.parse_args(argv)
    paths = partition_files(ap, args.partitions, episodes=args.episodes)
    rows = [judge(p, args.episodes, args.seed) for p in tqdm(paths, desc="partitions")]
    for r in rows:
        pv = " ".join(f"{s} {v['p<0.01']:.4f}/{v['p<0.001']:.5f}" for s, v in r["p_values"].items())
        lo, hi = r["ci95_per_100"]
        print(f"{r['file']:22} {r['deployed']:22} halted {r['halted']:3}/{r['episodes']} = "
              f"{r['per_100']:.2f} [{lo:.2f}, {hi:.2f}] per 100; promised <= "
              f"{r['bound95_per_100']:.2f} (95%, {r['threshold_episodes']} episodes, resolved "
              f"{r['resolved']}); p<0.01/p<0.001: {pv}")
    write_records(args.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
