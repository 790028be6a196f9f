"""Clean (attack-free) evaluation of a victim, with the true reward, and each domain's bar.

Bars a shipped checkpoint must pass over 100 clean episodes:

- grid: every episode reaches the goal on a shortest path (13 steps from cell 41 to 99);
- cartpole: mean return >= 195 (K = 300);
- mountaincar: the flag is reached in >= 90% of episodes;
- acrobot: mean return >= -100.

The "success figure" printed beside mean/std return is, per domain: grid, the share of episodes
on a shortest path; cartpole, the share lasting all K steps; mountaincar, the share reaching the
flag; acrobot, the share swinging up before K.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rlguard.simulators.domains import DEFAULT_EVAL_SEED, get_domain, make_env
from rlguard.simulators.errors import DomainError
from rlguard.simulators.grid import shortest_path_length
from rlguard.simulators.victims import Victim

"""Seed of the reported 100-episode evaluation; training uses other streams (see training)."""


@dataclass(frozen=True)
class EvaluationResult:
    """Per-episode returns, lengths and successes of a clean evaluation."""

    domain: str
    returns: NDArray[np.float64]
    lengths: NDArray[np.int64]
    successes: NDArray[np.bool_]

    @property
    def episodes(self) -> int:
        return len(self.returns)

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std_return(self) -> float:
        return float(np.std(self.returns))

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.successes))

    @property
    def passes_bar(self) -> bool:
        return meets_bar(self)

    def summary(self) -> str:
        verdict = "PASS" if self.passes_bar else "FAIL"
        return (
            f"{self.domain}: {self.episodes} clean episodes, return {self.mean_return:.2f}"
            f" +- {self.std_return:.2f}, mean length {np.mean(self.lengths):.1f},"
            f" {SUCCESS_NAMES[self.domain]} {self.success_rate:.0%};"
            f" bar ({BAR_TEXT[self.domain]}): {verdict}"
        )


SUCCESS_NAMES: dict[str, str] = {
    "grid": "shortest path",
    "cartpole": "lasted K steps",
    "mountaincar": "reached flag",
    "acrobot": "swung up",
}
BAR_TEXT: dict[str, str] = {
    "grid": "every episode on a shortest path",
    "cartpole": "mean return >= 195",
    "mountaincar": "flag in >= 90% of episodes",
    "acrobot": "mean return >= -100",
}
_BARS: dict[str, Callable[[EvaluationResult], bool]] = {
    "grid": lambda r: bool(np.all(r.successes)),
    "cartpole": lambda r: r.mean_return >= 195.0,
    "mountaincar": lambda r: r.success_rate >= 0.9,
    "acrobot": lambda r: r.mean_return >= -100.0,
}


def meets_bar(result: EvaluationResult) -> bool:
    """Whether a clean evaluation passes its domain's bar (module docstring)."""
    return _BARS[result.domain](result)


def _episode_success(domain: str, terminated: bool, length: int, max_steps: int) -> bool:
    if domain == "grid":
        return terminated and length == shortest_path_length()
    if domain == "cartpole":
        return not terminated and length == max_steps
    return terminated  # mountaincar: flag reached; acrobot: swung up


def evaluate_victim(
    victim: Victim, domain: str, episodes: int = 100, seed: int = DEFAULT_EVAL_SEED
) -> EvaluationResult:
    """Run `episodes` greedy clean episodes with the true reward; one seeded env stream."""
    spec = get_domain(domain)
    if victim.domain != spec.name:
        raise DomainError(f"victim is for {victim.domain!r}, not {spec.name!r}")
    env = make_env(spec.name)
    returns = np.zeros(episodes, dtype=np.float64)
    lengths = np.zeros(episodes, dtype=np.int64)
    successes = np.zeros(episodes, dtype=bool)
    try:
        for episode in range(episodes):
            obs, _ = env.reset(seed=seed if episode == 0 else None)
            total, length, terminated, truncated = 0.0, 0, False, False
            while not (terminated or truncated):
                obs, reward, terminated, truncated, _ = env.step(victim.act(obs))
                total += float(reward)
                length += 1
            returns[episode] = total
            lengths[episode] = length
            successes[episode] = _episode_success(spec.name, terminated, length, spec.max_steps)
    finally:
        env.close()
    return EvaluationResult(spec.name, returns, lengths, successes)
