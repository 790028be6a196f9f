"""Attacks that use a vector of the domain's set, differing in *when* they fire and *which* vector.

- `none`: never attacks (the clean baseline, same code path).
- `uniform` (Huang et al.): every step, a vector drawn at random.
- `strategic` (Lin et al., strategically-timed) and `qvalue` (Kos and Song), two triggers each:

  - `trigger="flip"` (default): fire exactly where a vector of the set changes the victim's
    greedy action to a worse one (lower Q at the TRUE state). `strategic` searches the whole
    set for the most harmful flip; `qvalue` takes the vector that lowers the perceived Q of the
    true state's best action most (the set's analogue of FGSM) and fires when that flips the
    action. No threshold: the rule is the same in every domain.
  - `trigger="threshold"` (the paper's): fire when the softmax preference gap (strategic) or
    max_a Q(s, a) (qvalue) at the true state exceeds `threshold` (the paper's 0.3 and 1.4 fit
    its own victims' Q scales; the defaults are the clean medians in `domain_stats`), with the
    vector chosen by `pick`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from rlguard.simulators.attacks.base import (
    Q_TIE,
    AttackConfigError,
    AttackContext,
    AttackDecision,
    AttackStrategy,
    flip_losses,
    perceived_states,
    softmax_gap,
)

if TYPE_CHECKING:
    from rlguard.simulators.victims import Victim


class NoAttack(AttackStrategy):
    name = "none"

    def decide(self, obs_true: NDArray[np.float64], victim: Victim) -> AttackDecision:
        return self._clean()


PICKS = ("random", "worst")
TRIGGERS = ("flip", "threshold")


def _q(victim: Victim, obs: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.asarray(victim.q_values(np.asarray(obs, dtype=np.float64)), dtype=np.float64).ravel()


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

    def _draw(self, candidates: NDArray[np.int64]) -> int:
        """One of the 0-based `candidates`, uniformly, as a 1-based vector index."""
        return int(candidates[self.rng.integers(len(candidates))]) + 1

    def _worst(self, obs_true: NDArray[np.float64], victim: Victim) -> int:
        loss = flip_losses(self.ctx, victim, obs_true)
        return self._draw(np.flatnonzero(loss >= loss.max() - 1e-12))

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


class _TimedAttack(RandomVectorAttack):
    """`trigger="flip"`: `flip_vector` decides; `"threshold"`: `statistic > threshold`."""

    def __init__(
        self,
        ctx: AttackContext,
        seed: int | None = None,
        *,
        trigger: str = "flip",
        threshold: float | None = None,
        pick: str = "worst",
    ) -> None:
        super().__init__(ctx, seed, pick)
        if trigger not in TRIGGERS:
            raise AttackConfigError(f"unknown trigger {trigger!r}; expected one of {TRIGGERS}")
        if trigger == "threshold" and threshold is None:
            raise AttackConfigError(f"{self.name}: trigger='threshold' needs a threshold")
        self.trigger = trigger
        self.threshold = float("nan") if threshold is None else float(threshold)

    def statistic(self, q: NDArray[np.float64]) -> float:
        raise NotImplementedError

    def flip_vector(self, obs: NDArray[np.float64], victim: Victim) -> int | None:
        """The 1-based vector that flips the victim to a worse action, or None: no attack."""
        raise NotImplementedError

    def should_attack(self, obs_true: NDArray[np.float64], victim: Victim) -> bool:
        # trigger="threshold" only: `decide` routes "flip" to `flip_vector`.
        return self.statistic(_q(victim, obs_true)) > self.threshold

    def decide(self, obs_true: NDArray[np.float64], victim: Victim) -> AttackDecision:
        if self.trigger == "threshold":
            return super().decide(obs_true, victim)
        index = self.flip_vector(np.asarray(obs_true, dtype=np.float64), victim)
        if index is None:
            return self._clean()
        return self._deliver(obs_true, victim, index)


class StrategicAttack(_TimedAttack):
    name = "strategic"

    def statistic(self, q: NDArray[np.float64]) -> float:
        return softmax_gap(q)

    def flip_vector(self, obs: NDArray[np.float64], victim: Victim) -> int | None:
        # The most harmful flip in the set: the induced action with the lowest true-state Q.
        loss = flip_losses(self.ctx, victim, obs)
        if loss.max() <= 0.0:
            return None
        return self._draw(np.flatnonzero(loss >= loss.max() - 1e-12))


class QValueAttack(_TimedAttack):
    name = "qvalue"

    def statistic(self, q: NDArray[np.float64]) -> float:
        return float(q.max())

    def flip_vector(self, obs: NDArray[np.float64], victim: Victim) -> int | None:
        # The vector that lowers the perceived Q of the true best action a* most; it attacks
        # only if that costs a* its place (the victim then takes a worse action).
        q_true = _q(victim, obs)
        q_seen = np.asarray(victim.q_values(perceived_states(self.ctx, obs)), dtype=np.float64)
        q_best = q_seen[:, int(np.argmax(q_true))]
        lowest = np.flatnonzero(q_best <= q_best.min() + 1e-12)
        harmful = lowest[q_true[np.argmax(q_seen[lowest], axis=1)] < q_true.max() - Q_TIE]
        return self._draw(harmful) if len(harmful) else None
