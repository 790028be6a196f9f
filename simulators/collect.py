"""Algorithm 1's clean data collection: run the victim's greedy policy for H attack-free episodes
and record every transition <s, a, s', r> (label 0) with its episode and step indices."""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from protocol.batch import TransitionBatch
from simulators.domains import get_domain, make_env
from simulators.errors import DomainError
from simulators.victims import Victim


def collect_clean(
    victim: Victim, domain: str, episodes: int, seed: int, progress: bool = True
) -> TransitionBatch:
    """H = `episodes` clean episodes of at most K steps, one env seeded once with `seed`.

    Rewards are the env's true rewards. `s_next` of a truncated or terminal step is the env's
    final observation (no auto-reset mixes in).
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
    )
