"""Victims: the learned policies that the attacks target and the monitor watches.

`DQNVictim` (cartpole, mountaincar, acrobot) wraps a torch Q-network with the paper's sizes;
`.network` is the `torch.nn.Module`, so gradient attacks can differentiate through it, and
`q_values_torch` keeps the autograd graph. `DynaQVictim` (grid) is a tabular Q over the cells.

Checkpoint formats, one per victim kind, each carrying its domain and a format version:

- DQN: a `torch.save` dict (`.pt`) of plain types and tensors, loaded with `weights_only=True`:
  format, format_version, domain, gym_id, state_dim, n_actions, hidden_sizes, obs_offset,
  obs_scale, state_dict, metadata.
- Dyna-Q: a NumPy `.npz` (`allow_pickle=False`): format, format_version, domain, q (cells x
  actions), grid_size, metadata_json.

`load_victim(domain)` loads the shipped `simulators/checkpoints/<domain>.<pt|npz>`;
`load_victim(domain, "heuristic")` gives the hand-written controller (`simulators.heuristics`).
"""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import zipfile
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import nn

from rlguard.simulators.domains import (
    DomainSpec,
    default_checkpoint_path,
    get_domain,
)
from rlguard.simulators.errors import CheckpointError
from rlguard.simulators.grid import GRID_SIZE, obs_to_cells
from rlguard.simulators.heuristics import (
    HEURISTIC,
    HeuristicVictim,
    heuristic_identity,
    heuristic_victim,
)

DQN_FORMAT = "rlguard.dqn"
DYNAQ_FORMAT = "rlguard.dynaq"
CHECKPOINT_FORMAT_VERSION = 1


@runtime_checkable
class Victim(Protocol):
    """A greedy policy over a domain's observations."""

    domain: str
    n_actions: int

    def act(self, obs: ArrayLike) -> int:
        """The greedy action for one observation."""
        ...

    def q_values(self, obs: ArrayLike) -> NDArray[np.float64]:
        """Q-values: (n_actions,) for one observation, (N, n_actions) for a batch."""
        ...


class QNetwork(nn.Module):
    """MLP Q-network with a fixed input normalisation (buffers, so it travels in state_dict)."""

    def __init__(
        self,
        state_dim: int,
        hidden_sizes: tuple[int, ...],
        n_actions: int,
        obs_offset: tuple[float, ...] | None = None,
        obs_scale: tuple[float, ...] | None = None,
    ) -> None:
        super().__init__()
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        offset = obs_offset if obs_offset is not None else (0.0,) * state_dim
        scale = obs_scale if obs_scale is not None else (1.0,) * state_dim
        self.register_buffer("obs_offset", torch.tensor(offset, dtype=torch.float32))
        self.register_buffer("obs_scale", torch.tensor(scale, dtype=torch.float32))
        layers: list[nn.Module] = []
        width = state_dim
        for hidden in hidden_sizes:
            layers += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        layers.append(nn.Linear(width, n_actions))
        self.layers = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.layers((obs - self.obs_offset) / self.obs_scale)


def build_q_network(spec: DomainSpec, hidden_sizes: tuple[int, ...] | None = None) -> QNetwork:
    """The paper's Q-network for `spec` (e.g. cartpole 4x24x48x2), or other hidden sizes."""
    hidden = spec.hidden_sizes if hidden_sizes is None else hidden_sizes
    return QNetwork(spec.state_dim, hidden, spec.n_actions, spec.obs_offset, spec.obs_scale)


