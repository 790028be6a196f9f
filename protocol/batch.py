"""`TransitionBatch`: a recorded set of transitions <s, a, s', r> and its one file format.

Written by `rlguard collect` (clean runs, Algorithm 1) and by the evaluation tools; read by
`rlguard fit`. The file is a NumPy `.npz` read with `allow_pickle=False`. Actions are stored as
(N, action_dim) floats: a discrete action is one column holding its index, a Box action its
components. Version-1 files (one integer action column, no `meta`) stay readable.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rlguard.protocol.errors import RecordFileError

BATCH_FORMAT_VERSION = 2
_READABLE_VERSIONS = (1, 2)
_ARRAYS = ("s", "a", "s_next", "r", "episode", "step", "terminated", "truncated", "label")


@dataclass(frozen=True)
class TransitionBatch:
    """Rows of transitions, episodes back to back, with their episode and step indices.

    `label` is ground truth for evaluation only: 0 = unperturbed, i > 0 = perturbation i.
    `a` may be given as (N,) (one action column) and is kept as (N, action_dim) floats.
    `meta` is JSON-able information about the source (e.g. the env's observation and action
    spaces), carried into the partition fitted on the batch.
    `policies` names the policies that acted (checkpoint hashes or names a user gave), so a
    partition fitted on the batch knows what it was fitted on; empty when unknown.
    """

    domain: str
    s: NDArray[np.float64]  # (N, n)
    a: NDArray[np.float64]  # (N, action_dim)
    s_next: NDArray[np.float64]  # (N, n)
    r: NDArray[np.float64]  # (N,)
    episode: NDArray[np.int64]  # (N,)
    step: NDArray[np.int64]  # (N,)
    terminated: NDArray[np.bool_]  # (N,)
    truncated: NDArray[np.bool_]  # (N,)
    label: NDArray[np.int64]  # (N,)
    meta: dict[str, Any] = field(default_factory=dict)
    policies: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        a = np.asarray(self.a, dtype=np.float64)
        if a.ndim == 1:
            a = a.reshape(-1, 1)
        if a.ndim != 2 or a.shape[1] < 1:
            msg = f"actions must be (N,) or (N, action_dim), got shape {a.shape}"
            raise RecordFileError(msg)
        object.__setattr__(self, "a", a)
        n_rows = len(self.a)
        if self.s.ndim != 2 or self.s_next.shape != self.s.shape:
            shapes = f"{self.s.shape}, {self.s_next.shape}"
            msg = f"s and s_next must share one (N, n) shape, got {shapes}"
            raise RecordFileError(msg)
        for name in _ARRAYS:
            if len(getattr(self, name)) != n_rows:
                msg = f"column {name!r} has {len(getattr(self, name))} rows, expected {n_rows}"
                raise RecordFileError(msg)
        if not (np.isfinite(self.s).all() and np.isfinite(self.s_next).all()):
            raise RecordFileError("states contain NaN or inf")
        if not np.isfinite(self.r).all():
            raise RecordFileError("rewards contain NaN or inf")
        if not np.isfinite(self.a).all():
            raise RecordFileError("actions contain NaN or inf")
        try:
            json.dumps(self.meta)
        except (TypeError, ValueError) as exc:
            msg = f"batch meta is not JSON-serialisable ({exc})"
            raise RecordFileError(msg) from exc
        if any(not isinstance(p, str) or not p for p in self.policies):
            raise RecordFileError("policy identities must be non-empty strings")

    def __len__(self) -> int:
        return len(self.a)

    @property
    def state_dim(self) -> int:
        return int(self.s.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.a.shape[1])

    @property
    def n_episodes(self) -> int:
        return len(np.unique(self.episode))

    def subset(self, mask: NDArray[np.bool_]) -> TransitionBatch:
        """The rows where `mask` holds, in order."""
        return TransitionBatch(domain=self.domain, meta=self.meta, policies=self.policies,
                               **{name: getattr(self, name)[mask] for name in _ARRAYS})

    def renumbered(self, first_episode: int) -> TransitionBatch:
        """The same rows with episodes numbered from `first_episode` on, in their order."""
        _, index = np.unique(self.episode, return_inverse=True)
        fields = {name: getattr(self, name) for name in _ARRAYS}
        fields["episode"] = (index + first_episode).astype(np.int64)
        return TransitionBatch(domain=self.domain, meta=self.meta, policies=self.policies,
                               **fields)

    @classmethod
    def concatenate(cls, batches: list[TransitionBatch]) -> TransitionBatch:
        """Rows of several batches of one domain, in order; their policies, each once."""
        if not batches:
            raise RecordFileError("nothing to concatenate")
        domains = {b.domain for b in batches}
        if len(domains) != 1:
            msg = f"batches of several domains: {sorted(domains)}"
            raise RecordFileError(msg)
        policies = tuple(dict.fromkeys(p for b in batches for p in b.policies))
        return cls(domain=batches[0].domain, meta=batches[0].meta, policies=policies,
                   **{name: np.concatenate([getattr(b, name) for b in batches])
                      for name in _ARRAYS})

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("wb") as f:
            np.savez_compressed(
                f,
                format_version=np.array(BATCH_FORMAT_VERSION),
                domain=np.array(self.domain),
                meta=np.array(json.dumps(self.meta, sort_keys=True)),
                policies=np.array(self.policies, dtype=np.str_),
                **{name: getattr(self, name) for name in _ARRAYS},
            )
        return path

    @classmethod
    def load(cls, path: str | Path) -> TransitionBatch:
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                version = int(data["format_version"])
                if version not in _READABLE_VERSIONS:
                    msg = (f"{path}: batch format version {version}, this rlguard reads "
                           f"{list(_READABLE_VERSIONS)}")
                    raise RecordFileError(msg)
                columns = {name: data[name] for name in _ARRAYS}
                domain = str(data["domain"])
                meta = json.loads(str(data["meta"])) if "meta" in data else {}
                # Optional: files written before policies were recorded have none.
                policies = (tuple(str(p) for p in data["policies"].tolist())
                            if "policies" in data.files else ())
        except FileNotFoundError as exc:
            raise RecordFileError(f"{path}: no such file") from exc
        except (KeyError, ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
            msg = f"{path}: not a readable transition-batch file ({exc})"
            raise RecordFileError(msg) from exc
        if not isinstance(meta, dict):
            msg = f"{path}: batch meta must be a JSON object, got {type(meta).__name__}"
            raise RecordFileError(msg)
        return cls(
            domain=domain,
            meta=meta,
            s=columns["s"].astype(np.float64),
            a=columns["a"].astype(np.float64),
            s_next=columns["s_next"].astype(np.float64),
            r=columns["r"].astype(np.float64),
            episode=columns["episode"].astype(np.int64),
            step=columns["step"].astype(np.int64),
            terminated=columns["terminated"].astype(bool),
            truncated=columns["truncated"].astype(bool),
            label=columns["label"].astype(np.int64),
            policies=policies,
        )
