"""Small hand-built victims satisfying the `Victim` protocol, for the attack tests."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import nn


class FunctionVictim:
    """Q-values given by a function of the observation (hand-set Q for trigger tests)."""

    def __init__(
        self, domain: str, n_actions: int, q: Callable[[NDArray[np.float64]], ArrayLike]
    ) -> None:
        self.domain = domain
        self.n_actions = n_actions
        self._q = q

    def q_values(self, obs: ArrayLike) -> NDArray[np.float64]:
        array = np.asarray(obs, dtype=np.float64)
        if array.ndim == 2:
            return np.stack([np.asarray(self._q(row), dtype=np.float64) for row in array])
        return np.asarray(self._q(array), dtype=np.float64)

    def act(self, obs: ArrayLike) -> int:
        return int(np.argmax(self.q_values(obs)))


class TorchVictim:
    """A victim around any torch module mapping (N, state_dim) to (N, n_actions)."""

    def __init__(self, domain: str, network: nn.Module) -> None:
        self.domain = domain
        self.network = network.eval()
        with torch.no_grad():
            first = next(m for m in network.modules() if isinstance(m, nn.Linear))
            self.n_actions = int(network(torch.zeros(1, first.in_features)).shape[1])

    def q_values_torch(self, obs: torch.Tensor) -> torch.Tensor:
        return self.network(obs.to(torch.float32))

    def q_values(self, obs: ArrayLike) -> NDArray[np.float64]:
        array = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        with torch.no_grad():
            return (
                self.network(array.reshape(-1, array.shape[-1]))
                .numpy()
                .astype(np.float64)
                .reshape(*array.shape[:-1], -1)
            )

    def act(self, obs: ArrayLike) -> int:
        return int(np.argmax(self.q_values(obs)))


def tiny_mlp(state_dim: int, n_actions: int, seed: int = 0, hidden: int = 16) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(state_dim, hidden), nn.Tanh(), nn.Linear(hidden, n_actions))
