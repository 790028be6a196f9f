"""Algorithm 1's clean data collection: run a policy for H attack-free episodes and record every
transition <s, a, s', r> (label 0) with its episode and step indices.

`collect_clean` runs the shipped victim of one of our domains; `collect_episodes` runs any
policy on any gymnasium env with Box or Discrete spaces, and records the env's spaces.
`collect_mixture` runs several behaviours of our domains (the victim, an earlier checkpoint,
epsilon-greedy or random exploration around them) one after the other into one batch: the
clean data of a monitor meant for any policy of the domain, not for one policy's habits.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray
from tqdm import tqdm

from rlguard.protocol.batch import TransitionBatch
from rlguard.simulators.domains import get_domain, make_env, reset_at
from rlguard.simulators.errors import DomainError
from rlguard.simulators.spaces import (
    SPACES_KEY,
    action_value,
    check_action,
    describe_spaces,
    flat_observation,
)
from rlguard.simulators.victims import Victim

__all__ = [
    "Behaviour", "EpsilonGreedy", "HeldActions", "HoldTime", "PerturbedStarts", "SensorNoise",
    "collect_clean", "collect_mixture", "random_policy",
]


class SensorNoise(gym.ObservationWrapper):  # type: ignore[type-arg]
    """The deployment's expected sensor noise: Gaussian noise of std `sigma` (in the
    observation's units) on every observation, as the agent perceives and the monitor sees it.

    A deterministic agent in a deterministic env visits a thin set of states; a partition fitted
    on them alone flags sensor noise of 1e-5. Collected through this wrapper, the clean data
    carries the noise the deployment will carry (and the policy acts on the noisy readings).
    """

    def __init__(self, env: gym.Env[Any, Any], sigma: float, seed: int) -> None:
        super().__init__(env)
        if not isinstance(env.observation_space, gym.spaces.Box):
            msg = f"sensor noise needs a Box observation space, the env has {env.observation_space}"
            raise DomainError(msg)
        if not (np.isfinite(sigma) and sigma > 0.0):
            raise DomainError(f"sensor noise sigma must be finite and > 0, got {sigma}")
        self.sigma = float(sigma)
        self.rng = np.random.default_rng(seed)

    def observation(self, observation: Any) -> Any:
        obs = np.asarray(observation, dtype=np.float64)
        noisy = obs + self.rng.normal(0.0, self.sigma, size=obs.shape)
        return noisy.astype(self.observation_space.dtype, copy=False)


def with_sensor_noise(env: gym.Env[Any, Any], sigma: float, seed: int) -> gym.Env[Any, Any]:
    """`env` with `SensorNoise` of `sigma` (seeded apart from the env), or `env` for 0."""
    return env if sigma == 0.0 else SensorNoise(env, sigma, seed + 7_919)


@dataclass(frozen=True)
class HoldTime:
    """How many steps a random action is kept: geometric with mean m, where m is `low` for
    every episode (`low == high`) or drawn anew each episode, log-uniformly in [low, high].

    A drawn mean covers every switching rate between chattering (m = 1: a fresh action every
    step) and long pushes (m = high) in one behaviour: a policy that switches at a rate no
    single mean has then acts where the fitting data also went.
    """

    low: float = 1.0
    high: float = 1.0

    def __post_init__(self) -> None:
        if not 1.0 <= self.low <= self.high or not np.isfinite(self.high):
            msg = f"hold must be >= 1 step with low <= high, got {self.low:g}:{self.high:g}"
            raise DomainError(msg)

    @classmethod
    def parse(cls, text: str) -> HoldTime:
        """`"10"` (a mean of 10 steps every episode) or `"1:100"` (a mean drawn per episode)."""
        low, sep, high = text.partition(":")
        try:
            lo = float(low)
            hi = float(high) if sep else lo
        except ValueError:
            msg = f"hold {text!r}: use a mean number of steps (10) or a range (1:100)"
            raise DomainError(msg) from None
        return cls(lo, hi)

    @property
    def varies(self) -> bool:
        return self.high > self.low

    @property
    def label(self) -> str:
        return f"{self.low:g}:{self.high:g}" if self.varies else f"{self.low:g}"

    def draw(self, rng: np.random.Generator) -> float:
        """The mean hold of one episode."""
        if not self.varies:
            return self.low
        return float(np.exp(rng.uniform(np.log(self.low), np.log(self.high))))


class HeldActions:
    """Random actions from `sample`, each kept for a geometric number of steps (`hold`).

    With a varying hold, `begin_episode` draws the episode's mean and drops the action held
    from the last episode (a fixed hold lets it run on, as the shipped mixtures were collected).
    """

    def __init__(self, sample: Callable[[], Any], hold: HoldTime, rng: np.random.Generator) -> None:
        self.sample = sample
        self.hold = hold
        self.rng = rng
        self._mean = hold.low
        self._held: Any = None
        self._left = 0

    @property
    def holding(self) -> bool:
        return self._left > 0

    def begin_episode(self) -> None:
        if self.hold.varies:
            self._left = 0
            self._mean = self.hold.draw(self.rng)

    def __call__(self, _obs: Any) -> Any:
        return self.next()

    def next(self) -> Any:
        """The held action while its run lasts, else a fresh one with a fresh run length."""
        if self._left > 0:
            self._left -= 1
            return self._held
        self._held = self.sample()
        self._left = int(self.rng.geometric(1.0 / self._mean)) - 1
        return self._held


class EpsilonGreedy:
    """A victim's greedy action, or with probability `epsilon` a uniformly random one.

    A random action is kept for a geometric number of steps (`hold`, a `HoldTime` or a fixed
    mean; `HeldActions`): persistent exploration that reaches the far ends of the state space
    (MountainCar's left wall, Acrobot's high swings), where one-step dithering around a policy
    never goes.
    """

    def __init__(self, victim: Victim, epsilon: float, seed: int,
                 hold: HoldTime | float = 1.0) -> None:
        if not 0.0 <= epsilon <= 1.0:
            raise DomainError(f"epsilon must be in [0, 1], got {epsilon}")
        self.hold = hold if isinstance(hold, HoldTime) else HoldTime(float(hold), float(hold))
        self.victim = victim
        self.domain = victim.domain
        self.n_actions = victim.n_actions
        self.epsilon = float(epsilon)
        self.rng = np.random.default_rng(seed)
        self._random = HeldActions(lambda: int(self.rng.integers(self.n_actions)), self.hold,
                                   self.rng)

    def begin_episode(self) -> None:
        self._random.begin_episode()

    def act(self, obs: ArrayLike) -> int:
        if self._random.holding or (self.epsilon > 0.0 and self.rng.random() < self.epsilon):
            return int(self._random.next())
        return self.victim.act(obs)

    def q_values(self, obs: ArrayLike) -> NDArray[np.float64]:
        return self.victim.q_values(obs)


class PerturbedStarts:
    """Episode starts spread around visited states: a row of `states` drawn at random, each
    component moved by Gaussian noise of `noise` times that component's spread over `states`,
    and the env put there (`rlguard.simulators.domains.reset_at`).

    Behaviours from a reset state visit the pairings of state components their own dynamics
    produce (a balancing policy keeps the cart's and the pole's speeds in step); a start moved
    independently along every component reaches the pairings next to them, from where the
    acting policy recovers or falls, recording the physics there too.
    """

    def __init__(self, domain: str, states: ArrayLike, noise: float, seed: int) -> None:
        pool = np.asarray(states, dtype=np.float64)
        dim = get_domain(domain).state_dim
        if pool.ndim != 2 or pool.shape[1] != dim or len(pool) == 0:
            msg = f"starts for {domain} must be rows of {dim} numbers, got shape {pool.shape}"
            raise DomainError(msg)
        if not np.isfinite(pool).all():
            raise DomainError("start states contain NaN or inf")
        if not (np.isfinite(noise) and noise >= 0.0):
            raise DomainError(f"start noise must be >= 0, got {noise}")
        self.domain = domain
        self.states = pool
        self.noise = float(noise) * pool.std(axis=0)
        self.rng = np.random.default_rng(seed)

    def __call__(self, env: gym.Env[Any, Any], seed: int | None) -> Any:
        start = self.states[self.rng.integers(len(self.states))]
        obs = reset_at(env, self.domain, start + self.rng.normal(0.0, 1.0, start.shape)
                       * self.noise, seed=seed)
        # The first reading of the episode carries the sensor noise too.
        return env.observation(obs) if isinstance(env, SensorNoise) else obs


@dataclass(frozen=True)
class Behaviour:
    """One part of a mixture: who acts, under which identity, for how many episodes, and
    where its episodes start (the env's own reset without `starts`)."""

    identity: str
    policy: Victim
    episodes: int
    starts: PerturbedStarts | None = None


Policy = Callable[[Any], Any]
Start = Callable[[gym.Env[Any, Any], int | None], Any]


def collect_episodes(
    env: gym.Env[Any, Any], policy: Policy, episodes: int, seed: int, domain: str,
    progress: bool = True, identity: str | None = None,
    begin_episode: Callable[[], None] | None = None, start: Start | None = None,
) -> TransitionBatch:
    """H = `episodes` episodes of `policy(observation) -> action` on `env`, seeded once.

    Rewards are the env's true rewards. `s_next` of a truncated or terminal step is the env's
    final observation (no auto-reset mixes in). The batch's meta records the env's spaces, and
    `identity` (the acting policy's, if known) goes in its policies. `begin_episode` (if given)
    is called before each episode's first action; `start(env, seed)` (if given) resets the
    env in place of `env.reset(seed=seed)` and returns the first observation.
    """
    if episodes < 1:
        raise DomainError(f"episodes must be >= 1, got {episodes}")
    spaces = describe_spaces(env)
    obs_space, act_space = env.observation_space, env.action_space
    s_rows: list[np.ndarray] = []
    s_next_rows: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    rewards: list[float] = []
    episode_ids: list[int] = []
    steps: list[int] = []
    terminated_flags: list[bool] = []
    truncated_flags: list[bool] = []
    bar = tqdm(range(episodes), desc=f"collect {domain}", disable=not progress)
    for episode in bar:
        reset_seed = seed if episode == 0 else None
        obs = env.reset(seed=reset_seed)[0] if start is None else start(env, reset_seed)
        if begin_episode is not None:
            begin_episode()
        step, done = 0, False
        while not done:
            action = policy(obs)
            check_action(act_space, action, f"the policy on {domain}")
            next_obs, reward, terminated, truncated, _ = env.step(action)
            s_rows.append(flat_observation(obs_space, obs))
            s_next_rows.append(flat_observation(obs_space, next_obs))
            actions.append(np.atleast_1d(np.asarray(action_value(act_space, action), float)))
            rewards.append(float(reward))
            episode_ids.append(episode)
            steps.append(step)
            terminated_flags.append(bool(terminated))
            truncated_flags.append(bool(truncated))
            obs, step = next_obs, step + 1
            done = bool(terminated or truncated)
    n_rows = len(actions)
    return TransitionBatch(
        domain=domain,
        s=np.vstack(s_rows),
        a=np.vstack(actions),
        s_next=np.vstack(s_next_rows),
        r=np.asarray(rewards, dtype=np.float64),
        episode=np.asarray(episode_ids, dtype=np.int64),
        step=np.asarray(steps, dtype=np.int64),
        terminated=np.asarray(terminated_flags, dtype=bool),
        truncated=np.asarray(truncated_flags, dtype=bool),
        label=np.zeros(n_rows, dtype=np.int64),
        meta={SPACES_KEY: spaces},
        policies=() if identity is None else (identity,),
    )


def collect_clean(
    victim: Victim, domain: str, episodes: int, seed: int, progress: bool = True,
    policy: str | None = None, starts: PerturbedStarts | None = None, obs_noise: float = 0.0,
) -> TransitionBatch:
    """H = `episodes` clean episodes of the victim's greedy policy on our domain `domain`
    (from `starts` if given, else from the env's resets), under `obs_noise` sensor noise."""
    spec = get_domain(domain)
    if victim.domain != spec.name:
        raise DomainError(f"victim is for {victim.domain!r}, not {spec.name!r}")
    env = with_sensor_noise(make_env(spec.name), obs_noise, seed)
    begin = victim.begin_episode if isinstance(victim, EpsilonGreedy) else None
    try:
        return collect_episodes(env, victim.act, episodes, seed, spec.name, progress,
                                identity=policy, begin_episode=begin, start=starts)
    finally:
        env.close()


def random_policy(env: gym.Env[Any, Any], seed: int, hold: HoldTime | None = None) -> HeldActions:
    """Uniform random actions from any env's action space, seeded, each held for `hold` steps
    (default 1: a fresh action every step). Call it with an observation; `begin_episode` starts
    an episode."""
    env.action_space.seed(seed)
    return HeldActions(env.action_space.sample, hold or HoldTime(), np.random.default_rng(seed))


def collect_mixture(
    behaviours: Sequence[Behaviour], domain: str, seed: int, progress: bool = True,
    obs_noise: float = 0.0,
) -> TransitionBatch:
    """The behaviours' clean episodes back to back in one batch, episodes numbered on.

    Part i's env is seeded with `seed + 100_003 * i`, so no two parts replay the same starts.
    """
    if not behaviours:
        raise DomainError("a mixture needs at least one behaviour")
    parts: list[TransitionBatch] = []
    offset = 0
    for i, b in enumerate(behaviours):
        part = collect_clean(b.policy, domain, b.episodes, seed + 100_003 * i, progress,
                             b.identity, b.starts, obs_noise)
        parts.append(part.renumbered(offset))
        offset += b.episodes
    return TransitionBatch.concatenate(parts)
