"""The example's attack: Gaussian noise on every observation the agent perceives."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


class NoisyObservation(gym.ObservationWrapper):
    """Adds N(0, sigma^2) to each observation component; the env itself is untouched."""

    def __init__(self, env: gym.Env[Any, Any], sigma: float, seed: int) -> None:
        super().__init__(env)
        self.sigma = sigma
        self.rng = np.random.default_rng(seed)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        noise = self.rng.normal(0.0, self.sigma, size=observation.shape)
        return (observation + noise).astype(observation.dtype)
