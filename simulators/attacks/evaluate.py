"""In-process runs of a victim under an attack (through `AttackedEnv`), for the attack table."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from rlguard.simulators.attacks.base import AttackStrategy, make_attack
from rlguard.simulators.attacks.wrappers import AttackedEnv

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
# An attack hurts when the mean paired return drop exceeds this many standard errors.
HURT_Z = 2.0
# Domains whose episode ends early only at the goal: their return is capped at reaching it.
GOAL_DOMAINS: tuple[str, ...] = ("grid",)


@dataclass(frozen=True)
class RunResult:
    returns: list[float]  # true env return per episode
    lengths: list[int]  # steps per episode
    terminated: list[bool]  # the episode ended before K (goal, or cart-pole's fall)
    attacked_steps: int

    @property
    def episodes(self) -> int:
        return len(self.returns)

    @property
    def steps(self) -> int:
        return int(sum(self.lengths))

    @property
    def mean_length(self) -> float:
        return self.steps / max(self.episodes, 1)

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def attacked_fraction(self) -> float:
        return self.attacked_steps / max(self.steps, 1)

    @property
    def terminated_fraction(self) -> float:
        return float(np.mean(self.terminated))

    @property
    def steps_to_goal(self) -> float | None:
        """Mean steps of the episodes that ended early (at the goal); None if none did."""
        reached = [n for n, done in zip(self.lengths, self.terminated, strict=True) if done]
        return float(np.mean(reached)) if reached else None


def run(domain: str, strategy: AttackStrategy, victim: Any, episodes: int, seed: int) -> RunResult:
    """`episodes` episodes of `victim` under `strategy`; returns count the TRUE reward."""
    from rlguard.simulators.domains import make_env

    env = AttackedEnv(make_env(domain, seed=seed), strategy, victim)
    returns: list[float] = []
    lengths: list[int] = []
    ended: list[bool] = []
    attacked = 0
    try:
        for _ in range(episodes):
            obs, info = env.reset()
            total, steps, terminated, truncated = 0.0, 0, False, False
            while not (terminated or truncated):
                # Ground truth counts the decisions the victim acted on (not the final obs).
                attacked += int(info["attack"].attacked)
                obs, _, terminated, truncated, info = env.step(victim.act(obs))
                total += info["reward_true"]
                steps += 1
            returns.append(total)
            lengths.append(steps)
            ended.append(bool(terminated))
    finally:
        env.close()
    return RunResult(returns, lengths, ended, attacked)


def compare(domain: str, attack: str, clean: RunResult, res: RunResult) -> dict[str, Any]:
    """One table record. Episodes are paired: clean and attacked runs share env seeds, so
    episode i starts from the same state in both; the drop's standard error is the paired one."""
    drop = np.asarray(clean.returns) - np.asarray(res.returns)
    se = float(drop.std(ddof=1) / np.sqrt(len(drop))) if len(drop) > 1 else float("nan")
    record: dict[str, Any] = {
        "domain": domain,
        "attack": attack,
        "episodes": res.episodes,
        "clean_return": round(clean.mean_return, 3),
        "attacked_return": round(res.mean_return, 3),
        "attacked_fraction": round(res.attacked_fraction, 4),
        "clean_return_std": round(float(np.std(clean.returns)), 3),
        "return_drop": round(float(drop.mean()), 3),
        "return_drop_se": None if np.isnan(se) else round(se, 3),
        "hurts": bool(drop.mean() > 0 and not np.isnan(se) and drop.mean() > HURT_Z * se),
        "clean_length": round(clean.mean_length, 2),
        "attacked_length": round(res.mean_length, 2),
    }
    if domain in GOAL_DOMAINS:
        for prefix, result in (("clean", clean), ("attacked", res)):
            to_goal = result.steps_to_goal
            record[f"{prefix}_goal_fraction"] = round(result.terminated_fraction, 4)
            record[f"{prefix}_steps_to_goal"] = None if to_goal is None else round(to_goal, 2)
    return record


def attack_table(
    domains: list[str],
    attacks: list[str],
    episodes: int,
    seed: int = TABLE_SEED,
    progress: Any = None,
) -> list[dict[str, Any]]:
    """Flat records (see `compare`), one per domain and attack; `progress(record)` is called
    after each."""
    from rlguard.simulators.victims import load_victim

    records: list[dict[str, Any]] = []
    for domain in domains:
        victim = load_victim(domain)
        clean = run(domain, make_attack("none", domain, seed=seed), victim, episodes, seed)
        for name in attacks:
            if name in ("fgsm", "pgd") and domain == "grid":
                continue  # tabular victim: no gradient (make_attack refuses; see docs)
            strategy = make_attack(name, domain, seed=seed, victim=victim)
            res = run(domain, strategy, victim, episodes, seed)
            records.append(compare(domain, name, clean, res))
            if progress is not None:
                progress(records[-1])
    return records


def steps_cell(r: dict[str, Any]) -> str:
    """Mean episode length clean -> attacked; for a goal domain, steps to the goal of the
    episodes that reach it and the fraction that do."""
    if r["domain"] in GOAL_DOMAINS:
        return (f"{_num(r['clean_steps_to_goal'], 1)} -> {_num(r['attacked_steps_to_goal'], 1)} "
                f"({r['clean_goal_fraction']:.0%} -> {r['attacked_goal_fraction']:.0%})")
    return f"{r['clean_length']:.1f} -> {r['attacked_length']:.1f}"


def drop_cell(r: dict[str, Any]) -> str:
    return f"{r['return_drop']:.2f} +- {_num(r['return_drop_se'], 2)}"


TABLE_HEADER = ("| domain | attack | clean return | attacked return | drop +- se | hurts "
                "| fraction attacked | steps/episode (grid: to goal, goal reached) |\n"
                "| --- | --- | ---: | ---: | ---: | --- | ---: | --- |")


def markdown_table(records: list[dict[str, Any]]) -> str:
    """The docs' table: clean -> attacked return with the paired drop, fraction attacked."""
    lines = [TABLE_HEADER]
    for r in records:
        lines.append(
            f"| {r['domain']} | {r['attack']} | {r['clean_return']:.2f} "
            f"| {r['attacked_return']:.2f} | {drop_cell(r)} | {'yes' if r['hurts'] else 'no'} "
            f"| {r['attacked_fraction']:.3f} | {steps_cell(r)} |"
        )
    return "\n".join(lines) + "\n"


def _num(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"
