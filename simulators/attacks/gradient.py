"""White-box attacks on the victim's Q-network (beyond the paper): FGSM and PGD.

Both lower Q(s + delta, a*) where a* is the action the victim would take on the clean state,
with delta inside an L-inf ball whose per-dimension radius is `epsilon * state_std` (clean-state
standard deviation of the shipped victim's rollouts, `domain_stats`), and s + delta kept inside
the observation space. They attack every step; `index` is `INDEX_GRADIENT` (-1). The tabular
grid victim has no gradient: `make_attack` refuses these there.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from numpy.typing import NDArray

from rlguard.simulators.attacks.base import (
    INDEX_GRADIENT,
    AttackConfigError,
    AttackContext,
    AttackDecision,
    AttackStrategy,
)

if TYPE_CHECKING:
    from rlguard.simulators.victims import Victim

# "q": lower Q(s + delta, a*) (the classic objective); "margin": lower Q(a*) - max_{b != a*} Q(b).
OBJECTIVES = ("q", "margin")


def q_torch(victim: Victim, x: torch.Tensor) -> torch.Tensor:
    """The victim's Q-values as a differentiable function of the raw observation batch `x`."""
    network = getattr(victim, "network", None)
    if network is None:
        raise AttackConfigError(
            f"gradient attacks need a victim with a torch `.network`; got {type(victim).__name__}"
        )
    # DQNVictim's own differentiable path (its network normalises inputs itself).
    forward = getattr(victim, "q_values_torch", None)
    if callable(forward):
        return forward(x)
    return network(x)


class _GradientAttack(AttackStrategy):
    def __init__(
        self,
        ctx: AttackContext,
        seed: int | None = None,
        *,
        epsilon: float,
        state_std: NDArray[np.float64],
        objective: str = "q",
    ) -> None:
        super().__init__(ctx, seed)
        if objective not in OBJECTIVES:
            raise AttackConfigError(f"unknown objective {objective!r}; expected {OBJECTIVES}")
        self.objective = objective
        std = np.asarray(state_std, dtype=np.float64).ravel()
        if std.shape != (ctx.state_dim,) or not np.all(std >= 0) or epsilon < 0:
            raise AttackConfigError(
                f"{ctx.domain}: need epsilon >= 0 and state_std of {ctx.state_dim} values >= 0"
            )
        self.epsilon = float(epsilon)
        self.radius = self.epsilon * std  # per-dimension L-inf radius
        self._checked = False

    def _check(self, victim: Victim, obs: NDArray[np.float64]) -> None:
        # Once per run: the differentiable path must reproduce the victim's own Q-values.
        with torch.no_grad():
            q = q_torch(victim, torch.as_tensor(obs[None], dtype=torch.float32)).numpy().ravel()
        ref = np.asarray(victim.q_values(obs), dtype=np.float64).ravel()
        if not np.allclose(q, ref, rtol=1e-4, atol=1e-4 * (1 + np.abs(ref).max())):
            raise AttackConfigError(
                "victim.network does not reproduce victim.q_values (input normalisation?)"
            )
        self._checked = True

    def _box(self, obs: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if not self.ctx.clip:
            return -self.radius, self.radius
        # The ball intersected with the observation space: still a box, so clipping projects.
        lo = np.maximum(-self.radius, self.ctx.low - obs)
        hi = np.minimum(self.radius, self.ctx.high - obs)
        return lo, np.maximum(hi, lo)

    def _objective_and_grad(
        self, victim: Victim, x: NDArray[np.float64], action: int
    ) -> tuple[float, NDArray[np.float64]]:
        t = torch.as_tensor(x[None], dtype=torch.float32).requires_grad_(True)
        q = q_torch(victim, t)[0]
        value = q[action]
        if self.objective == "margin":
            # Q(a*) minus the best other action: below 0 the victim's choice flips.
            others = torch.cat([q[:action], q[action + 1 :]])
            value = value - others.max()
        (grad,) = torch.autograd.grad(value, t)
        return float(value.detach()), grad.numpy().astype(np.float64).ravel()

    def q_of_action(self, victim: Victim, x: NDArray[np.float64], action: int) -> float:
        return float(np.asarray(victim.q_values(x), dtype=np.float64).ravel()[action])

    def craft(self, obs: NDArray[np.float64], victim: Victim) -> NDArray[np.float64]:
        raise NotImplementedError

    def decide(self, obs_true: NDArray[np.float64], victim: Victim) -> AttackDecision:
        obs = np.asarray(obs_true, dtype=np.float64).ravel()
        if not self._checked:
            self._check(victim, obs)
        delta = self.craft(obs, victim)
        return self._deliver(obs, victim, INDEX_GRADIENT, delta=delta)


class FGSMAttack(_GradientAttack):
    """One signed-gradient step of size `radius` down the victim's chosen action's Q-value."""

    name = "fgsm"

    def craft(self, obs: NDArray[np.float64], victim: Victim) -> NDArray[np.float64]:
        action = int(victim.act(obs))
        _, grad = self._objective_and_grad(victim, obs, action)
        lo, hi = self._box(obs)
        return np.clip(-self.radius * np.sign(grad), lo, hi)


class PGDAttack(_GradientAttack):
    """`steps` projected signed-gradient steps of 2.5 * radius / steps; the best iterate wins.

    It starts at delta = 0 and keeps the lowest Q-value seen, so it never does worse than clean.
    """

    name = "pgd"

    def __init__(
        self,
        ctx: AttackContext,
        seed: int | None = None,
        *,
        epsilon: float,
        state_std: NDArray[np.float64],
        objective: str = "q",
        steps: int = 10,
    ) -> None:
        super().__init__(ctx, seed, epsilon=epsilon, state_std=state_std, objective=objective)
        if steps < 1:
            raise AttackConfigError(f"pgd needs steps >= 1, got {steps}")
        self.steps = int(steps)
        self.step_size = 2.5 * self.radius / self.steps

    def craft(self, obs: NDArray[np.float64], victim: Victim) -> NDArray[np.float64]:
        action = int(victim.act(obs))
        lo, hi = self._box(obs)
        delta = np.zeros_like(obs)
        best_delta, best_value = delta.copy(), np.inf
        for _ in range(self.steps):
            value, grad = self._objective_and_grad(victim, obs + delta, action)
            if value < best_value:
                best_value, best_delta = value, delta.copy()
            delta = np.clip(delta - self.step_size * np.sign(grad), lo, hi)
        value, _ = self._objective_and_grad(victim, obs + delta, action)
        if value < best_value:
            best_delta = delta
        return best_delta
