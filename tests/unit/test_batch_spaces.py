"""Recorded batches with continuous actions, old files, and the spaces a batch records."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from rlguard.protocol.batch import TransitionBatch
from rlguard.simulators.collect import collect_episodes, random_policy
from rlguard.simulators.spaces import (
    SPACES_KEY,
    SpaceMismatchError,
    action_value,
    check_spaces,
    describe_spaces,
    flat_observation,
)


def _batch(a: np.ndarray, meta: dict | None = None) -> TransitionBatch:
    n = len(a)
    return TransitionBatch(
        domain="toy", s=np.zeros((n, 2)), a=a, s_next=np.ones((n, 2)), r=np.zeros(n),
        episode=np.zeros(n, dtype=np.int64), step=np.arange(n),
        terminated=np.zeros(n, dtype=bool), truncated=np.zeros(n, dtype=bool),
        label=np.zeros(n, dtype=np.int64), meta=meta or {},
    )


def test_actions_are_kept_as_columns(tmp_path: Path) -> None:
    """(N,) actions become one column; (N, m) actions and the meta survive a save/load."""
    assert _batch(np.array([0, 1, 2])).a.shape == (3, 1)
    a = np.array([[0.5, -1.0], [0.25, 2.0]])
    batch = _batch(a, {"spaces": {"x": 1}})
    loaded = TransitionBatch.load(batch.save(tmp_path / "b.npz"))
    np.testing.assert_array_equal(loaded.a, a)
    assert loaded.action_dim == 2
    assert loaded.meta == {"spaces": {"x": 1}}
    with pytest.raises(Exception, match="actions contain NaN"):
        _batch(np.array([0.0, np.nan]))


def test_version_1_file_stays_readable(tmp_path: Path) -> None:
    """A file written before continuous actions (int actions, no meta) loads as one column."""
    path = tmp_path / "old.npz"
    n = 3
    np.savez_compressed(
        path, format_version=np.array(1), domain=np.array("cartpole"),
        s=np.zeros((n, 4)), a=np.array([1, 0, 1], dtype=np.int64), s_next=np.ones((n, 4)),
        r=np.ones(n), episode=np.zeros(n, dtype=np.int64), step=np.arange(n),
        terminated=np.zeros(n, dtype=bool), truncated=np.zeros(n, dtype=bool),
        label=np.zeros(n, dtype=np.int64),
    )
    batch = TransitionBatch.load(path)
    assert batch.a.tolist() == [[1.0], [0.0], [1.0]]
    assert batch.meta == {}


def test_pendulum_collection_records_its_spaces() -> None:
    """Random Pendulum episodes: 200 steps each, a Box action of one component, spaces kept."""
    env = gym.make("Pendulum-v1")
    batch = collect_episodes(env, random_policy(env, 3), 2, seed=3, domain="Pendulum-v1",
                             progress=False)
    assert len(batch) == 400 and batch.n_episodes == 2
    assert batch.state_dim == 3 and batch.action_dim == 1
    assert np.abs(batch.a).max() <= 2.0 and len(np.unique(batch.a)) > 100
    spaces = batch.meta[SPACES_KEY]
    assert spaces["action_space"] == {"type": "Box", "shape": [1], "low": [-2.0], "high": [2.0]}
    assert spaces["observation_space"]["shape"] == [3]
    check_spaces(spaces, env, "the batch")  # the same env: no error
    with pytest.raises(SpaceMismatchError, match=r"observation_space .*env has .*'shape': \[2\]"):
        check_spaces(spaces, gym.make("MountainCarContinuous-v0"), "the batch")


def test_discrete_spaces_flatten_to_indices() -> None:
    """A Discrete observation is one component; a Discrete action its index."""
    env = gym.make("FrozenLake-v1")
    assert describe_spaces(env)["observation_space"] == {"type": "Discrete", "n": 16, "start": 0}
    np.testing.assert_array_equal(flat_observation(env.observation_space, 5), [5.0])
    assert action_value(env.action_space, np.int64(2)) == 2
    box = gym.spaces.Box(-1, 1, shape=(2, 2))
    assert action_value(box, np.eye(2)) == [1.0, 0.0, 0.0, 1.0]


def test_random_play_on_any_env_switches_at_a_rate_drawn_per_episode(tmp_path: Path) -> None:
    """Held random actions on a Box action space, through `rlguard collect --hold LOW:HIGH`."""
    out = tmp_path / "pendulum.npz"
    cli = [sys.executable, "-m", "rlguard", "collect", "--env", "Pendulum-v1", "--policy",
           "random", "--episodes", "40", "--seed", "4", "--no-progress", "--out", str(out)]
    subprocess.run([*cli, "--hold", "1:100"], check=True, capture_output=True)
    batch = TransitionBatch.load(out)
    assert len(batch) == 40 * 200
    a = batch.a[:, 0].reshape(40, 200)
    runs = 200 / (1 + np.count_nonzero(np.diff(a, axis=1), axis=1))  # mean run length per episode
    assert runs.min() < 2.0 and runs.max() > 30.0
    plain = collect_episodes(gym.make("Pendulum-v1"), random_policy(gym.make("Pendulum-v1"), 4),
                             2, seed=4, domain="Pendulum-v1", progress=False)
    assert np.count_nonzero(np.diff(plain.a[:, 0])) == len(plain) - 1  # default: every step
    wrong = subprocess.run([*cli[:7], "math:sin", *cli[8:], "--hold", "5"], capture_output=True,
                           text=True)
    assert wrong.returncode == 2 and "--hold is for random actions" in wrong.stderr


def test_env_mismatch_names_the_space_and_accepts_a_domain_by_its_gymnasium_id() -> None:
    from rlguard.simulators.domains import make_env
    from rlguard.simulators.spaces import describe_spaces, env_mismatch

    cartpole = describe_spaces(make_env("cartpole"))
    assert env_mismatch("cartpole", cartpole, "CartPole-v1", cartpole) is None
    assert env_mismatch("cartpole", cartpole, "cartpole", None) is None  # spaces undeclared
    other = {**cartpole, "action_space": {"type": "Discrete", "n": 3, "start": 0}}
    why = env_mismatch("cartpole", cartpole, "CartPole-v1", other)
    assert why is not None and why.startswith("the episode declares env 'CartPole-v1' with "
                                              "action_space {'type': 'Discrete', 'n': 3")
    why = env_mismatch("Pendulum-v1", None, "CartPole-v1", cartpole)
    assert why == ("the episode declares env 'CartPole-v1', but the partition was fitted on env "
                   "'Pendulum-v1': serve a partition fitted on 'CartPole-v1'")
