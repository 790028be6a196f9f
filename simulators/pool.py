"""The agent pools: agents of each domain that no partition was fitted on.

`simulators/checkpoints/pool/manifest.json` names every agent, its domain, its pool, its
TorchScript file (`torch:PATH`, `rlguard.simulators.policies`), the epsilon-noise it acts with, its
origin (library, algorithm, hyperparameters, seed) and its clean return. Three pools, kept in
separate directories, their figures always reported apart:

- `validation`: may steer design choices (which score, rule or fit a partition uses);
- `test`: meant for no choice, but its misses motivated the -any threshold change of
  2026-12-20, so it no longer tests that change cleanly;
- `unseen`: agents defined after that change, before any of them played beside a partition.

`benchmarks/agent_pool.py` (`make agent-pool`) regenerates all three from scratch.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rlguard.simulators.errors import CheckpointError

__all__ = [
    "MANIFEST_NAME", "POOLS", "POOL_DIR", "RETURN_EPISODES", "RETURN_SEED", "PoolAgent",
    "agent_policy", "clean_return", "load_pool",
]

POOL_DIR = Path(__file__).resolve().parent / "checkpoints" / "pool"
MANIFEST_NAME = "manifest.json"
POOLS = ("validation", "test", "unseen")
#: The manifest's clean return: mean over this many episodes from this seed (no fit uses it).
RETURN_EPISODES = 20
RETURN_SEED = 900_000


@dataclass(frozen=True)
class PoolAgent:
    """One manifest entry."""

    name: str
    domain: str
    pool: str
    path: Path
    epsilon: float
    hold: float
    clean_return: float
    origin: dict[str, Any]

    @property
    def spec(self) -> str:
        """The policy spec of the agent's network (without its epsilon-noise)."""
        return f"torch:{self.path}"


def _entry_policy(path: Path, domain: str, epsilon: float, hold: float, seed: int) -> Any:
    from rlguard.simulators.collect import EpsilonGreedy
    from rlguard.simulators.policies import load_domain_policy

    policy = load_domain_policy(f"torch:{path}", domain)
    return EpsilonGreedy(policy, epsilon, seed, hold) if epsilon > 0.0 else policy


def agent_policy(entry: dict[str, Any] | PoolAgent, root: Path = POOL_DIR, seed: int = 0) -> Any:
    """The acting policy of a manifest entry: its network, epsilon-noisy when it says so
    (the noise seeded with `seed`)."""
    if isinstance(entry, PoolAgent):
        return _entry_policy(entry.path, entry.domain, entry.epsilon, entry.hold, seed)
    return _entry_policy(root / entry["file"], entry["domain"], float(entry["epsilon"]),
                         float(entry["hold"]), seed)


def clean_return(policy: Any, domain: str, episodes: int = RETURN_EPISODES,
                 seed: int = RETURN_SEED) -> dict[str, float]:
    """Mean return and length over `episodes` clean episodes, and how often the agent switches
    action from one step to the next (1: every step, chattering; near 0: smooth)."""
    from rlguard.simulators.collect import collect_clean

    batch = collect_clean(policy, domain, episodes, seed, progress=False)
    returns = np.bincount(batch.episode, weights=batch.r)
    same_episode = batch.episode[1:] == batch.episode[:-1]
    switched = (batch.a[1:, 0] != batch.a[:-1, 0]) & same_episode
    return {"clean_return": float(returns.mean()), "clean_return_std": float(returns.std()),
            "clean_length": float(np.bincount(batch.episode).mean()),
            "switch_rate": float(switched.sum() / max(1, same_episode.sum()))}


def load_pool(domain: str | None = None, pool: str | None = None,
              root: Path = POOL_DIR) -> list[PoolAgent]:
    """The manifest's agents, those of `domain` and `pool` when given, in manifest order."""
    if pool is not None and pool not in POOLS:
        raise CheckpointError(f"unknown pool {pool!r}; pools: {', '.join(POOLS)}")
    path = root / MANIFEST_NAME
    try:
        manifest = json.loads(path.read_text())
        entries = manifest["agents"]
    except FileNotFoundError as exc:
        raise CheckpointError(f"{path}: no agent pool manifest (make agent-pool)") from exc
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}: not an agent pool manifest ({exc})") from exc
    agents = [PoolAgent(e["name"], e["domain"], e["pool"], root / e["file"],
                        float(e["epsilon"]), float(e["hold"]), float(e["clean_return"]),
                        dict(e["origin"])) for e in entries]
    return [a for a in agents
            if (domain is None or a.domain == domain) and (pool is None or a.pool == pool)]