class DQNVictim:
    """Greedy policy of a DQN Q-network."""

    def __init__(
        self, domain: str, network: QNetwork, metadata: dict[str, Any] | None = None
    ) -> None:
        self.spec = get_domain(domain)
        self.domain = self.spec.name
        self.n_actions = self.spec.n_actions
        self.network = network.eval()
        self.metadata: dict[str, Any] = dict(metadata or {})

    def q_values_torch(self, obs: torch.Tensor) -> torch.Tensor:
        """Q-values with the autograd graph kept (for gradient attacks); (..., state_dim) in."""
        return self.network(obs.to(torch.float32))

    def q_values(self, obs: ArrayLike) -> NDArray[np.float64]:
        array = np.asarray(obs, dtype=np.float32)
        if array.shape[-1] != self.spec.state_dim or array.ndim not in (1, 2):
            msg = f"{self.domain}: expected ({self.spec.state_dim},) or (N, {self.spec.state_dim})"
            raise ValueError(f"{msg} observations, got shape {array.shape}")
        layers = self._plain_layers()
        with torch.inference_mode():
            x = torch.from_numpy(array)
            if layers is None:
                q = self.network(x)
            else:  # the module's own operations, without its call machinery
                (offset, scale), *layers = layers
                q = (x - offset) / scale
                for i, (weight, bias) in enumerate(layers):
                    q = torch.nn.functional.linear(q, weight, bias)
                    if i < len(layers) - 1:
                        q = torch.relu(q)
        return q.numpy().astype(np.float64)

    def _plain_layers(self) -> list[Any] | None:
        """(obs offset, obs scale), then the (weight, bias) of each layer of a `QNetwork` of
        Linear layers with ReLU between them: its forward as plain calls on the same tensors
        (detached views of its storage: the same operations, the same values, without the
        module machinery's per-call cost); None for any other network."""
        cached = self.__dict__.get("_layers", False)
        if cached is not False:
            return cached  # type: ignore[no-any-return]
        mods = list(self.network.layers) if isinstance(self.network, QNetwork) else []
        linear = mods[0::2]
        plain = (len(mods) % 2 == 1 and all(isinstance(m, nn.Linear) for m in linear)
                 and all(isinstance(m, nn.ReLU) for m in mods[1::2])
                 and all(m.bias is not None for m in linear))
        net = self.network
        layers = ([(net.obs_offset.detach(), net.obs_scale.detach()),
                   *((m.weight.detach(), m.bias.detach()) for m in linear)] if plain else None)
        self.__dict__["_layers"] = layers
        return layers

    def act(self, obs: ArrayLike) -> int:
        return int(np.argmax(self.q_values(obs)))

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        spec = self.spec
        payload = {
            "format": DQN_FORMAT,
            "format_version": CHECKPOINT_FORMAT_VERSION,
            "domain": spec.name,
            "gym_id": spec.gym_id,
            "state_dim": spec.state_dim,
            "n_actions": spec.n_actions,
            "hidden_sizes": list(self.network.hidden_sizes),
            "obs_offset": list(spec.obs_offset),
            "obs_scale": list(spec.obs_scale),
            "state_dict": {k: v.detach().clone() for k, v in self.network.state_dict().items()},
            "metadata": _plain_metadata(self.metadata),
        }
        # through a buffer, so the archive's inner name (the file's stem) does not enter the
        # bytes: the same weights always give the same file, wherever it is written
        buffer = io.BytesIO()
        torch.save(payload, buffer)
        path.write_bytes(buffer.getvalue())
        return path

    @classmethod
    def load(cls, path: str | Path, domain: str | None = None) -> DQNVictim:
        path = Path(path)
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError as exc:
            raise CheckpointError(f"{path}: no such checkpoint") from exc
        except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError) as exc:
            raise CheckpointError(f"{path}: not a readable DQN checkpoint ({exc})") from exc
        if not isinstance(payload, dict) or payload.get("format") != DQN_FORMAT:
            raise CheckpointError(f"{path}: not an rlguard DQN checkpoint")
        _check_version(path, payload.get("format_version"))
        saved_domain = str(payload.get("domain"))
        _check_domain(path, saved_domain, domain)
        spec = get_domain(saved_domain)
        try:
            hidden = tuple(payload["hidden_sizes"])
            obs_offset, obs_scale = tuple(payload["obs_offset"]), tuple(payload["obs_scale"])
        except (KeyError, TypeError) as exc:
            msg = f"{path}: checkpoint lacks its network description ({exc})"
            raise CheckpointError(msg) from exc
        # Hidden sizes are the checkpoint's own (a retrained agent may differ from Table 1).
        shape = (payload.get("state_dim"), payload.get("n_actions"))
        if shape != (spec.state_dim, spec.n_actions) or not hidden or min(hidden) < 1:
            msg = f"{path}: network {(*shape, hidden)} does not match domain {spec.name!r}"
            raise CheckpointError(msg)
        network = QNetwork(spec.state_dim, hidden, spec.n_actions, obs_offset, obs_scale)
        try:
            network.load_state_dict(payload["state_dict"])
        except (RuntimeError, KeyError) as exc:
            raise CheckpointError(f"{path}: weights do not fit the network ({exc})") from exc
        return cls(saved_domain, network, dict(payload.get("metadata", {})))


