"""Policy specs: the one place a `--policy KIND:PATH` string becomes a policy.

`POLICY_KINDS` maps a prefix to its loader, `load_policy("torch:agent.pt", ...)` picks it. A
loader takes the path, the name of the env (a domain or a gymnasium id) and the env's
observation and action spaces, and returns a policy with `act(obs) -> action` and, for a
discrete action space, `q_values(obs)` (the action preferences attacks read).

- `torch:PATH.pt`: a TorchScript module mapping an observation batch (N, obs_dim) float32 to
  action preferences (N, n_actions) (Q-values or logits; the policy acts greedily on them) or to
  actions (N,) (integers). Only torch is needed to run it, whoever trained it.
- `sb3:PATH.zip`: a Stable-Baselines3 checkpoint of any algorithm, deterministic actions
  (`rlguard.simulators.sb3`; the `sb3` extra).
"""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from rlguard.simulators.errors import CheckpointError
from rlguard.simulators.sb3 import load_sb3_policy

__all__ = [
    "POLICY_KINDS", "PolicyLoader", "TorchPolicy", "is_policy_spec", "load_domain_policy",
    "load_policy",
]

PolicyLoader = Callable[[Path, str, gym.Space[Any], gym.Space[Any]], Any]


class TorchPolicy:
    """A TorchScript policy over a Box observation and a Discrete action space.

    `outputs` is "preferences" (one value per action: greedy on them) or "actions" (the module
    returns the action itself; `q_values` is then its one-hot vector, so attacks that read
    preferences still see which action the policy takes).
    """

    def __init__(self, module: torch.jit.ScriptModule, domain: str, state_dim: int,
                 n_actions: int, outputs: str, path: Path) -> None:
        self.module = module.eval()
        self.domain = domain
        self.state_dim = state_dim
        self.n_actions = n_actions
        self.outputs = outputs
        self.path = path
        # the identity a batch and a partition record: the file's hash, as for our checkpoints
        self.identity = f"sha256:{hashlib.sha256(path.read_bytes()).hexdigest()}"

    def _batch(self, obs: ArrayLike) -> tuple[NDArray[np.float32], bool]:
        array = np.asarray(obs, dtype=np.float32)
        if array.shape[-1:] != (self.state_dim,) or array.ndim not in (1, 2):
            msg = (f"{self.path}: expected ({self.state_dim},) or (N, {self.state_dim})"
                   f" observations, got shape {array.shape}")
            raise ValueError(msg)
        return np.atleast_2d(array), array.ndim == 1

    def q_values_torch(self, obs: torch.Tensor) -> torch.Tensor:
        """Preferences with the autograd graph kept (gradient attacks); (..., state_dim) in."""
        out = self.module(obs.to(torch.float32))
        if self.outputs == "actions":
            return torch.nn.functional.one_hot(out.long().reshape(-1), self.n_actions).float()
        return out

    def q_values(self, obs: ArrayLike) -> NDArray[np.float64]:
        batch, single = self._batch(obs)
        with torch.no_grad():
            out = self.module(torch.from_numpy(batch))
        if self.outputs == "actions":
            q = np.eye(self.n_actions)[out.long().reshape(-1).numpy()]
        else:
            q = out.numpy().astype(np.float64)
        return q[0] if single else q

    def act(self, obs: ArrayLike) -> int:
        return int(np.argmax(self.q_values(obs)))

    def __call__(self, obs: ArrayLike) -> int:
        return self.act(obs)


def _spaces(path: Path, observation_space: gym.Space[Any],
            action_space: gym.Space[Any]) -> tuple[int, int]:
    if not isinstance(action_space, gym.spaces.Discrete):
        raise CheckpointError(f"{path}: a torch: policy needs a Discrete action space, "
                              f"the env has {action_space}")
    if not isinstance(observation_space, gym.spaces.Box):
        raise CheckpointError(f"{path}: a torch: policy needs a Box observation space, "
                              f"the env has {observation_space}")
    return int(np.prod(observation_space.shape)), int(action_space.n)


