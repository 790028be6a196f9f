"""Measure per-domain statistics of the shipped victims on clean rollouts; rewrite `domain_stats`.

Run ``python -m rlguard.simulators.attacks.stats [DOMAIN ...]`` after a victim checkpoint changes.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rlguard.simulators.attacks.base import softmax_gap
from rlguard.simulators.attacks.domain_stats import DOMAIN_STATS

STATS_FILE = Path(__file__).resolve().parent / "domain_stats.py"
STATS_SEED = 7_000
# The Q-value and strategically-timed attacks fire on about the top half of clean steps: the
# paper's fixed 1.4 and 0.3 fit its own victims' Q scales, not ours (their clean fire fractions
# are recorded too). At the top 30% neither hurts the mountain car victim (docs/attacks.md).
TRIGGER_QUANTILE = 0.5
# L-inf radius of the gradient attacks in clean-state standard deviations: one value for all.
EPSILON = {"cartpole": 0.2, "mountaincar": 0.2, "acrobot": 0.2}


def clean_states(domain: str, victim: Any, episodes: int, seed: int) -> NDArray[np.float64]:
    from rlguard.simulators.domains import make_env

    env = make_env(domain, seed=seed)
    rows: list[NDArray[np.float64]] = []
    try:
        for _ in range(episodes):
            obs, _ = env.reset()
            done = False
            while not done:
                obs = np.asarray(obs, dtype=np.float64).ravel()
                rows.append(obs)
                obs, _, terminated, truncated, _ = env.step(victim.act(obs))
                done = terminated or truncated
    finally:
        env.close()
    return np.asarray(rows)


def victim_checksum(domain: str) -> str:
    """SHA-256 (first 16 hex) of the shipped victim checkpoint the statistics were measured on."""
    import hashlib

    from rlguard.simulators.victims import default_checkpoint_path

    return hashlib.sha256(default_checkpoint_path(domain).read_bytes()).hexdigest()[:16]


def measure(domain: str, episodes: int = 30, seed: int = STATS_SEED) -> dict[str, Any]:
    from rlguard.simulators.victims import load_victim

    victim = load_victim(domain)
    states = clean_states(domain, victim, episodes, seed)
    q = np.asarray(victim.q_values(states), dtype=np.float64)
    qmax = q.max(axis=1)
    gaps = np.array([softmax_gap(row) for row in q])
    threshold = float(np.quantile(qmax, TRIGGER_QUANTILE))
    st_threshold = float(np.quantile(gaps, TRIGGER_QUANTILE))
    # The most harmful flip the set allows at each clean state: how often one exists, and the
    # mean Q it costs the victim there (the MO attacker's unit of damage, `train_mo`; the mean,
    # not the median: flips between near-equal actions, e.g. two shortest-path moves on the
    # grid, would make a median unit tiny).
    from rlguard.simulators.attacks.base import AttackConfigError, flip_losses
    from rlguard.simulators.attacks.factory import domain_context

    ctx = domain_context(domain)
    losses = np.array([flip_losses(ctx, victim, s).max() for s in states])
    flips = losses[losses > 0]
    if len(flips) == 0:
        msg = f"{domain}: no vector of the set flips the victim's action on any clean state"
        raise AttackConfigError(msg)
    stats: dict[str, Any] = {
        "clean_flip_fraction": round(float(len(flips) / len(losses)), 4),
        "flip_loss_mean": round(float(np.mean(flips)), 6),
        "state_mean": [round(float(v), 6) for v in states.mean(axis=0)],
        "state_std": [round(float(v), 6) for v in states.std(axis=0)],
        "qvalue_threshold": round(threshold, 4),
        "st_threshold": round(st_threshold, 5),
        "clean_qmax_quantiles": [
            round(float(v), 4) for v in np.quantile(qmax, [0, 0.25, 0.5, 0.75, 1])
        ],
        "clean_st_fire_fraction": round(float(np.mean(gaps > 0.3)), 4),
        "clean_q14_fire_fraction": round(float(np.mean(qmax > 1.4)), 4),
        "clean_steps": len(states),
        "victim_sha256": victim_checksum(domain),
    }
    if domain in EPSILON:
        stats["epsilon"] = EPSILON[domain]
    return stats


def write(stats: dict[str, dict[str, Any]]) -> None:
    # Laid out the way `ruff format` would, so the generated module passes the format check.
    head = STATS_FILE.read_text().split("DOMAIN_STATS", 1)[0]
    lines = ["DOMAIN_STATS: dict[str, dict[str, object]] = {"]
    for domain in sorted(stats):
        lines.append(f"    {json.dumps(domain)}: {{")
        lines += [
            f"        {json.dumps(k)}: {json.dumps(v)}," for k, v in sorted(stats[domain].items())
        ]
        lines.append("    },")
    lines.append("}")
    STATS_FILE.write_text(head + "\n".join(lines) + "\n")


def main(argv: list[str]) -> int:
    domains = argv or ["grid", "cartpole", "mountaincar", "acrobot"]
    stats = {k: dict(v) for k, v in DOMAIN_STATS.items()}
    for domain in domains:
        stats[domain] = measure(domain)
        print(domain, stats[domain])
    write(stats)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
