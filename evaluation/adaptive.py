"""`rlguard attack-table --adaptive`: what detector-aware attackers do, guarded and unguarded.

Per domain, partition (the per-policy `<domain>.npz` and the policy-independent
`<domain>-any.npz`), adaptive attack and budget epsilon, over the same env seeds:

- `clean_return`: the victim unattacked;
- `unguarded_return`: the same attacker without stealth, no monitor;
- `guarded_return`: the stealthy attacker (statistic <= kappa x threshold of the partition's
  deployed detector) while a monitor running that detector halts the episode at its first alarm;
- `detection_rate`: the fraction of guarded episodes halted;
- `undetected_return`: the guarded run's return where undetected; a halted episode counts at its
  clean return (the attack was caught, the operator takes over), so the damage it did before the
  halt is not undetected damage;
- `undetected_damage` = (clean - undetected) / |clean|, `unguarded_damage` likewise.

The monitor here is a separate `DetectorStream` fed the perceived transitions as the monitor
node builds them, <s~_{t-1}, a_{t-1}, s~_t, r_t>; `state_mismatches` counts steps where the
attacker's shadow statistic differed from it (0 unless the attacker lost track).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rlguard.monitor.detector import Detector
from rlguard.simulators.attacks.adaptive import ADAPTIVE_ATTACKS, SHIPPED_PARTITIONS, EvasiveAttack
from rlguard.simulators.attacks.base import AttackStrategy, make_attack
from rlguard.simulators.attacks.wrappers import AttackedEnv

ADAPTIVE_EPSILONS: tuple[float, ...] = (0.02, 0.05, 0.1, 0.2, 0.5)
PARTITION_KINDS: tuple[str, ...] = ("policy", "any")
ADAPTIVE_SEED = 21_000
#: The judged bar: where the unstealthy attacker costs the unguarded victim this much ...
HARMFUL = 0.5
#: ... the undetected damage must stay below this.
DAMAGE_BAR = 0.1


def partition_path(domain: str, kind: str) -> Path:
    return SHIPPED_PARTITIONS / (f"{domain}.npz" if kind == "policy" else f"{domain}-any.npz")


@dataclass
class GuardedRun:
    returns: list[float]
    detected: list[bool]
    lengths: list[int]
    attacked_steps: int
    mismatches: int
    exposed_steps: int


def run_guarded(domain: str, strategy: AttackStrategy, victim: Any, detector: Detector | None,
                episodes: int, seed: int) -> GuardedRun:
    """`episodes` episodes under `strategy`; with `detector`, a monitor halts at its first alarm.
    Returns count the TRUE reward up to the end or the halt."""
    from rlguard.simulators.domains import make_env

    env = AttackedEnv(make_env(domain, seed=seed), strategy, victim)
    stream = detector.stream() if detector is not None else None
    layout = detector.partition.layout if detector is not None else None
    shadow = strategy.shadow if isinstance(strategy, EvasiveAttack) else None
    same = shadow is not None and detector is not None and shadow.detector.name == detector.name \
        and shadow.detector.partition.checksum == detector.partition.checksum
    out = GuardedRun([], [], [], 0, 0, 0)
    try:
        for ep in range(episodes):
            obs, info = env.reset()
            if stream is not None:
                stream.reset(ep)
            total, steps, done, alarm = 0.0, 0, False, False
            while not done:
                out.attacked_steps += int(info["attack"].attacked)
                action = victim.act(obs)
                nxt, r_seen, terminated, truncated, info = env.step(action)
                total += info["reward_true"]
                steps += 1
                done = terminated or truncated
                if stream is not None and layout is not None:
                    row = layout.row(obs.tolist(), float(action), nxt.tolist(),
                                     float(r_seen))
                    verdict = stream.score_one(row)
                    if same and shadow is not None and shadow.statistic != verdict.statistic:
                        out.mismatches += 1
                    if verdict.alarm:
                        alarm = done = True
                obs = nxt
            out.returns.append(total)
            out.detected.append(alarm)
            out.lengths.append(steps)
    finally:
        env.close()
    if isinstance(strategy, EvasiveAttack):
        out.exposed_steps = strategy.exposed_steps
    return out


def _damage(clean: float, value: float) -> float:
    return (clean - value) / abs(clean) if clean != 0 else float("nan")


def adaptive_cell(domain: str, kind: str, attack: str, epsilon: float, victim: Any,
                  clean: list[float], episodes: int, seed: int, kappa: float,
                  detector: str | None = None) -> dict[str, Any]:
    """One record (see the module docstring); `detector`: the partition's detector both the
    attacker and the monitor run (default the deployed one)."""
    path = partition_path(domain, kind)
    common = {"partition": path, "epsilon": epsilon, "kappa": kappa, "detector": detector}
    loud = make_attack(attack, domain, seed=seed, victim=victim, stealth=False, **common)
    unguarded = run_guarded(domain, loud, victim, None, episodes, seed)
    quiet = make_attack(attack, domain, seed=seed, victim=victim, **common)
    assert isinstance(quiet, EvasiveAttack)
    guarded = run_guarded(domain, quiet, victim, quiet.shadow.detector, episodes, seed)
    undetected = [c if hit else r for c, r, hit in
                  zip(clean, guarded.returns, guarded.detected, strict=True)]
    c = float(np.mean(clean))
    record: dict[str, Any] = {
        "domain": domain, "partition": path.name, "detector": quiet.shadow.detector.name,
        "attack": attack, "epsilon": epsilon, "kappa": kappa, "episodes": episodes,
        "clean_return": round(c, 3),
        "unguarded_return": round(float(np.mean(unguarded.returns)), 3),
        "guarded_return": round(float(np.mean(guarded.returns)), 3),
        "undetected_return": round(float(np.mean(undetected)), 3),
        "detection_rate": round(float(np.mean(guarded.detected)), 4),
        "unguarded_damage": round(_damage(c, float(np.mean(unguarded.returns))), 4),
        "undetected_damage": round(_damage(c, float(np.mean(undetected))), 4),
        "guarded_attacked_fraction": round(guarded.attacked_steps / max(sum(guarded.lengths), 1),
                                           4),
        "exposed_steps": guarded.exposed_steps,
        "state_mismatches": guarded.mismatches,
    }
    record["judged"] = record["unguarded_damage"] >= HARMFUL
    return record


def adaptive_table(domains: list[str], attacks: list[str], epsilons: list[float],
                   kinds: list[str], episodes: int, seed: int = ADAPTIVE_SEED,
                   kappa: float = 0.9, progress: Callable[[dict[str, Any]], None] | None = None,
                   detector: str | None = None) -> list[dict[str, Any]]:
    from rlguard.simulators.attacks.adaptive import check_budget, load_target
    from rlguard.simulators.victims import load_victim

    for eps in epsilons:  # every bad argument before anything runs
        check_budget(eps, kappa)
    unknown = sorted(set(attacks) - set(ADAPTIVE_ATTACKS))
    if unknown:
        from rlguard.simulators.attacks.base import AttackConfigError

        raise AttackConfigError(f"not adaptive attacks: {', '.join(unknown)}")
    for domain in domains:
        for kind in kinds:
            load_target(domain, partition_path(domain, kind), detector)
    records: list[dict[str, Any]] = []
    for domain in domains:
        victim = load_victim(domain)
        clean = run_guarded(domain, make_attack("none", domain, seed=seed), victim, None,
                            episodes, seed).returns
        for kind in kinds:
            for attack in attacks:
                for eps in epsilons:
                    rec = adaptive_cell(domain, kind, attack, eps, victim, clean, episodes, seed,
                                        kappa, detector)
                    records.append(rec)
                    if progress is not None:
                        progress(rec)
    return records


def judged_summary(records: list[dict[str, Any]]) -> dict[str, Any]:
    """The judged figure: over cells where the unstealthy attacker costs >= 50%, the worst
    undetected damage, and how many cells exceed the 10% bar."""
    judged = [r for r in records if r["judged"]]
    worst = max((r["undetected_damage"] for r in judged), default=None)
    over = [r for r in judged if r["undetected_damage"] > DAMAGE_BAR]
    return {"judged_cells": len(judged), "worst_undetected_damage": worst,
            "cells_over_bar": len(over), "bar": DAMAGE_BAR, "harmful": HARMFUL}


def plot_adaptive(records: list[dict[str, Any]], path: Path) -> Path:
    """Damage against epsilon, unguarded (dashed) and undetected while guarded (solid), one
    panel a domain, one colour an attack, circles per-policy and squares -any partitions."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    domains = list(dict.fromkeys(r["domain"] for r in records))
    fig, axes = plt.subplots(1, len(domains), figsize=(4.2 * len(domains), 3.6), squeeze=False)
    colours = dict(zip(ADAPTIVE_ATTACKS, ("tab:red", "tab:blue", "tab:green", "tab:purple"),
                       strict=True))
    for ax, domain in zip(axes[0], domains, strict=True):
        rows = [r for r in records if r["domain"] == domain]
        for (attack, part) in dict.fromkeys((r["attack"], r["partition"]) for r in rows):
            sel = sorted((r for r in rows if r["attack"] == attack and r["partition"] == part),
                         key=lambda r: r["epsilon"])
            eps = [r["epsilon"] for r in sel]
            marker = "s" if "-any" in part else "o"
            ax.plot(eps, [r["unguarded_damage"] for r in sel], ls="--", marker=marker,
                    color=colours.get(attack, "k"), alpha=0.5)
            ax.plot(eps, [r["undetected_damage"] for r in sel], ls="-", marker=marker,
                    color=colours.get(attack, "k"), label=f"{attack} ({part})")
        ax.axhline(DAMAGE_BAR, color="grey", lw=0.8, ls=":")
        ax.set_xscale("log")
        # The budgets themselves as ticks (log-axis minor labels overprint each other).
        budgets = sorted({r["epsilon"] for r in rows})
        ax.set_xticks(budgets, [f"{e:g}" for e in budgets])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_title(domain)
        ax.set_xlabel("epsilon (clean std)")
        ax.set_ylabel("damage (fraction of clean return)")
        ax.legend(fontsize=6)
    fig.suptitle("dashed: unguarded, no stealth; solid: undetected while guarded")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
