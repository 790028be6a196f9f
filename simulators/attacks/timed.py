"""Attacks that pick a vector of the domain's set at random, differing only in *when* they fire.

- `none`: never attacks (the clean baseline, same code path).
- `uniform` (Huang et al.): every step.
- `strategic` (Lin et al., strategically-timed): when the softmax preference gap at the true state
  exceeds `threshold` (0.3 in the paper).
- `qvalue` (Kos and Song, on action values as the paper does): when max_a Q(s, a) exceeds a
  per-domain threshold (the paper's 1.4 only fits its own Q scale; see `domain_stats`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from simulators.attacks.base import AttackContext, AttackDecision, AttackStrategy, softmax_gap

if TYPE_CHECKING:
    from simulators.victims import Victim


class NoAttack(AttackStrategy):
    name = "none"

    def decide(self, obs_true: NDArray[np.float64], victim: Victim) -> AttackDecision:
        return self._clean()


class RandomVectorAttack(AttackStrategy):
    """Base of the timed attacks: when `should_attack` holds, a uniformly drawn vector of the set."""

    def should_attack(self, obs_true: NDArray[np.float64], victim: Victim) -> bool:
        return True

    def decide(self, obs_true: NDArray[np.float64], victim: Victim) -> AttackDecision:
        if not self.should_attack(obs_true, victim):
            return self._clean()
        # Drawn only when firing, so the RNG stream depends on the trigger sequence alone.
        index = int(self.rng.integers(1, len(self.ctx.vectors) + 1))
        return self._deliver(obs_true, victim, index)


class UniformAttack(RandomVectorAttack):
    name = "uniform"


def _q(victim: Victim, obs: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.asarray(victim.q_values(np.asarray(obs, dtype=np.float64)), dtype=np.float64).ravel()


class StrategicAttack(RandomVectorAttack):
    name = "strategic"

    def __init__(self, ctx: AttackContext, seed: int | None = None, threshold: float = 0.3) -> None:
        super().__init__(ctx, seed)
        self.threshold = float(threshold)

    def should_attack(self, obs_true: NDArray[np.float64], victim: Victim) -> bool:
        return softmax_gap(_q(victim, obs_true)) > self.threshold


class QValueAttack(RandomVectorAttack):
    name = "qvalue"

    def __init__(self, ctx: AttackContext, seed: int | None = None, threshold: float = 1.4) -> None:
        super().__init__(ctx, seed)
        self.threshold = float(threshold)

    def should_attack(self, obs_true: NDArray[np.float64], victim: Victim) -> bool:
        return float(_q(victim, obs_true).max()) > self.threshold
