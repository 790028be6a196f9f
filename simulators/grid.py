"""The paper's 10x10 grid world as a gymnasium env, registered as `rlguard/GridWorld-v0`.

What the authors' clean data (../shared/paper-data/1-grid/*/standard_transitions.txt) shows,
and what this env therefore does:

- cell id = row * 10 + col, rows growing downwards; the start is cell 41 (row 4, col 1).
- actions: 0 = up (id - 10), 1 = down (id + 10), 2 = left (id - 1), 3 = right (id + 1); the
  clean episodes use only 1 and 3, each step changing the id by +10 or +1 exactly.
- the goal is cell 99 (row 9, col 9): the only rewarded transitions are (89, down) and
  (98, right), both with reward 10, and the episode ends there. Every other step pays 0.
  The authors' 13-step clean episode is a shortest path (5 down + 8 right).
- quirk NOT copied: the authors record the goal step with s' = s (e.g. `98, 3, 98, 10`); this
  env returns the goal cell as the final observation, as gymnasium expects.
- moving off the grid leaves the agent where it is (no walls are visible in the data).

The observation is the cell as float (x, y) = (column, row) in [0, 9] (Table 1 writes [1, 10];
we keep the authors' 0-based ids). `reset(options={"start_cell": c})` starts elsewhere (used
for exploring starts in training). `slip_probability` > 0 makes the grid stochastic: with that
probability the chosen action is replaced by a uniformly random one. `start_spread` > 0 draws
each episode's start uniformly among the cells within that many steps (Chebyshev distance) of
the start cell, the goal excepted. The defaults are the authors' deterministic grid; the default
evaluation (`rlguard.evaluation.export.EVALUATION_ENV`) uses both, so its grid figures can fail.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

GRID_ENV_ID = "rlguard/GridWorld-v0"
GRID_SIZE = 10
START_CELL = 41
GOAL_CELL = 99
GOAL_REWARD = 10.0
GRID_MAX_STEPS = 30

# (dx, dy) per action, x = column, y = row
ACTION_MOVES: tuple[tuple[int, int], ...] = ((0, -1), (0, 1), (-1, 0), (1, 0))
ACTION_NAMES: tuple[str, ...] = ("up", "down", "left", "right")


def cell_to_xy(cell: int, size: int = GRID_SIZE) -> tuple[int, int]:
    """The authors' cell id (row * size + col) as (x, y) = (column, row)."""
    if not 0 <= cell < size * size:
        raise ValueError(f"cell id {cell} outside a {size}x{size} grid")
    row, col = divmod(int(cell), size)
    return col, row


def xy_to_cell(x: float, y: float, size: int = GRID_SIZE) -> int:
    """(x, y) = (column, row) as the authors' cell id; rounds and clips to the grid first."""
    col = int(np.clip(np.rint(x), 0, size - 1))
    row = int(np.clip(np.rint(y), 0, size - 1))
    return row * size + col


def obs_to_cells(obs: NDArray[np.floating], size: int = GRID_SIZE) -> NDArray[np.int64]:
    """Vectorised `xy_to_cell` for an (N, 2) or (2,) array of (x, y) rows."""
    xy = np.clip(np.rint(np.asarray(obs, dtype=np.float64)), 0, size - 1).astype(np.int64)
    return xy[..., 1] * size + xy[..., 0]


def shortest_path_length(
    start_cell: int = START_CELL, goal_cell: int = GOAL_CELL, size: int = GRID_SIZE
) -> int:
    """Steps from start to goal on the open grid (Manhattan distance)."""
    sx, sy = cell_to_xy(start_cell, size)
    gx, gy = cell_to_xy(goal_cell, size)
    return abs(sx - gx) + abs(sy - gy)


class GridWorldEnv(gym.Env[NDArray[np.float32], np.int64]):
    """10x10 grid: reach the goal cell; reward 10 on arrival, 0 otherwise."""

    metadata = {"render_modes": ["ansi"], "render_fps": 4}  # noqa: RUF012 (gymnasium's API)

    def __init__(
        self,
        size: int = GRID_SIZE,
        start_cell: int = START_CELL,
        goal_cell: int = GOAL_CELL,
        slip_probability: float = 0.0,
        start_spread: int = 0,
        goal_reward: float = GOAL_REWARD,
        step_reward: float = 0.0,
        render_mode: str | None = None,
    ) -> None:
        if not 0.0 <= slip_probability <= 1.0:
            raise ValueError(f"slip_probability must be in [0, 1], got {slip_probability}")
        if start_spread < 0:
            raise ValueError(f"start_spread must be >= 0, got {start_spread}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unsupported render_mode {render_mode!r}")
        self.size = size
        self.start_xy = cell_to_xy(start_cell, size)
        self.goal_xy = cell_to_xy(goal_cell, size)
        self.slip_probability = float(slip_probability)
        sx, sy = self.start_xy
        self.start_cells: tuple[tuple[int, int], ...] = tuple(
            (x, y) for y in range(max(sy - start_spread, 0), min(sy + start_spread, size - 1) + 1)
            for x in range(max(sx - start_spread, 0), min(sx + start_spread, size - 1) + 1)
            if (x, y) != self.goal_xy)
        self.goal_reward = float(goal_reward)
        self.step_reward = float(step_reward)
        self.render_mode = render_mode
        self.observation_space = spaces.Box(
            low=0.0, high=float(size - 1), shape=(2,), dtype=np.float32
        )
        self.action_space = spaces.Discrete(len(ACTION_MOVES))
        self._xy = self.start_xy

    def _obs(self) -> NDArray[np.float32]:
        return np.array(self._xy, dtype=np.float32)

    def _info(self) -> dict[str, Any]:
        return {"cell": self._xy[1] * self.size + self._xy[0]}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        super().reset(seed=seed)
        self._xy = self.start_xy
        if len(self.start_cells) > 1:
            self._xy = self.start_cells[int(self.np_random.integers(len(self.start_cells)))]
        if options is not None and "start_cell" in options:
            # exploring starts for training, and `reset_at`
            self._xy = cell_to_xy(int(options["start_cell"]), self.size)
        return self._obs(), self._info()

    def step(
        self, action: np.int64 | int
    ) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            raise ValueError(f"invalid action {action!r}")
        chosen = int(action)
        if self.slip_probability > 0.0 and self.np_random.random() < self.slip_probability:
            chosen = int(self.np_random.integers(len(ACTION_MOVES)))
        dx, dy = ACTION_MOVES[chosen]
        x = min(max(self._xy[0] + dx, 0), self.size - 1)
        y = min(max(self._xy[1] + dy, 0), self.size - 1)
        self._xy = (x, y)
        terminated = self._xy == self.goal_xy
        reward = self.goal_reward if terminated else self.step_reward
        info = self._info()
        info["executed_action"] = chosen
        return self._obs(), reward, terminated, False, info

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        lines = []
        for y in range(self.size):
            row = ""
            for x in range(self.size):
                if (x, y) == self._xy:
                    row += "A"
                elif (x, y) == self.goal_xy:
                    row += "G"
                else:
                    row += "."
            lines.append(row)
        return "\n".join(lines)


if GRID_ENV_ID not in gym.registry:
    gym.register(
        id=GRID_ENV_ID,
        entry_point="rlguard.simulators.grid:GridWorldEnv",
        max_episode_steps=GRID_MAX_STEPS,
    )
