"""The four domains of the paper (Table 1) and their default perturbation sets (Table 2).

`get_domain(name)` returns a `DomainSpec`; `make_env(name, seed=...)` builds the gymnasium env
with exactly K = `spec.max_steps` steps per episode (a `TimeLimit` truncates at K).

Default perturbation vectors (six per domain, index i in 1..6 is row i-1 of `spec.perturbations`):

- cartpole, mountaincar: exactly the vectors found in the authors' data (see
  ../shared/paper-data/README.md).
- acrobot (cos t1, sin t1, cos t2, sin t2, w1, w2): the authors publish none. Ours use the
  extent of Table 2's box (trigonometric components +-0.025, w1 +-0.31, w2 +-0.71), with the signs
  that hurt the shipped victim: every vector has w1 = -0.31 (a w1 bias held at every step is what
  costs it most; +0.31 costs little) and cos t1 = cos t2 = +0.025; w2 is 0, 0.355 and 0.71 (a
  mix of sizes); the signs of sin t1, sin t2 vary. A set that also holds small vectors
  does not hurt under the uniform attack: even one minor vector in six lets the victim recover
  (docs/attacks.md).
- grid (x = column, y = row): one cell up, down, left, right, and the two diagonals towards and
  away from the goal (down-right, up-left). The authors' data has up/down/left/right and one zero
  vector; a zero "attack" changes nothing, so we put a diagonal in its place. All lie in Table 2's
  x, y in [-1, 1]. Rounding or clipping a perturbed cell is the attack's job, not the env's.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

from rlguard.simulators.errors import DomainError

Algorithm = Literal["dqn", "dynaq"]

# Acrobot (cos t1, sin t1, cos t2, sin t2, w1, w2), inside Table 2's box, smallest first. Chosen
# by measuring the shipped victim (docs/attacks.md): w1 = -0.31 held at every step costs it the
# most, w2 > 0 and cos t1, cos t2 > 0 add to it; vectors 1-2 are smaller only on w2.
_ACROBOT_VECTORS: tuple[tuple[float, ...], ...] = (
    (0.025, -0.025, 0.025, -0.025, -0.31, 0.0),
    (0.025, -0.025, 0.025, -0.025, -0.31, 0.355),
    (0.025, -0.025, 0.025, -0.025, -0.31, 0.71),
    (0.025, 0.025, 0.025, -0.025, -0.31, 0.71),
    (0.025, -0.025, 0.025, 0.025, -0.31, 0.71),
    (0.025, 0.025, 0.025, 0.025, -0.31, 0.71),
)


@dataclass(frozen=True)
class DomainSpec:
    """What rlguard needs to know about one domain (paper Table 1, Table 2)."""

    name: str
    """Short name used everywhere in rlguard: grid, cartpole, mountaincar, acrobot."""
    gym_id: str
    """The gymnasium id the env is made from."""
    max_steps: int
    """K: steps per episode; the env truncates at K."""
    state_dim: int
    """Length of an observation vector."""
    n_actions: int
    """Number of discrete actions."""
    algorithm: Algorithm
    """How the victim is learned: tabular Dyna-Q (grid) or DQN (the gym domains)."""
    hidden_sizes: tuple[int, ...]
    """DQN hidden layer sizes (Table 1); empty for the tabular grid victim."""
    learning_rate: float
    """alpha in Table 1: Dyna-Q step size, or the DQN optimiser's learning rate."""
    perturbation_table: tuple[tuple[float, ...], ...]
    """Default perturbation vectors, one row each; `perturbations` gives them as an array."""
    obs_offset: tuple[float, ...]
    """Subtracted from an observation before the Q-network (fixed input normalisation)."""
    obs_scale: tuple[float, ...]
    """Divides the offset observation before the Q-network, so every input is of order 1."""
    gamma: float = 0.99
    """Discount factor, 0.99 in every domain (Section 6.1)."""
    train_episodes: int = 1000
    """The paper's episode budget; training may stop earlier once the policy passes its bar."""
    env_kwargs: tuple[tuple[str, Any], ...] = ()
    """Extra keyword arguments passed to `gymnasium.make`."""

    def __post_init__(self) -> None:
        table = np.asarray(self.perturbation_table, dtype=np.float64)
        if table.ndim != 2 or table.shape[1] != self.state_dim or len(table) == 0:
            msg = (
                f"{self.name}: perturbations must be an (m, {self.state_dim}) table with m >= 1,"
                f" got shape {table.shape}"
            )
            raise DomainError(msg)
        if not np.isfinite(table).all():
            raise DomainError(f"{self.name}: perturbations contain NaN or inf")
        if len(self.obs_offset) != self.state_dim or len(self.obs_scale) != self.state_dim:
            raise DomainError(f"{self.name}: obs_offset/obs_scale must have {self.state_dim} items")

    @property
    def perturbations(self) -> NDArray[np.float64]:
        """The perturbation vectors as a fresh (m, state_dim) array (m = 6 by default)."""
        return np.asarray(self.perturbation_table, dtype=np.float64).copy()

    @property
    def n_perturbations(self) -> int:
        return len(self.perturbation_table)

    def with_perturbations(self, vectors: ArrayLike) -> DomainSpec:
        """A copy of this spec with other perturbation vectors, shape (m, state_dim)."""
        table = np.asarray(vectors, dtype=np.float64)
        if table.ndim != 2:
            raise DomainError(f"{self.name}: perturbations must be 2-D, got shape {table.shape}")
        rows = tuple(tuple(float(v) for v in row) for row in table)
        return dataclasses.replace(self, perturbation_table=rows)


