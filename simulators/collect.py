"""Algorithm 1's clean data collection: run a policy for H attack-free episodes and record every
transition <s, a, s', r> (label 0) with its episode and step indices.

`collect_clean` runs the shipped victim of one of our domains; `collect_episodes` runs any
policy on any gymnasium env with Box or Discrete spaces, and records the env's spaces.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from protocol.batch import TransitionBatch
from simulators.domains import get_domain, make_env
from simulators.errors import DomainError
from simulators.spaces import SPACES_KEY, action_value, describe_spaces, flat_observation
from simulators.victims import Victim

Policy = Callable[[Any], Any]


def collect_episodes(
    env: gym.Env[Any, Any], policy: Policy, episodes: int, seed: int, domain: str,
    progress: bool = True,
) -> TransitionBatch:
    """H = `episodes` episodes of `policy(observation) -> action` on `env`, seeded once.

    Rewards are the env's true rewards. `s_next` of a truncated or terminal step is the env's
    final observation (no auto-reset mixes in). The batch's meta records the env's spaces.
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
        obs, _ = env.reset(seed=seed if episode == 0 else None)
        step, done = 0, False
        while not done:
            action = policy(obs)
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
    )


def collect_clean(
    victim: Victim, domain: str, episodes: int, seed: int, progress: bool = True
) -> TransitionBatch:
    """H = `episodes` clean episodes of the victim's greedy policy on our domain `domain`."""
    spec = get_domain(domain)
    if victim.domain != spec.name:
        raise DomainError(f"victim is for {victim.domain!r}, not {spec.name!r}")
    env = make_env(spec.name)
    try:
        return collect_episodes(env, victim.act, episodes, seed, spec.name, progress)
    finally:
        env.close()


def random_policy(env: gym.Env[Any, Any], seed: int) -> Policy:
    """Uniform random actions from the env's action space, seeded."""
    env.action_space.seed(seed)
    return lambda _obs: env.action_space.sample()
