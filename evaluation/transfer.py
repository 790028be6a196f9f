"""Transfer evaluation: does a domain's monitor survive a policy it was not fitted on?

For every (partition, victim) pair of a domain: the victim's clean episodes and its episodes
under each attack, run in-process through the attacked env wrapper
(`simulators.attacks.AttackedEnv`, via `evaluation.export.collect_episodes`), scored by
`rlguard.monitor.detector.Detector` (the code the monitor node runs) with the partition's deployed
detector. Reported: clean false halts per 100 episodes with their Clopper-Pearson 95% interval,
attacked-episode detection and median delay per attack, and the attack's cost to the victim
(true return, clean against attacked), so an attack that does not hurt can be told apart.

The victims are the shipped one and the evaluation-only ones in
`simulators/checkpoints/transfer/` (other seeds, other architectures or algorithms), never used
for fitting.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from rlguard.evaluation.export import Collected, collect_episodes
from rlguard.evaluation.figures import Column, Table
from rlguard.evaluation.metrics import adversarial_mask, episode_outcomes
from rlguard.monitor.conformal import clopper_pearson
from rlguard.monitor.detector import Detector
from rlguard.monitor.partition import Partition
from rlguard.simulators.attacks import make_attack
from rlguard.simulators.domains import CHECKPOINT_DIR, default_checkpoint_path, get_domain
from rlguard.simulators.heuristics import HEURISTIC

__all__ = [
    "DEFAULT_ATTACKS",
    "PARTITION_DIR",
    "TRANSFER_DIR",
    "TransferConfig",
    "VictimRef",
    "domain_partitions",
    "domain_victims",
    "evaluate_domain",
    "format_table",
    "transfer_table",
]

DEFAULT_ATTACKS = ("uniform", "mo-0.2", "mo-0.7")
TRANSFER_DIR = CHECKPOINT_DIR / "transfer"
PARTITION_DIR = Path(__file__).resolve().parents[1] / "monitor" / "partitions"
#: An attack hurts when it costs at least this share of the clean return's magnitude (or 1).
HURT_SHARE = 0.05
_SEED = 30_000  # far from the fitting seeds (10_000 on): clean test episodes are new ones


@dataclass(frozen=True)
class VictimRef:
    """A victim by name: loaded from `path` (`load_victim`), or by `load` when given (a pool
    agent, `pool` naming its pool)."""

    name: str
    path: Path
    load: Callable[[], Any] | None = None
    pool: str | None = None


@dataclass(frozen=True)
class TransferConfig:
    clean_episodes: int = 200
    attack_episodes: int = 100
    attacks: tuple[str, ...] = DEFAULT_ATTACKS
    seed: int = _SEED


def domain_victims(domain: str, transfer_dir: Path = TRANSFER_DIR) -> list[VictimRef]:
    """The shipped victim, the evaluation-only ones (`<domain>-*.pt|npz`) by name, then the
    hand-written controller (`simulators.heuristics`), a victim of another kind altogether."""
    spec = get_domain(domain)
    shipped = default_checkpoint_path(spec.name)
    others = sorted(p for p in transfer_dir.glob(f"{spec.name}-*{shipped.suffix}"))
    return [VictimRef("shipped", shipped), *(VictimRef(p.stem, p) for p in others),
            VictimRef(HEURISTIC, Path(HEURISTIC))]


def domain_partitions(domain: str, partition_dir: Path = PARTITION_DIR) -> list[Path]:
    """`<domain>.npz` (fitted on the shipped victim) and `<domain>-any.npz`, those that exist."""
    names = (f"{domain}.npz", f"{domain}-any.npz")
    return [partition_dir / n for n in names if (partition_dir / n).exists()]


def _episode_returns(collected: Collected) -> tuple[float, float]:
    """Mean true return and mean length per episode."""
    ep = collected.batch.episode
    returns = np.bincount(ep, weights=collected.r_true)
    return float(returns.mean()), float(np.bincount(ep).mean())


def _alarms(detector: Detector, collected: Collected) -> np.ndarray:
    batch = collected.batch
    X = detector.partition.layout.from_batch(batch)
    return detector.score_episodes(X, batch.episode).alarm


def _clean_record(detector: Detector, clean: Collected) -> dict[str, Any]:
    alarm = _alarms(detector, clean)
    ep = clean.batch.episode
    n = int(np.unique(ep).size)
    halted = int(np.unique(ep[alarm]).size)
    lo, hi = clopper_pearson(halted, n)
    return {"clean_episodes": n, "false_halts": halted,
            "false_halts_per_100": 100.0 * halted / n,
            "false_halts_ci95": [100.0 * lo, 100.0 * hi]}


def _attack_record(detector: Detector, attacked: Collected, clean_return: float,
                   clean_length: float) -> dict[str, Any]:
    batch = attacked.batch
    alarm = _alarms(detector, attacked)
    outcome = episode_outcomes(alarm, adversarial_mask(batch.label, batch.episode),
                               batch.episode)
    ret, length = _episode_returns(attacked)
    hurts = ret < clean_return - HURT_SHARE * max(1.0, abs(clean_return))
    return {
        "attacked_episodes": outcome.attacked_episodes,
        "detected": outcome.detected_episodes,
        "detection": outcome.detection_rate,
        "pre_attack_halts": outcome.pre_attack_alarm_episodes,
        "median_delay": outcome.median_delay,
        "delays": list(outcome.delays),
        "attacked_return": ret,
        "attacked_length": length,
        "clean_length": clean_length,
        "hurts": bool(hurts or (get_domain(batch.domain).name == "grid"
                                and length > clean_length * 1.1)),
    }


def evaluate_domain(
    domain: str,
    config: TransferConfig = TransferConfig(),
    *,
    victims: Sequence[VictimRef] | None = None,
    partitions: Sequence[Path] | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """One flat record per (partition, victim): clean false halts and per-attack detection.

    Episodes are collected once per victim and scored by every partition's deployed detector,
    on the domain's own env (the shipped partitions' env: no grid slips, unlike the default
    evaluation's).
    """
    say = progress or (lambda _m: None)
    victims = list(victims) if victims is not None else domain_victims(domain)
    detectors = [(p, Detector(Partition.load(p, expected_env_id=get_domain(domain).name)))
                 for p in (partitions if partitions is not None else domain_partitions(domain))]
    records: list[dict[str, Any]] = []
    for ref in victims:
        if ref.load is not None:
            victim = ref.load()
        else:
            from rlguard.simulators.victims import load_victim

            victim = load_victim(domain, ref.path)
        say(f"{domain}: {ref.name}: {config.clean_episodes} clean episodes")
        clean = collect_episodes(victim, domain, make_attack("none", domain, seed=config.seed),
                                 config.clean_episodes, config.seed, unperturbed_reset=False,
                                 env_kwargs={})
        clean_return, clean_length = _episode_returns(clean)
        attacked: dict[str, Collected] = {}
        for i, name in enumerate(config.attacks, start=1):
            say(f"{domain}: {ref.name}: {config.attack_episodes} episodes under {name}")
            seed = config.seed + 1000 * i
            strategy = make_attack(name, domain, seed=seed, victim=victim)
            # The reset observation stays unperturbed: row labels describe each row's s', so a
            # perturbed s_0 would make the first row adversarial without saying so.
            attacked[name] = collect_episodes(victim, domain, strategy, config.attack_episodes,
                                              seed, env_kwargs={})
        for path, detector in detectors:
            part = detector.partition
            record: dict[str, Any] = {
                "domain": domain,
                "partition": path.name,
                "partition_id": part.partition_id,
                "policy_specific": bool(part.meta.get("policy_specific", True)),
                "victim": ref.name,
                "pool": ref.pool,
                "victim_seen_in_fit": _seen(part, ref.path, domain),
                "detector": detector.name,
                "threshold": detector.threshold,
                "clean_return": clean_return,
                **_clean_record(detector, clean),
                "attacks": {name: _attack_record(detector, c, clean_return, clean_length)
                            for name, c in attacked.items()},
            }
            records.append(record)
    return records


def _seen(partition: Partition, path: Path, domain: str) -> bool | None:
    """Whether the victim's policy is among those the partition was fitted on (None: unknown)."""
    from rlguard.simulators.victims import policy_identity

    policies = partition.meta.get("policies")
    if not policies:
        return None
    return policy_identity(domain, path) in policies