def load_torch_policy(path: Path, env_name: str, observation_space: gym.Space[Any],
                      action_space: gym.Space[Any]) -> TorchPolicy:
    """Load a TorchScript policy and check, on a probe batch drawn from the observation space,
    that its input and output fit the env (a clear `CheckpointError` otherwise)."""
    state_dim, n_actions = _spaces(path, observation_space, action_space)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such TorchScript policy file")
    try:
        with warnings.catch_warnings():  # torch 2.13 calls TorchScript deprecated: still loads
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(str(path), map_location="cpu")
    except (RuntimeError, ValueError, OSError) as exc:
        raise CheckpointError(f"{path}: not a TorchScript module ({exc})") from exc
    probe = _probe(observation_space, state_dim)
    try:
        with torch.no_grad():
            out = module(torch.from_numpy(probe))
    except Exception as exc:  # a scripted module raises its own error kinds
        msg = (f"{path}: the module does not take a ({len(probe)}, {state_dim}) float32 "
               f"observation batch of {env_name} ({type(exc).__name__}: {exc})")
        raise CheckpointError(msg) from exc
    if not isinstance(out, torch.Tensor):
        raise CheckpointError(f"{path}: the module returns {type(out).__name__}, not a tensor")
    outputs = _output_kind(path, out, len(probe), n_actions, env_name)
    return TorchPolicy(module, env_name, state_dim, n_actions, outputs, path)


def _probe(observation_space: gym.Space[Any], state_dim: int) -> NDArray[np.float32]:
    """Four observations from the space (its bounds clipped to +-10 where unbounded)."""
    low = np.clip(np.asarray(observation_space.low, np.float64).reshape(-1), -10, 10)
    high = np.clip(np.asarray(observation_space.high, np.float64).reshape(-1), -10, 10)
    rng = np.random.default_rng(0)
    return rng.uniform(low, high, size=(4, state_dim)).astype(np.float32)


def _output_kind(path: Path, out: torch.Tensor, n: int, n_actions: int, env_name: str) -> str:
    if out.shape == (n, n_actions) and out.is_floating_point():
        if not torch.isfinite(out).all():
            raise CheckpointError(f"{path}: the module returns NaN or inf preferences")
        return "preferences"
    if out.shape in ((n,), (n, 1)) and not out.is_floating_point():
        if out.min() < 0 or out.max() >= n_actions:
            msg = f"{path}: the module returns actions outside 0..{n_actions - 1} of {env_name}"
            raise CheckpointError(msg)
        return "actions"
    msg = (f"{path}: for a batch of {n} observations the module returns {tuple(out.shape)} "
           f"{out.dtype}; {env_name} needs ({n}, {n_actions}) float preferences or ({n},) "
           "integer actions")
    raise CheckpointError(msg)


POLICY_KINDS: dict[str, PolicyLoader] = {"torch": load_torch_policy, "sb3": load_sb3_policy}
"""Policy kinds by prefix (`KIND:PATH`). Another kind registers its loader here."""


def is_policy_spec(spec: str) -> bool:
    """Whether `spec` names a registered kind (`torch:agent.pt`), not a module:callable."""
    kind, sep, _ = spec.partition(":")
    return bool(sep) and kind in POLICY_KINDS


def load_policy(spec: str, env_name: str, observation_space: gym.Space[Any],
                action_space: gym.Space[Any]) -> Any:
    """The policy a `KIND:PATH` spec names, checked against the env's spaces."""
    kind, sep, path = spec.partition(":")
    if not sep or kind not in POLICY_KINDS or not path:
        known = ", ".join(f"{k}:PATH" for k in sorted(POLICY_KINDS))
        raise CheckpointError(f"policy {spec!r}: expected one of {known}")
    return POLICY_KINDS[kind](Path(path), env_name, observation_space, action_space)


def load_domain_policy(spec: str, domain: str) -> Any:
    """`load_policy` for one of our domains (its env's spaces), e.g. for the harness."""
    from rlguard.simulators.domains import get_domain, make_env

    name = get_domain(domain).name
    env = make_env(name)
    try:
        return load_policy(spec, name, env.observation_space, env.action_space)
    finally:
        env.close()
