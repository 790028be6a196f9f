"""Hand-written controllers: victims of another kind than the learned ones, for evaluation only.

Each is greedy over a preference vector, which it exposes as its `q_values`, so every attack
that reads a victim's action values (the flip losses of MO, the strategic and Q-value triggers)
runs against it unchanged. None of them is used to fit a partition: they stand for an agent
that was neither fitted on nor trained like the shipped victims (`rlguard transfer --victim
heuristic`).

- grid: walk towards the goal (9, 9) along the axis with more cells left (a staircase path).
- cartpole: push the cart towards where the pole falls, theta + 0.5 theta_dot.
- mountaincar: push in the direction of the velocity (pump energy), left when at rest.
- acrobot: torque in the direction of the second joint's angular velocity.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rlguard.simulators.domains import get_domain
from rlguard.simulators.errors import CheckpointError
from rlguard.simulators.grid import GRID_SIZE

HEURISTIC = "heuristic"
"""The name that selects a domain's hand-written controller where a checkpoint path goes."""

Preference = Callable[[NDArray[np.float64]], NDArray[np.float64]]


def _grid(obs: NDArray[np.float64]) -> NDArray[np.float64]:
    left_x = (GRID_SIZE - 1) - obs[:, 0]
    left_y = (GRID_SIZE - 1) - obs[:, 1]
    # actions: up, down, left, right; going back is always worse than any forward move
    return np.stack([-left_y - 1, left_y, -left_x - 1, left_x], axis=1)


def _cartpole(obs: NDArray[np.float64]) -> NDArray[np.float64]:
    u = obs[:, 2] + 0.5 * obs[:, 3]
    return np.stack([-u, u], axis=1)


def _mountaincar(obs: NDArray[np.float64]) -> NDArray[np.float64]:
    v = obs[:, 1]
    return np.stack([-v + 1e-9, np.zeros_like(v), v], axis=1)  # at rest: push left


def _acrobot(obs: NDArray[np.float64]) -> NDArray[np.float64]:
    w2 = obs[:, 5]
    return np.stack([-w2 + 1e-9, np.zeros_like(w2), w2], axis=1)


PREFERENCES: dict[str, Preference] = {
    "grid": _grid,
    "cartpole": _cartpole,
    "mountaincar": _mountaincar,
    "acrobot": _acrobot,
}


@dataclass
class HeuristicVictim:
    """A domain's hand-written controller, with the `Victim` interface."""

    domain: str
    n_actions: int
    preference: Preference

    def q_values(self, obs: ArrayLike) -> NDArray[np.float64]:
        arr = np.asarray(obs, dtype=np.float64)
        q = self.preference(np.atleast_2d(arr))
        return q[0] if arr.ndim == 1 else q

    def act(self, obs: ArrayLike) -> int:
        return int(np.argmax(self.q_values(obs)))


def heuristic_victim(domain: str) -> HeuristicVictim:
    """The hand-written controller of `domain`."""
    spec = get_domain(domain)
    try:
        preference = PREFERENCES[spec.name]
    except KeyError:
        msg = f"no hand-written controller for domain {spec.name!r}"
        raise CheckpointError(msg) from None
    return HeuristicVictim(spec.name, spec.n_actions, preference)


def heuristic_identity(domain: str) -> str:
    """The controller's policy identity on the bus and in partition files."""
    return f"{HEURISTIC}:{get_domain(domain).name}"
