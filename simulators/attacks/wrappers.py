"""Attacks as a gymnasium wrapper, for fast in-process runs without the bus.

`AttackedEnv` follows the attacker-proxy's order exactly, using the same pure helpers, so a run
with it and a step-by-step proxy loop agree for the same seeds:

1. the env yields a true observation s' (from `reset` or `step`);
2. `decision = strategy.decide(s', victim)` (on every observation, terminal ones included);
3. the victim is given `perceive(s', decision)` and `perceived_reward(r, decision)`;
4. on the next `step(a)`, the env executes `executed_action(a, decision)`.

`info["attack"]` holds the decision (the ground truth), `info["obs_true"]` the true observation,
`info["reward_true"]` the true reward and `info["executed_action"]` the action actually executed.
The strategy gets `reset(None)` at every env reset: seed it with `make_attack(seed=...)` or
`strategy.reset(seed)` before the run.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from rlguard.simulators.attacks.base import (
    AttackDecision,
    AttackStrategy,
    executed_action,
    no_attack,
    perceive,
    perceived_reward,
)

if TYPE_CHECKING:
    from rlguard.simulators.victims import Victim


class AttackedEnv(gym.Wrapper):
    """Perturbs what the victim perceives (state, reward) or the action the env executes."""

    def __init__(self, env: gym.Env, strategy: AttackStrategy, victim: Victim) -> None:
        super().__init__(env)
        self.strategy = strategy
        self.victim = victim
        shape = env.observation_space.shape
        self._state_dim = int(np.prod(shape)) if shape else 1
        self.last_decision: AttackDecision = no_attack(self._state_dim)

    def _observe(self, obs: Any, info: dict[str, Any]) -> NDArray[np.float64]:
        obs_true = np.asarray(obs, dtype=np.float64).ravel()
        self.last_decision = self.strategy.decide(obs_true, self.victim)
        info["attack"] = self.last_decision
        info["obs_true"] = obs_true
        return perceive(obs_true, self.last_decision)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self.strategy.reset(None)
        info = dict(info)
        return self._observe(obs, info), info

    def step(
        self, action: Any
    ) -> tuple[NDArray[np.float64], SupportsFloat, bool, bool, dict[str, Any]]:
        a = executed_action(int(action), self.last_decision)
        obs, reward, terminated, truncated, info = self.env.step(a)
        info = dict(info)
        info["executed_action"] = a
        info["reward_true"] = float(reward)
        # The victim's own action (not a swapped one) is what the monitor sees.
        self.strategy.see_transition(int(action), float(reward))
        perceived = self._observe(obs, info)
        return (
            perceived,
            perceived_reward(float(reward), self.last_decision),
            terminated,
            truncated,
            info,
        )
