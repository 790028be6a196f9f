"""Attack strategies on a victim's perceived state, action or reward (see docs/attacks.md)."""

from rlguard.simulators.attacks.base import (
    INDEX_ACTION,
    INDEX_GRADIENT,
    INDEX_NONE,
    INDEX_REWARD,
    AttackConfigError,
    AttackDecision,
    AttackStrategy,
    executed_action,
    make_attack,
    perceive,
    perceived_reward,
)
from rlguard.simulators.attacks.factory import ATTACK_NAMES, DOMAINS

__all__ = [
    "ATTACK_NAMES",
    "DOMAINS",
    "INDEX_ACTION",
    "INDEX_GRADIENT",
    "INDEX_NONE",
    "INDEX_REWARD",
    "AttackConfigError",
    "AttackDecision",
    "AttackStrategy",
    "executed_action",
    "make_attack",
    "perceive",
    "perceived_reward",
]
