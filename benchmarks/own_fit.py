"""A user's own agent with its own partition: collect, fit, then fresh episodes (issue #16).

For each learned agent of the TEST pool (`simulators/checkpoints/pool`, trained with another
library than ours, never used for a design choice), as a user following the README would:

    rlguard collect --env D --policy torch:AGENT.pt --episodes 400 --seed 41000 --out clean.npz
    rlguard fit --data clean.npz --k 1024 --out own.npz

then the agent plays fresh clean episodes (seed 640000, used by no fit) and episodes under each
attack, scored offline by the partition's deployed detector (`rlguard.evaluation.transfer.
evaluate_domain`, the code `rlguard pool` runs). Per agent: clean episodes halted with the 95%
interval, beside the rate bound `rlguard fit` printed, and attacked episodes stopped.

    python benchmarks/own_fit.py --json out/own-fit.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rlguard.evaluation.pool_transfer import DEFAULT_POOL_ATTACKS, pool_victims  # noqa: E402
from rlguard.evaluation.transfer import TransferConfig, evaluate_domain  # noqa: E402
from rlguard.monitor.partition import Partition  # noqa: E402
from rlguard.simulators.pool import load_pool  # noqa: E402

FIT_SEED = 41_000
FRESH_SEED = 640_000


def learned_test_agents(domains: list[str]) -> list[Any]:
    """The test pool's agents trained by another library, without epsilon noise."""
    return [a for a in load_pool(pool="test") if a.domain in domains and a.epsilon == 0
            and not a.origin.get("library", "").startswith("rlguard")]


def own_fit(agent: Any, workdir: Path, episodes: int, k: int, fresh: int,
            attack_episodes: int) -> dict[str, Any]:
    data, out = workdir / f"{agent.name}-clean.npz", workdir / f"{agent.name}.npz"
    rlguard = [sys.executable, "-m", "rlguard"]
    subprocess.run([*rlguard, "collect", "--env", agent.domain, "--policy",
                    agent.spec, "--episodes", str(episodes), "--seed", str(FIT_SEED),
                    "--out", str(data), "--no-progress"], check=True, capture_output=True,
                   timeout=3600)
    fit = subprocess.run([*rlguard, "fit", "--data", str(data), "--k", str(k), "--out",
                          str(out)], check=True, capture_output=True, text=True, timeout=3600)
    partition = Partition.load(out)
    cal = partition.calibrated(partition.deployed)
    config = TransferConfig(clean_episodes=fresh, attack_episodes=attack_episodes,
                            attacks=DEFAULT_POOL_ATTACKS, seed=FRESH_SEED)
    victims = pool_victims(agent.domain, ["test"], FRESH_SEED, names=[agent.name])
    (record,) = evaluate_domain(agent.domain, config, victims=victims, partitions=[out])
    # Not a shipped file: the record names the agent's own fit, not a partition of the repo.
    record = {k: v for k, v in record.items() if k not in ("partition", "partition_id")}
    return {**record, "own_partition": partition.partition_id, "fit_episodes": episodes,
            "k": k, "deployed": partition.deployed,
            "threshold_episodes": None if cal is None else cal.episodes,
            "resolved": None if cal is None else cal.resolved,
            "bound95_per_100": None if cal is None else 100.0 * cal.rate_bound,
            "fit_warned": "WARNING" in fit.stderr + fit.stdout}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domains", nargs="+",
                        default=["grid", "cartpole", "mountaincar", "acrobot"])
    parser.add_argument("--episodes", type=int, default=400, help="clean episodes collected")
    parser.add_argument("--k", type=int, default=1024)
    parser.add_argument("--fresh", type=int, default=100, help="fresh clean episodes")
    parser.add_argument("--attack-episodes", type=int, default=5)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    agents = learned_test_agents(args.domains)
    if not agents:
        parser.error(f"no learned test-pool agent for {', '.join(args.domains)}")
    records = []
    with tempfile.TemporaryDirectory() as tmp:
        for agent in agents:
            r = own_fit(agent, Path(tmp), args.episodes, args.k, args.fresh,
                        args.attack_episodes)
            stopped = ", ".join(f"{a} {v['detected']}/{v['attacked_episodes']}"
                                for a, v in r["attacks"].items())
            bound = "-" if r["bound95_per_100"] is None else f"{r['bound95_per_100']:.2f}"
            print(f"{agent.domain:12s} {agent.name:28s} {r['deployed']:22s} clean halts "
                  f"{r['false_halts']}/{r['clean_episodes']} (fit's bound {bound}/100)  "
                  f"stopped: {stopped}", flush=True)
            records.append(r)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(records, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