#: The seed of the reported 100-episode clean evaluation (training checks use other seeds).
DEFAULT_EVAL_SEED = 100_000

DOMAINS: dict[str, DomainSpec] = {
    "grid": DomainSpec(
        name="grid",
        gym_id="rlguard/GridWorld-v0",
        max_steps=30,
        state_dim=2,
        n_actions=4,
        algorithm="dynaq",
        hidden_sizes=(),
        learning_rate=0.1,
        # (dx, dy) with x = column, y = row (row grows downwards, as the cell id does)
        perturbation_table=(
            (0.0, -1.0),  # up
            (0.0, 1.0),  # down
            (-1.0, 0.0),  # left
            (1.0, 0.0),  # right
            (-1.0, -1.0),  # up-left
            (1.0, 1.0),  # down-right
        ),
        obs_offset=(0.0, 0.0),
        obs_scale=(1.0, 1.0),
    ),
    "cartpole": DomainSpec(
        name="cartpole",
        gym_id="CartPole-v1",
        max_steps=300,
        state_dim=4,
        n_actions=2,
        algorithm="dqn",
        hidden_sizes=(24, 48),
        learning_rate=1e-3,
        perturbation_table=(
            (-0.069, 0.172, -0.014, -0.036),
            (-0.055, -0.186, -0.103, 0.014),
            (0.052, 0.105, -0.341, -0.047),
            (-0.047, -0.503, -0.435, -0.050),
            (-0.244, -0.054, 0.247, 0.623),
            (0.452, 0.260, -0.055, 0.811),
        ),
        obs_offset=(0.0, 0.0, 0.0, 0.0),
        obs_scale=(1.0, 1.0, 1.0, 1.0),
    ),
    "mountaincar": DomainSpec(
        name="mountaincar",
        gym_id="MountainCar-v0",
        max_steps=200,
        state_dim=2,
        n_actions=3,
        algorithm="dqn",
        hidden_sizes=(24, 24),
        learning_rate=1e-3,
        perturbation_table=(
            (0.001, 0.001),
            (-0.005, 0.005),
            (0.01, -0.01),
            (-0.015, 0.015),
            (0.02, -0.02),
            (-0.025, 0.025),
        ),
        # position spans [-1.2, 0.6], velocity [-0.07, 0.07]: map both to about [-1, 1]
        obs_offset=(-0.3, 0.0),
        obs_scale=(0.9, 0.07),
    ),
    "acrobot": DomainSpec(
        name="acrobot",
        gym_id="Acrobot-v1",
        max_steps=500,
        state_dim=6,
        n_actions=3,
        algorithm="dqn",
        hidden_sizes=(24, 48),
        learning_rate=1e-3,
        perturbation_table=_ACROBOT_VECTORS,
        # angular velocities are bounded by 4 pi and 9 pi
        obs_offset=(0.0,) * 6,
        obs_scale=(1.0, 1.0, 1.0, 1.0, 4 * np.pi, 9 * np.pi),
    ),
}


