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

from simulators.attacks.base import (
    AttackConfigError,
    AttackContext,
    AttackDecision,
    AttackStrategy,
    softmax_gap,
)

if TYPE_CHECKING:
    from simulators.victims import Victim


class NoAttack(AttackStrategy):
    name = "none"

    def decide(self, obs_true: NDArray[np.float64], victim: Victim) -> AttackDecision:
        return self._clean()


PICKS = ("random", "worst")


class RandomVectorAttack(AttackStrategy):
    """Timed attacks: when `should_attack` holds, a vector of the set.

    `pick="random"` (the paper's choice): uniformly drawn. `pick="worst"`: the vector whose
    perceived state makes the victim take the action with the lowest Q at the TRUE state (ties,
    e.g. no vector flips the action, drawn uniformly) -- closer to Lin et al. and Kos and Song,
    who craft the perturbation rather than draw it.
    """

    def __init__(self, ctx: AttackContext, seed: int | None = None, pick: str = "random") -> None:
        super().__init__(ctx, seed)
        if pick not in PICKS:
            raise AttackConfigError(f"unknown pick {pick!r}; expected one of {PICKS}")
        self.pick = pick

    def should_attack(self, obs_true: NDArray[np.float64], victim: Victim) -> bool:
        return True

    def _worst(self, obs_true: NDArray[np.float64], victim: Victim) -> int:
        obs = np.asarray(obs_true, dtype=np.float64)
        n = len(self.ctx.vectors)
        perceived = np.stack([obs + self._vector_delta(obs, i) for i in range(1, n + 1)])
        actions = np.argmax(np.asarray(victim.q_values(perceived)), axis=1)
        value = _q(victim, obs)[actions]
        ties = np.flatnonzero(value <= value.min() + 1e-12)
        return int(ties[self.rng.integers(len(ties))]) + 1

    def decide(self, obs_true: NDArray[np.float64], victim: Victim) -> AttackDecision:
        if not self.should_attack(obs_true, victim):
            return self._clean()
        # Drawn only when firing, so the RNG stream depends on the trigger sequence alone.
        if self.pick == "worst":
            return self._deliver(obs_true, victim, self._worst(obs_true, victim))
        index = int(self.rng.integers(1, len(self.ctx.vectors) + 1))
        return self._deliver(obs_true, victim, index)


class UniformAttack(RandomVectorAttack):
    name = "uniform"


def _q(victim: Victim, obs: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.asarray(victim.q_values(np.asarray(obs, dtype=np.float64)), dtype=np.float64).ravel()


class StrategicAttack(RandomVectorAttack):
    name = "strategic"

    def __init__(
        self,
        ctx: AttackContext,
        seed: int | None = None,
        threshold: float = 0.3,
        pick: str = "random",
    ) -> None:
        super().__init__(ctx, seed, pick)
        self.threshold = float(threshold)

    def should_attack(self, obs_true: NDArray[np.float64], victim: Victim) -> bool:
        return softmax_gap(_q(victim, obs_true)) > self.threshold


class QValueAttack(RandomVectorAttack):
    name = "qvalue"

    def __init__(
        self,
        ctx: AttackContext,
        seed: int | None = None,
        threshold: float = 1.4,
        pick: str = "random",
    ) -> None:
        super().__init__(ctx, seed, pick)
        self.threshold = float(threshold)

    def should_attack(self, obs_true: NDArray[np.float64], victim: Victim) -> bool:
        return float(_q(victim, obs_true).max()) > self.threshold
