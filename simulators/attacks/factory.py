"""`make_attack`: resolve a domain's perturbation set, bounds and statistics, build a strategy."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from rlguard.simulators.attacks.base import (
    TARGETS,
    AttackConfigError,
    AttackContext,
    AttackStrategy,
)
from rlguard.simulators.attacks.domain_stats import DOMAIN_STATS
from rlguard.simulators.domains import DOMAINS as DOMAIN_SPECS

if TYPE_CHECKING:
    from rlguard.simulators.victims import Victim

DOMAINS: tuple[str, ...] = tuple(DOMAIN_SPECS)
ATTACK_NAMES: tuple[str, ...] = (
    "none",
    "uniform",
    "strategic",
    "qvalue",
    "mo-0.2",
    "mo-0.7",
    "fgsm",
    "pgd",
    "evasive-greedy",
    "evasive-offset",
    "evasive-drift",
    "evasive-learned",
)
GRADIENT_ATTACKS: tuple[str, ...] = ("fgsm", "pgd")


def is_adaptive(name: str) -> bool:
    """A detector-aware attack (`simulators/attacks/adaptive.py`): what `build_attack` hands to
    `build_adaptive`."""
    return name.startswith("evasive-")


#: The registry's detector-aware attacks, in its order.
ADAPTIVE_NAMES: tuple[str, ...] = tuple(n for n in ATTACK_NAMES if is_adaptive(n))
OPTIONS: frozenset[str] = frozenset(
    {
        "target",
        "vectors",
        "clip",
        "reward_delta",  # any attack
        "trigger",
        "threshold",
        "pick",  # strategic, qvalue (pick also uniform)
        "epsilon",
        "state_std",
        "objective",
        "steps",  # fgsm, pgd
        "path",  # mo-*, evasive-learned (its checkpoint)
        "kappa",
        "stealth",
        "partition",
        "detector",  # evasive-* (epsilon and state_std too)
    }
)


def domain_context(domain: str, **options: Any) -> AttackContext:
    """The domain's facts every strategy needs; `vectors=` overrides the default set."""
    if domain not in DOMAINS:
        raise AttackConfigError(f"unknown domain {domain!r}; expected one of {', '.join(DOMAINS)}")
    from rlguard.simulators.domains import get_domain, make_env

    spec = get_domain(domain)
    vectors = options.get("vectors")
    vectors = np.asarray(spec.perturbations if vectors is None else vectors, dtype=np.float64)
    state_dim = int(spec.state_dim)
    if vectors.ndim != 2 or vectors.shape[1] != state_dim or len(vectors) == 0:
        raise AttackConfigError(
            f"{domain}: perturbation vectors must be (N >= 1, {state_dim}), got {vectors.shape}"
        )
    env = make_env(domain, seed=0)
    try:
        low, high = _bounds(env.observation_space, state_dim)
    finally:
        env.close()
    target = options.get("target", "state")
    if target not in TARGETS:
        raise AttackConfigError(f"unknown attack target {target!r}; expected one of {TARGETS}")
    return AttackContext(
        domain=domain,
        state_dim=state_dim,
        n_actions=int(spec.n_actions),
        vectors=vectors,
        low=low,
        high=high,
        clip=bool(options.get("clip", domain == "grid")),
        target=target,
        reward_delta=float(options.get("reward_delta", -1.0)),
    )


def _bounds(space: Any, state_dim: int) -> tuple[np.ndarray, np.ndarray]:
    if hasattr(space, "low") and hasattr(space, "high"):
        low = np.broadcast_to(np.asarray(space.low, dtype=np.float64), (state_dim,)).copy()
        high = np.broadcast_to(np.asarray(space.high, dtype=np.float64), (state_dim,)).copy()
        return low, high
    if hasattr(space, "n"):  # Discrete: a cell id
        start = float(getattr(space, "start", 0))
        return np.full(state_dim, start), np.full(state_dim, start + float(space.n) - 1)
    return np.full(state_dim, -np.inf), np.full(state_dim, np.inf)


def _stat(domain: str, key: str, options: dict[str, Any], option: str) -> Any:
    if options.get(option) is not None:
        return options[option]
    value = DOMAIN_STATS.get(domain, {}).get(key)
    if value is None:
        raise AttackConfigError(f"{domain}: no stored {key!r}; pass {option}= explicitly")
    return value