class DynaQVictim:
    """Greedy policy of a tabular Q over the grid's cells (ties go to the lowest action)."""

    def __init__(
        self,
        q_table: NDArray[np.float64],
        domain: str = "grid",
        grid_size: int = GRID_SIZE,
        metadata: dict[str, Any] | None = None,
    ) -> None:
        self.spec = get_domain(domain)
        self.domain = self.spec.name
        self.n_actions = self.spec.n_actions
        self.grid_size = grid_size
        q_table = np.asarray(q_table, dtype=np.float64)
        if q_table.shape != (grid_size * grid_size, self.n_actions):
            expected = (grid_size * grid_size, self.n_actions)
            raise CheckpointError(f"Q-table shape {q_table.shape}, expected {expected}")
        self.q_table = q_table
        self.metadata: dict[str, Any] = dict(metadata or {})

    def cells(self, obs: ArrayLike) -> NDArray[np.int64]:
        """Cell ids of (x, y) observations; perturbed positions are rounded and clipped."""
        return obs_to_cells(np.asarray(obs, dtype=np.float64), self.grid_size)

    def q_values(self, obs: ArrayLike) -> NDArray[np.float64]:
        array = np.asarray(obs, dtype=np.float64)
        if array.shape[-1] != 2 or array.ndim not in (1, 2):
            raise ValueError(f"grid: expected (2,) or (N, 2) observations, got {array.shape}")
        return self.q_table[self.cells(array)].copy()

    def act(self, obs: ArrayLike) -> int:
        return int(np.argmax(self.q_values(obs)))

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("wb") as f:
            np.savez_compressed(
                f,
                format=np.array(DYNAQ_FORMAT),
                format_version=np.array(CHECKPOINT_FORMAT_VERSION),
                domain=np.array(self.domain),
                q=self.q_table,
                grid_size=np.array(self.grid_size),
                metadata_json=np.array(json.dumps(_plain_metadata(self.metadata))),
            )
        return path

    @classmethod
    def load(cls, path: str | Path, domain: str | None = None) -> DynaQVictim:
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                if str(data["format"]) != DYNAQ_FORMAT:
                    raise CheckpointError(f"{path}: not an rlguard Dyna-Q checkpoint")
                _check_version(path, int(data["format_version"]))
                saved_domain = str(data["domain"])
                q_table = data["q"].astype(np.float64)
                grid_size = int(data["grid_size"])
                metadata = json.loads(str(data["metadata_json"]))
        except FileNotFoundError as exc:
            raise CheckpointError(f"{path}: no such checkpoint") from exc
        except (KeyError, ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
            raise CheckpointError(f"{path}: not a readable Dyna-Q checkpoint ({exc})") from exc
        _check_domain(path, saved_domain, domain)
        if not np.isfinite(q_table).all():
            raise CheckpointError(f"{path}: Q-table contains NaN or inf")
        return cls(q_table, saved_domain, grid_size, metadata)


def _plain_metadata(metadata: dict[str, Any]) -> dict[str, Any]:
    """Metadata restricted to JSON-able scalars, so both formats (and weights_only) accept it."""
    plain: dict[str, Any] = {}
    for key, value in metadata.items():
        if isinstance(value, bool | int | float | str) or value is None:
            plain[str(key)] = value
        else:
            plain[str(key)] = str(value)
    return plain


def _check_version(path: Path, version: object) -> None:
    if version != CHECKPOINT_FORMAT_VERSION:
        msg = f"{path}: checkpoint format version {version!r}, expected {CHECKPOINT_FORMAT_VERSION}"
        raise CheckpointError(msg)


def _check_domain(path: Path, saved: str, expected: str | None) -> None:
    if expected is not None and saved != expected:
        raise CheckpointError(f"{path}: checkpoint is for domain {saved!r}, not {expected!r}")


def policy_identity(domain: str, path: str | Path | None = None) -> str:
    """A victim's identity on the bus and in partition files: its checkpoint's SHA-256.

    Saving is byte-deterministic, so the same weights give the same identity wherever they lie.
    The hand-written controller (`path` = "heuristic") is `heuristic:<domain>`.
    """
    spec = get_domain(domain)
    if path is not None and str(path) == HEURISTIC:
        return heuristic_identity(spec.name)
    checkpoint = Path(path) if path is not None else default_checkpoint_path(spec.name)
    try:
        digest = hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    except OSError as exc:
        raise CheckpointError(f"{checkpoint}: cannot read the checkpoint ({exc})") from exc
    return f"sha256:{digest}"


def load_victim(
    domain: str, path: str | Path | None = None
) -> DQNVictim | DynaQVictim | HeuristicVictim:
    """Load `domain`'s victim from `path`, or the shipped checkpoint when `path` is None.

    `path` = "heuristic" is the domain's hand-written controller (`rlguard.simulators.heuristics`).
    A checkpoint of another domain or victim kind, or a corrupt file, is a `CheckpointError`.
    """
    spec = get_domain(domain)
    if path is not None and str(path) == HEURISTIC:
        return heuristic_victim(spec.name)
    checkpoint = Path(path) if path is not None else default_checkpoint_path(spec.name)
    if spec.algorithm == "dynaq":
        return DynaQVictim.load(checkpoint, domain=spec.name)
    return DQNVictim.load(checkpoint, domain=spec.name)
