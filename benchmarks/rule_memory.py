"""Every candidate rule of the policy-independent partitions beside agents they never saw:
why a fit for any policy prefers the rule of shorter memory (`monitor.fitting.choice_key`).

For each `-any` file, every agent of the validation and test pools (`simulators.pool`; the
unseen pool is left out: it stays for the deployed detectors' own figures) plays N clean
episodes at a seed no fit, calibration or pool figure uses, and each of the file's calibrated
detectors (the same score with a per-step rule and with windows of 4, 8 and 16 steps, each at
its own threshold for the same target) scores them. Per file and detector: clean episodes
halted over all agents, the agents with a halt, and the largest episode maximum over the
threshold. Those pools steered this choice, so it is a validation figure.

    python benchmarks/rule_memory.py --episodes 100 --seed 610000 --json out/rule-memory.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.stored_figure import partition_files, write_records  # noqa: E402
from rlguard.evaluation.export import collect_episodes  # noqa: E402
from rlguard.evaluation.pool_transfer import pool_victims  # noqa: E402
from rlguard.monitor.conformal import episode_maxima  # noqa: E402
from rlguard.monitor.detector import Detector, DetectorSpec, step_scores  # noqa: E402
from rlguard.monitor.partition import Partition  # noqa: E402
from rlguard.simulators.attacks import make_attack  # noqa: E402
from rlguard.simulators.domains import get_domain  # noqa: E402

POOLS = ("validation", "test")


def judge(path: Path, episodes: int, seed: int) -> list[dict[str, Any]]:
    """One record per calibrated detector of the file, over every pool agent's episodes."""
    p = Partition.load(path)
    domain = get_domain(p.env_id).name
    detectors = [Detector(p, c.name) for c in p.detectors]
    halts = {d.name: [] for d in detectors}
    worst = {d.name: 0.0 for d in detectors}
    agents = pool_victims(domain, POOLS, seed)
    for ref in tqdm(agents, desc=path.name, leave=False):
        batch = collect_episodes(ref.load(), domain, make_attack("none", domain, seed=seed),
                                 episodes, seed, unperturbed_reset=False, env_kwargs={}).batch
        X = p.layout.from_batch(batch)
        steps = step_scores(p, X, tuple({d.spec.score for d in detectors}))  # each score once
        for det in detectors:
            verdict = det.judge(steps[det.spec.score], batch.episode)
            ratio = episode_maxima(verdict.statistic, batch.episode) / det.threshold
            halts[det.name].append(int((ratio > 1).sum()))
            worst[det.name] = max(worst[det.name], float(ratio.max()))
    rows = []
    for det in detectors:
        rows.append({
            "file": path.name, "domain": domain, "detector": det.name,
            "memory": DetectorSpec.parse(det.name).memory,
            "deployed": det.name == p.deployed, "threshold": det.threshold,
            "agents": len(agents), "clean_episodes": episodes * len(agents),
            "false_halts": int(sum(halts[det.name])),
            "agents_with_halts": int(sum(h > 0 for h in halts[det.name])),
            "worst_ratio": worst[det.name], "seed": seed, "pools": list(POOLS),
        })
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("partitions", nargs="*", type=Path,
                    help="partition files (default: monitor/partitions/*-any.npz)")
    ap.add_argument("--episodes", type=int, default=100, help="clean episodes per agent")
    ap.add_argument("--seed", type=int, default=610000,
                    help="env and agent-noise seed (no fit, calibration or pool figure uses it)")
    ap.add_argument("--json", type=Path, default=None, help="write the rows here")
    args = ap.parse_args(argv)
    paths = partition_files(ap, args.partitions, "*-any.npz", args.episodes)
    rows = [r for path in tqdm(paths, desc="partitions") for r in judge(path, args.episodes,
                                                                          args.seed)]
    for r in rows:
        print(f"{r['file']:22} {r['detector']:20} threshold {r['threshold']:7.3f} halted "
              f"{r['false_halts']:3}/{r['clean_episodes']} ({r['agents_with_halts']} of "
              f"{r['agents']} agents), worst max/threshold {r['worst_ratio']:.2f}"
              + ("  <- deployed" if r["deployed"] else ""))
    write_records(args.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
