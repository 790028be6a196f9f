"""A Stable-Baselines3 checkpoint (`model.save(...)`'s zip) as a policy: deterministic actions.

Any algorithm of stable-baselines3 (and of sb3-contrib, if installed) loads; a zip does not
name its algorithm, so each is tried in turn and the first that loads it acts (algorithms
sharing a policy class, PPO and A2C, act alike: deterministic actions come from the policy
network alone). The checkpoint's spaces must be the env's. Needs the `sb3` extra
(`pip install 'rlguard[sb3]'`).
"""

from __future__ import annotations

import hashlib
import importlib
import logging
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from rlguard.simulators.errors import CheckpointError, DomainError
from rlguard.simulators.spaces import SpaceMismatchError, describe_space

log = logging.getLogger(__name__)

#: (module, class) of every algorithm tried, stable-baselines3's first.
ALGORITHMS: tuple[tuple[str, str], ...] = (
    ("stable_baselines3", "PPO"), ("stable_baselines3", "A2C"), ("stable_baselines3", "DQN"),
    ("stable_baselines3", "SAC"), ("stable_baselines3", "TD3"), ("stable_baselines3", "DDPG"),
    ("sb3_contrib", "TQC"), ("sb3_contrib", "QRDQN"), ("sb3_contrib", "TRPO"),
    ("sb3_contrib", "ARS"), ("sb3_contrib", "CrossQ"),
)


class Sb3PolicyError(CheckpointError):
    """An SB3 checkpoint that cannot act here: missing, unreadable, of another env's spaces."""


def _algorithms() -> list[tuple[str, type[Any]]]:
    try:
        importlib.import_module("stable_baselines3")
    except ImportError as exc:
        msg = ("an sb3: policy needs stable-baselines3: pip install 'rlguard[sb3]' "
               f"({exc})")
        raise Sb3PolicyError(msg) from exc
    found = []
    for module_name, name in ALGORITHMS:
        try:
            found.append((name, getattr(importlib.import_module(module_name), name)))
        except (ImportError, AttributeError):
            continue  # sb3-contrib not installed, or an older release without it
    return found


class Sb3Policy:
    """The deterministic policy of an SB3 checkpoint, for an env of its spaces."""

    def __init__(self, path: Path, env_id: str, observation_space: gym.Space[Any],
                 action_space: gym.Space[Any]) -> None:
        path = Path(path)
        if not path.is_file():
            msg = (f"sb3 checkpoint {path} not found: expected the .zip that an SB3 model's"
                   " save() wrote")
            raise Sb3PolicyError(msg)
        if not zipfile.is_zipfile(path) or not {"data", "policy.pth"} <= set(
                zipfile.ZipFile(path).namelist()):
            msg = (f"{path} is not an SB3 checkpoint: expected a zip holding 'data' and "
                   "'policy.pth' (an SB3 model's save())")
            raise Sb3PolicyError(msg)
        self.path = path
        # The identity a batch and a partition record: the file's hash (as for torch: ones).
        self.identity = f"sha256:{hashlib.sha256(path.read_bytes()).hexdigest()}"
        self.algorithm, self.model = self._load(path)
        where = f"sb3 checkpoint {path} ({self.algorithm})"
        for name, theirs, ours in (("observation_space", self.model.observation_space,
                                    observation_space),
                                   ("action_space", self.model.action_space, action_space)):
            if _described(theirs) != _described(ours):
                msg = (f"{where} was trained on {name} {theirs}, but env {env_id!r} has "
                       f"{ours}: use a checkpoint of {env_id!r}")
                raise SpaceMismatchError(msg)
        self.discrete = isinstance(action_space, gym.spaces.Discrete)

    @staticmethod
    def _load(path: Path) -> tuple[str, Any]:
        errors = []
        algorithms = _algorithms()
        for name, algorithm in algorithms:
            try:
                return name, algorithm.load(path, device="cpu")
            except Exception as exc:  # any failure: try the next algorithm
                errors.append(f"{name}: {type(exc).__name__}: {str(exc)[:120]}")
        tried = ", ".join(name for name, _ in algorithms)
        msg = (f"{path}: no algorithm the sb3 extra has loads this checkpoint (tried {tried};"
               f" sb3-contrib's load with it installed). Errors: {'; '.join(errors)}")
        raise Sb3PolicyError(msg)

    def act(self, observation: Any) -> Any:
        action, _ = self.model.predict(np.asarray(observation), deterministic=True)
        return int(action) if self.discrete else np.asarray(action)

    __call__ = act


def _described(space: gym.Space[Any]) -> dict[str, Any] | str:
    try:
        return describe_space(space)
    except DomainError:
        return str(space)  # a space rlguard does not take: compared as text, then refused


def load_sb3_policy(path: Path, env_id: str, observation_space: gym.Space[Any],
                    action_space: gym.Space[Any]) -> Sb3Policy:
    """The `sb3:PATH` policy kind (see `Sb3Policy`)."""
    return Sb3Policy(path, env_id, observation_space, action_space)
