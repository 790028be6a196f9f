"""Algorithm 1's clean data collection: run a policy for H attack-free episodes and record every
transition <s, a, s', r> (label 0) with its episode and step indices.

`collect_clean` runs one policy (the victim's greedy one, as in the paper). `collect_mixture`
runs several behaviours one after the other into one batch, e.g. the victim, an earlier
checkpoint, and epsilon-greedy or random exploration around them: the clean data of a monitor
meant for any policy of the domain, not for one policy's habits.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from tqdm import tqdm

from protocol.batch import TransitionBatch
from simulators.domains import get_domain, make_env
from simulators.errors import DomainError
from simulators.victims import Victim

__all__ = ["Behaviour", "EpsilonGreedy", "collect_clean", "collect_mixture"]


class EpsilonGreedy:
    """A victim's greedy action, or with probability `epsilon` a uniformly random one.

    With `hold` > 1 a random action is kept for a geometric number of steps (mean `hold`):
    persistent exploration that reaches the far ends of the state space (MountainCar's left
    wall, Acrobot's high swings), where one-step dithering around a policy never goes.
    """

    def __init__(self, victim: Victim, epsilon: float, seed: int, hold: float = 1.0) -> None:
        if not 0.0 <= epsilon <= 1.0:
            raise DomainError(f"epsilon must be in [0, 1], got {epsilon}")
        if hold < 1.0:
            raise DomainError(f"hold must be >= 1 step, got {hold}")
        self.victim = victim
        self.domain = victim.domain
        self.n_actions = victim.n_actions
        self.epsilon = float(epsilon)
        self.hold = float(hold)
        self.rng = np.random.default_rng(seed)
        self._held = 0
        self._left = 0

    def act(self, obs: ArrayLike) -> int:
        if self._left > 0:
            self._left -= 1
            return self._held
        if self.epsilon > 0.0 and self.rng.random() < self.epsilon:
            self._held = int(self.rng.integers(self.n_actions))
            self._left = int(self.rng.geometric(1.0 / self.hold)) - 1
            return self._held
        return self.victim.act(obs)

    def q_values(self, obs: ArrayLike) -> NDArray[np.float64]:
        return self.victim.q_values(obs)


@dataclass(frozen=True)
class Behaviour:
    """One part of a mixture: who acts, under which identity, for how many episodes."""

    identity: str
    policy: Victim
    episodes: int


def collect_clean(
    victim: Victim,
    domain: str,
    episodes: int,
    seed: int,
    progress: bool = True,
    policy: str | None = None,
) -> TransitionBatch:
    """H = `episodes` clean episodes of at most K steps, one env seeded once with `seed`.

    Rewards are the env's true rewards. `s_next` of a truncated or terminal step is the env's
    final observation (no auto-reset mixes in). `policy` is the acting policy's identity,
    recorded in the batch.
    """
    spec = get_domain(domain)
    if victim.domain != spec.name:
        raise DomainError(f"victim is for {victim.domain!r}, not {spec.name!r}")
    if episodes < 1:
        raise DomainError(f"episodes must be >= 1, got {episodes}")
    env = make_env(spec.name)
    s_rows: list[np.ndarray] = []
    s_next_rows: list[np.ndarray] = []
    actions: list[int] = []
    rewards: list[float] = []
    episode_ids: list[int] = []
    steps: list[int] = []
    terminated_flags: list[bool] = []
    truncated_flags: list[bool] = []
    try:
        bar = tqdm(range(episodes), desc=f"collect {spec.name}", disable=not progress)
        for episode in bar:
            obs, _ = env.reset(seed=seed if episode == 0 else None)
            step, done = 0, False
            while not done:
                action = victim.act(obs)
                next_obs, reward, terminated, truncated, _ = env.step(action)
                s_rows.append(np.asarray(obs, dtype=np.float64))
                s_next_rows.append(np.asarray(next_obs, dtype=np.float64))
                actions.append(action)
                rewards.append(float(reward))
                episode_ids.append(episode)
                steps.append(step)
                terminated_flags.append(bool(terminated))
                truncated_flags.append(bool(truncated))
                obs, step = next_obs, step + 1
                done = bool(terminated or truncated)
    finally:
        env.close()
    n_rows = len(actions)
    return TransitionBatch(
        domain=spec.name,
        s=np.vstack(s_rows),
        a=np.asarray(actions, dtype=np.int64),
        s_next=np.vstack(s_next_rows),
        r=np.asarray(rewards, dtype=np.float64),
        episode=np.asarray(episode_ids, dtype=np.int64),
        step=np.asarray(steps, dtype=np.int64),
        terminated=np.asarray(terminated_flags, dtype=bool),
        truncated=np.asarray(truncated_flags, dtype=bool),
        label=np.zeros(n_rows, dtype=np.int64),
        policies=() if policy is None else (policy,),
    )


def collect_mixture(
    behaviours: Sequence[Behaviour], domain: str, seed: int, progress: bool = True
) -> TransitionBatch:
    """The behaviours' clean episodes back to back in one batch, episodes numbered on.

    Part i's env is seeded with `seed + 100_003 * i`, so no two parts replay the same starts.
    """
    if not behaviours:
        raise DomainError("a mixture needs at least one behaviour")
    parts: list[TransitionBatch] = []
    offset = 0
    for i, b in enumerate(behaviours):
        part = collect_clean(b.policy, domain, b.episodes, seed + 100_003 * i, progress, b.identity)
        parts.append(part.renumbered(offset))
        offset += b.episodes
    return TransitionBatch.concatenate(parts)