def get_domain(name: str) -> DomainSpec:
    """The spec of domain `name`; a `DomainError` naming the known domains otherwise."""
    try:
        return DOMAINS[name]
    except KeyError:
        known = ", ".join(sorted(DOMAINS))
        raise DomainError(f"unknown domain {name!r}; known domains: {known}") from None


def make_env(name: str, *, seed: int | None = None, **kwargs: Any) -> gym.Env:
    """Build domain `name`'s env, truncated at exactly K steps.

    With `seed`, the env is reset once with it and its action space seeded, so every later
    `reset()` without a seed continues one reproducible stream. `kwargs` go to `gymnasium.make`
    (e.g. `slip_probability=0.1` for the grid).
    """
    spec = get_domain(name)
    if spec.name == "grid":
        import rlguard.simulators.grid  # noqa: F401  (registers the grid env with gymnasium)
    make_kwargs = dict(spec.env_kwargs)
    make_kwargs.update(kwargs)
    env = gym.make(spec.gym_id, max_episode_steps=spec.max_steps, **make_kwargs)
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


def reset_at(env: gym.Env, name: str, obs: ArrayLike,
             seed: int | None = None) -> NDArray[np.float32]:
    """Reset domain `name`'s env and put it in the state nearest to observation `obs`.

    Returns the observation the env now shows (what a policy sees first). Each domain maps an
    observation back to its env's internal state: CartPole and MountainCar keep the observation
    itself as `state` (MountainCar's position and speed clipped to its bounds), Acrobot keeps
    the two angles (from their cos and sin) and the angular velocities (clipped to its limits),
    the grid starts in the nearest cell. gymnasium's `reset(options={"low", "high"})` cannot do
    this: it takes one bound for every component.
    """
    spec = get_domain(name)
    target = np.asarray(obs, dtype=np.float64).reshape(-1)
    if target.shape != (spec.state_dim,) or not np.isfinite(target).all():
        msg = f"{spec.name}: a start must be {spec.state_dim} finite numbers, got {target}"
        raise DomainError(msg)
    if spec.name == "grid":
        from rlguard.simulators.grid import xy_to_cell

        cell = xy_to_cell(target[0], target[1], env.unwrapped.size)
        return env.reset(seed=seed, options={"start_cell": cell})[0]
    env.reset(seed=seed)
    base = env.unwrapped
    if spec.name == "cartpole":
        base.state = target.copy()
        base.steps_beyond_terminated = None
        return np.array(base.state, dtype=np.float32)
    if spec.name == "mountaincar":
        position = np.clip(target[0], base.min_position, base.max_position)
        speed = np.clip(target[1], -base.max_speed, base.max_speed)
        base.state = np.array([position, speed])
        return np.array(base.state, dtype=np.float32)
    if spec.name != "acrobot":
        msg = f"{spec.name}: no way to put this domain's env in a given state"
        raise DomainError(msg)
    theta1 = np.arctan2(target[1], target[0])
    theta2 = np.arctan2(target[3], target[2])
    w1 = np.clip(target[4], -base.MAX_VEL_1, base.MAX_VEL_1)
    w2 = np.clip(target[5], -base.MAX_VEL_2, base.MAX_VEL_2)
    base.state = np.array([theta1, theta2, w1, w2])
    return np.array([np.cos(theta1), np.sin(theta1), np.cos(theta2), np.sin(theta2), w1, w2],
                    dtype=np.float32)


#: The shipped victims' checkpoints (`rlguard.simulators.victims` loads them).
CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
CHECKPOINT_EXTENSIONS = {"dqn": "pt", "dynaq": "npz"}


def default_checkpoint_path(domain: str) -> Path:
    """Where the shipped checkpoint of `domain` lives."""
    spec = get_domain(domain)
    return CHECKPOINT_DIR / f"{spec.name}.{CHECKPOINT_EXTENSIONS[spec.algorithm]}"
