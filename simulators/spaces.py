"""Observation and action spaces as rlguard sees them: flat float vectors, described in JSON.

A Box observation is its flattened components; a Discrete observation is one component (its
index). A Discrete action is one feature (its index), a Box action its flattened components.
`describe_spaces(env)` is what a batch and the partition fitted on it record, and
`check_spaces(recorded, env)` is the one comparison that says which space differs.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from rlguard.simulators.errors import DomainError

#: The key under which a batch's or a partition's `meta` holds the spaces.
SPACES_KEY = "spaces"


class SpaceMismatchError(DomainError):
    """An env whose spaces differ from those a partition (or batch) was made on."""


def describe_space(space: gym.Space[Any]) -> dict[str, Any]:
    """A Box or Discrete space as a JSON-able dict; any other space is an error."""
    if isinstance(space, gym.spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, gym.spaces.Box):
        return {
            "type": "Box",
            "shape": [int(d) for d in space.shape],
            "low": np.asarray(space.low, dtype=np.float64).ravel().tolist(),
            "high": np.asarray(space.high, dtype=np.float64).ravel().tolist(),
        }
    msg = f"unsupported space {space}: rlguard takes Box or Discrete spaces"
    raise DomainError(msg)


def space_dim(description: dict[str, Any]) -> int:
    """How many features a described space contributes to a transition row."""
    if description["type"] == "Discrete":
        return 1
    return int(np.prod(description["shape"], dtype=np.int64))


def describe_spaces(env: gym.Env[Any, Any]) -> dict[str, Any]:
    """The env's observation and action spaces, as recorded in a batch's and a partition's meta."""
    return {
        "observation_space": describe_space(env.observation_space),
        "action_space": describe_space(env.action_space),
    }


def check_spaces(recorded: dict[str, Any], env: gym.Env[Any, Any], where: str) -> None:
    """Raise `SpaceMismatchError` naming the space that differs from the recorded one."""
    actual = describe_spaces(env)
    for name in ("observation_space", "action_space"):
        if name in recorded and recorded[name] != actual[name]:
            msg = (f"{where} was made on {name} {recorded[name]}, but the env has "
                   f"{actual[name]}")
            raise SpaceMismatchError(msg)


def canonical_env_id(env_id: str) -> str:
    """One of our domains' names as its gymnasium id (`cartpole` -> `CartPole-v1`), so a
    partition fitted on a domain matches an env made from its gymnasium id; others as given."""
    from rlguard.simulators.domains import DOMAINS

    spec = DOMAINS.get(env_id)
    return spec.gym_id if spec is not None else env_id


def env_mismatch(fitted_env: str, fitted_spaces: dict[str, Any] | None, env_id: str,
                 spaces: dict[str, Any] | None) -> str | None:
    """Why an episode of env `env_id` with `spaces` cannot be scored against a partition
    fitted on `fitted_env` with `fitted_spaces`; None when it can (what is not declared or
    not recorded is not compared)."""
    if fitted_spaces is not None and spaces is not None:
        for name in ("observation_space", "action_space"):
            if name in fitted_spaces and fitted_spaces[name] != spaces.get(name):
                return (f"the episode declares env {env_id!r} with {name} {spaces.get(name)}, "
                        f"but the partition was fitted on env {fitted_env!r} with "
                        f"{fitted_spaces[name]}: serve a partition fitted on {env_id!r}")
    if canonical_env_id(fitted_env) != canonical_env_id(env_id):
        return (f"the episode declares env {env_id!r}, but the partition was fitted on env "
                f"{fitted_env!r}: serve a partition fitted on {env_id!r}")
    return None


def is_discrete(description: dict[str, Any] | None) -> bool:
    """A described action space is discrete (no description: one of our discrete domains)."""
    return description is None or description["type"] == "Discrete"


def flat_observation(space: gym.Space[Any], observation: Any) -> NDArray[np.float64]:
    """An observation as the flat float vector a transition carries."""
    if isinstance(space, gym.spaces.Discrete):
        return np.array([float(observation)], dtype=np.float64)
    return np.asarray(observation, dtype=np.float64).ravel()


def check_action(space: gym.Space[Any], action: Any, where: str) -> None:
    """Raise `SpaceMismatchError` unless `action` is of the space's kind and shape (a Discrete
    index, or a Box array of its shape): a policy of another env gets this, not gymnasium's
    AssertionError. Bounds are the env's business (most clip)."""
    if isinstance(space, gym.spaces.Discrete):
        value = np.asarray(action)
        if value.shape in ((), (1,)) and np.issubdtype(value.dtype, np.integer):
            return
        expected = f"an integer index of {space}"
    else:
        value = np.asarray(action)
        if value.shape == space.shape and np.issubdtype(value.dtype, np.number):
            return
        expected = f"an array of shape {space.shape} for {space}"
    msg = (f"{where} returned {action!r} (shape {value.shape}, dtype {value.dtype}); the env "
           f"takes {expected}")
    raise SpaceMismatchError(msg)


def action_value(space: gym.Space[Any], action: Any) -> int | list[float]:
    """An action as a transition carries it: a Discrete index, or a Box's flat components."""
    if isinstance(space, gym.spaces.Discrete):
        return int(action)
    return np.asarray(action, dtype=np.float64).ravel().tolist()


def make_space(description: dict[str, Any]) -> gym.Space[Any]:
    """The gymnasium space `describe_space` described (a Box as float32, gymnasium's default:
    the description keeps bounds, not the dtype)."""
    if description.get("type") == "Discrete":
        return gym.spaces.Discrete(int(description["n"]), start=int(description.get("start", 0)))
    if description.get("type") == "Box":
        shape = tuple(int(d) for d in description["shape"])
        low = np.asarray(description["low"], dtype=np.float64).reshape(shape)
        high = np.asarray(description["high"], dtype=np.float64).reshape(shape)
        return gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), shape=shape,
                              dtype=np.float32)
    msg = f"unsupported space description {description}: rlguard takes Box or Discrete spaces"
    raise DomainError(msg)