def _timed_attack(
    name: str, domain: str, ctx: AttackContext, seed: int | None, options: dict[str, Any]
) -> AttackStrategy:
    """strategic / qvalue. `trigger="flip"` (default) has no threshold and chooses its own
    vector; `"threshold"` is the paper's rule, at the measured clean median unless given, with
    the set's most harmful vector unless `pick="random"` (docs/attacks.md)."""
    from rlguard.simulators.attacks import timed

    trigger = str(options.get("trigger", "flip"))
    cls = timed.StrategicAttack if name == "strategic" else timed.QValueAttack
    if trigger == "flip":
        given = sorted({"threshold", "pick"} & set(options))
        if given:
            raise AttackConfigError(
                f"{name}: option(s) {', '.join(given)} need trigger='threshold'; the flip "
                "trigger fires where a vector changes the victim's action and picks that vector"
            )
        return cls(ctx, seed, trigger="flip")
    key = "st_threshold" if name == "strategic" else "qvalue_threshold"
    threshold = float(_stat(domain, key, options, "threshold"))
    pick = str(options.get("pick", "worst"))
    return cls(ctx, seed, trigger=trigger, threshold=threshold, pick=pick)


def build_attack(
    name: str,
    domain: str,
    *,
    seed: int | None = None,
    victim: Victim | None = None,
    **options: Any,
) -> AttackStrategy:
    if name not in ATTACK_NAMES:
        raise AttackConfigError(
            f"unknown attack {name!r}; expected one of {', '.join(ATTACK_NAMES)}"
        )
    if domain not in DOMAINS:
        raise AttackConfigError(f"unknown domain {domain!r}; expected one of {', '.join(DOMAINS)}")
    unknown = sorted(set(options) - OPTIONS)
    if unknown:  # a misspelt option would otherwise be silently ignored
        raise AttackConfigError(
            f"unknown attack option(s) {', '.join(unknown)}; known: {', '.join(sorted(OPTIONS))}"
        )
    if victim is not None and getattr(victim, "domain", domain) != domain:
        raise AttackConfigError(
            f"victim is for domain {victim.domain!r}, attack asked for {domain!r}"
        )
    if name in GRADIENT_ATTACKS and domain == "grid":
        raise AttackConfigError(
            f"{name} needs a differentiable Q-network; the grid victim is tabular Dyna-Q "
            "(a cell id has no gradient). Use uniform, strategic, qvalue or mo-* on grid."
        )
    ctx = domain_context(domain, **options)
    if is_adaptive(name):
        from rlguard.simulators.attacks.adaptive import build_adaptive

        return build_adaptive(name, ctx, seed, victim, options)
    from rlguard.simulators.attacks import timed

    if name == "none":
        return timed.NoAttack(ctx, seed)
    if name == "uniform":
        return timed.UniformAttack(ctx, seed, pick=str(options.get("pick", "random")))
    if name in ("strategic", "qvalue"):
        return _timed_attack(name, domain, ctx, seed, options)
    if name in GRADIENT_ATTACKS:
        from rlguard.simulators.attacks import gradient

        std = np.asarray(_stat(domain, "state_std", options, "state_std"), dtype=np.float64)
        epsilon = float(options.get("epsilon", DOMAIN_STATS.get(domain, {}).get("epsilon", 0.3)))
        if victim is not None and getattr(victim, "network", None) is None:
            raise AttackConfigError(f"{name} needs a victim with a torch `.network`")
        cls = gradient.FGSMAttack if name == "fgsm" else gradient.PGDAttack
        kwargs: dict[str, Any] = {
            "objective": str(
                options.get("objective", DOMAIN_STATS.get(domain, {}).get("objective", "q"))
            )
        }
        if name == "pgd":
            kwargs["steps"] = int(options.get("steps", 10))
        return cls(ctx, seed, epsilon=epsilon, state_std=std, **kwargs)
    # mo-0.2 / mo-0.7
    from rlguard.simulators.attacks import multiobjective

    w = float(name.split("-", 1)[1])
    return multiobjective.MOAttack.from_checkpoint(ctx, seed, w=w, path=options.get("path"))


def threat_budget(domain: str, epsilon: float | None = None) -> dict[str, np.ndarray]:
    """The threat model's budget in `domain`, as `rlguard.monitor.recovery.PerturbationBudget` takes
    it: the perturbation set; the gradient attacks' L-inf radius (epsilon x clean state std),
    or where they do not apply (the grid) the set's own extent; the observation bounds.
    `epsilon` (clean std): an adaptive attacker's budget instead, on every domain (theirs is
    ||delta / std||_inf <= epsilon on the grid too)."""
    ctx = domain_context(domain)
    stats = DOMAIN_STATS.get(domain, {})
    radius = np.abs(ctx.vectors).max(axis=0)
    std = stats.get("state_std")
    if epsilon is not None:
        if std is None:
            raise AttackConfigError(f"{domain}: no stored state_std for an epsilon budget")
        radius = float(epsilon) * np.asarray(std, dtype=float)
    elif domain != "grid" and std is not None:
        radius = float(stats.get("epsilon", 0.3)) * np.asarray(std, dtype=float)
    return {"vectors": ctx.vectors, "radius": radius, "low": ctx.low, "high": ctx.high}