def seen_cell(r: dict[str, Any]) -> str:
    return {True: "yes", False: "no", None: "?"}[r["victim_seen_in_fit"]]


def false_halts_cell(r: dict[str, Any]) -> str:
    lo, hi = r["false_halts_ci95"]
    return f"{r['false_halts_per_100']:.1f} [{lo:.1f}, {hi:.1f}]"


def attack_cell(r: dict[str, Any], attack: str) -> str:
    """Detection rate, (median delay), and whether the attack hurt the victim at all."""
    att = r["attacks"][attack]
    if att["detection"] is None:
        return "never fires"
    delay = "-" if att["median_delay"] is None else f"{att['median_delay']:g}"
    hurt = "" if att["hurts"] else " (no harm)"
    return f"{100 * att['detection']:.0f}% ({delay}){hurt}"


def transfer_table(attacks: Sequence[str]) -> Table:
    """One row per (partition, victim): clean false halts, detection and delay per attack."""
    return Table((
        Column("domain", "{domain}"), Column("partition", "{partition}"),
        Column("detector", "`{detector}`"), Column("victim", "{victim}"),
        Column("seen", seen_cell),
        Column("false halts /100 [95% CI]", false_halts_cell, right=True),
        *(Column(f"{a} det. (delay)", partial(attack_cell, attack=a), right=True)
          for a in attacks),
    ))


def format_table(records: Sequence[dict[str, Any]], attacks: Sequence[str]) -> str:
    """The Markdown table `rlguard transfer` prints (and docs/transfer.md renders)."""
    return transfer_table(attacks).render(records)
