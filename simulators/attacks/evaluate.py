"""In-process runs of a victim under an attack (through `AttackedEnv`), for the attack table."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from simulators.attacks.base import AttackStrategy, make_attack
from simulators.attacks.wrappers import AttackedEnv

TABLE_ATTACKS: tuple[str, ...] = (
    "uniform",
    "strategic",
    "qvalue",
    "mo-0.2",
    "mo-0.7",
    "fgsm",
    "pgd",
)
TABLE_SEED = 20_000  # env and attack seeds of the table (clean and attacked runs share env seeds)


@dataclass(frozen=True)
class RunResult:
    returns: list[float]  # true env return per episode
    steps: int
    attacked_steps: int
    episodes: int

    @property
    def mean_length(self) -> float:
        return self.steps / max(self.episodes, 1)

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def attacked_fraction(self) -> float:
        return self.attacked_steps / max(self.steps, 1)


def run(domain: str, strategy: AttackStrategy, victim: Any, episodes: int, seed: int) -> RunResult:
    """`episodes` episodes of `victim` under `strategy`; returns count the TRUE reward."""
    from simulators.domains import make_env

    env = AttackedEnv(make_env(domain, seed=seed), strategy, victim)
    returns: list[float] = []
    steps = attacked = 0
    try:
        for _ in range(episodes):
            obs, info = env.reset()
            total, done = 0.0, False
            while not done:
                # Ground truth counts the decisions the victim acted on (not the final obs).
                attacked += int(info["attack"].attacked)
                obs, _, terminated, truncated, info = env.step(victim.act(obs))
                total += info["reward_true"]
                steps += 1
                done = terminated or truncated
            returns.append(total)
    finally:
        env.close()
    return RunResult(returns, steps, attacked, episodes)


def attack_table(
    domains: list[str],
    attacks: list[str],
    episodes: int,
    seed: int = TABLE_SEED,
    progress: Any = None,
) -> list[dict[str, Any]]:
    """Flat records {domain, attack, episodes, clean_return, attacked_return, attacked_fraction};
    `progress(record, clean, attacked)` is called after each (with the two `RunResult`s)."""
    from simulators.victims import load_victim

    records: list[dict[str, Any]] = []
    for domain in domains:
        victim = load_victim(domain)
        clean = run(domain, make_attack("none", domain, seed=seed), victim, episodes, seed)
        for name in attacks:
            if name in ("fgsm", "pgd") and domain == "grid":
                continue  # tabular victim: no gradient (make_attack refuses; see docs)
            strategy = make_attack(name, domain, seed=seed, victim=victim)
            res = run(domain, strategy, victim, episodes, seed)
            records.append(
                {
                    "domain": domain,
                    "attack": name,
                    "episodes": episodes,
                    "clean_return": round(clean.mean_return, 3),
                    "attacked_return": round(res.mean_return, 3),
                    "attacked_fraction": round(res.attacked_fraction, 4),
                }
            )
            if progress is not None:
                progress(records[-1], clean, res)
    return records
