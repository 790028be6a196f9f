"""The settings of `rlguard pool` (`rlguard.evaluation.pool_transfer`), importable without the
agents' frameworks: the CLI reads its defaults from here at start-up."""

from __future__ import annotations

from dataclasses import dataclass

from rlguard.simulators.pool import POOLS

__all__ = ["DEFAULT_POOL_ATTACKS", "POOL_SEED", "PoolConfig"]

DEFAULT_POOL_ATTACKS = ("uniform", "mo-0.7", "strategic", "qvalue")
POOL_SEED = 600_000  # far from every fit (10_000-47_000), the tests and the manifest (900_000)


@dataclass(frozen=True)
class PoolConfig:
    clean_episodes: int = 20
    attack_episodes: int = 5
    attacks: tuple[str, ...] = DEFAULT_POOL_ATTACKS
    seed: int = POOL_SEED
    pools: tuple[str, ...] = POOLS
