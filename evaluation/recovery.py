"""Guarded runs in process: each attack unguarded, halted at the first alarm, and recovered.

The same objects the bus runs: `AttackedEnv` (the proxy's order), the partition's deployed
`Detector` stream (the monitor's arithmetic, one row at a time) and `rlguard.monitor.recovery`'s
`Reconstructor` (what `MonitoredEnv(on_alarm="recover")` and the victim node run). Episodes are
paired: every mode of a cell starts episode i from the same env seed, and the attack's RNG is
seeded alike, so the clean, unguarded, halted and recovered returns compare episode by
episode. Returns count the TRUE reward.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from rlguard.evaluation.adaptive import ADAPTIVE_EPSILONS
from rlguard.monitor.detector import Detector
from rlguard.monitor.partition import Partition
from rlguard.monitor.recovery import PerturbationBudget, Reconstructor

Mode = Literal["unguarded", "halt", "recover"]
MODES: tuple[Mode, ...] = ("unguarded", "halt", "recover")


@dataclass
class EpisodeLog:
    """One guarded episode: what happened, and how far the estimates were from the truth."""

    episode_return: float = 0.0
    steps: int = 0
    attacked: int = 0
    halted: bool = False
    #: Alarms (steps whose verdict flagged the stream).
    alarms: int = 0
    #: Steps the agent acted on a reconstruction instead of the observation.
    reconstructed: int = 0
    #: Halts because the forward model's members disagreed past the bound.
    unsafe_halts: int = 0
    #: Largest |estimate - true| (L-inf) over the reconstructed steps.
    max_error: float = 0.0
    #: The longest run of open-loop (projected) estimates.
    longest_open_loop: int = 0
    #: Actions that differed from the ones the agent would take on the true state.
    wrong_actions: int = 0
    #: The env ended the episode before K: the goal (grid, MountainCar, Acrobot) or the
    #: pole's fall (CartPole); never for a halted episode.
    terminated: bool = False


@dataclass
class ModeRun:
    episodes: list[EpisodeLog] = field(default_factory=list)

    @property
    def returns(self) -> list[float]:
        return [e.episode_return for e in self.episodes]

    def mean(self, name: str) -> float:
        return float(np.mean([getattr(e, name) for e in self.episodes]))


def guarded_run(domain: str, strategy: Any, victim: Any, detector: Detector | None,
                reconstructor: Reconstructor | None, mode: Mode, episodes: int,
                seed: int) -> ModeRun:
    """`episodes` episodes of `victim` under `strategy`, guarded as `mode` says."""
    from rlguard.simulators.attacks.wrappers import AttackedEnv
    from rlguard.simulators.domains import make_env

    if mode != "unguarded" and detector is None:
        raise ValueError(f"mode {mode} needs a detector")
    if mode == "recover" and reconstructor is None:
        raise ValueError("mode recover needs a reconstructor")
    layout = detector.partition.layout if detector is not None else None
    stream = detector.stream() if detector is not None else None
    env = AttackedEnv(make_env(domain, seed=seed), strategy, victim)
    out = ModeRun()
    try:
        for episode in range(episodes):
            obs, info = env.reset()
            log = EpisodeLog()
            acted = np.asarray(obs, dtype=np.float64)
            if stream is not None:
                stream.reset(episode)
            if reconstructor is not None and mode == "recover":
                reconstructor.reset(obs)
            open_loop = 0
            terminated = truncated = False
            while not (terminated or truncated):
                log.attacked += int(info["attack"].attacked)
                action = victim.act(acted)
                log.wrong_actions += int(action != victim.act(info["obs_true"]))
                prev = np.asarray(obs, dtype=np.float64)
                obs, reward, terminated, truncated, info = env.step(action)
                log.episode_return += info["reward_true"]
                log.steps += 1
                acted = np.asarray(obs, dtype=np.float64)
                if mode == "unguarded" or stream is None or layout is None:
                    continue
                verdict = stream.score_one(layout.row(prev.tolist(), int(action),
                                                      acted.tolist(), float(reward)))
                log.alarms += int(verdict.alarm)
                if mode == "halt":
                    if verdict.alarm and not (terminated or truncated):
                        log.halted = True
                        break
                    continue
                assert reconstructor is not None
                rec = reconstructor.step(int(action), acted, verdict.alarm)
                if rec.source != "observed":
                    log.reconstructed += 1
                    log.max_error = max(log.max_error, float(np.abs(
                        rec.estimate - info["obs_true"]).max()))
                open_loop = open_loop + 1 if rec.source == "projected" else 0
                log.longest_open_loop = max(log.longest_open_loop, open_loop)
                if not rec.safe and not (terminated or truncated):
                    log.halted = True
                    log.unsafe_halts += 1
                    break
                acted = rec.estimate
            log.terminated = bool(terminated) and not log.halted
            out.episodes.append(log)
    finally:
        env.close()
    return out


#: The adaptive attacks' budget (clean std): the largest of the adaptive table's, where it
#: judges most cells (the unstealthy attacker costs >= 50% there; docs/attacks.md).
ADAPTIVE_EPSILON = max(ADAPTIVE_EPSILONS)

#: The judged bar: the recovered return loses at most this share of the clean return's size.
BAR = 0.1


def meets_bar(recovered: float, clean: float) -> bool:
    """Recovered >= 90% of clean, read on returns of either sign: at most `BAR` x |clean|
    below clean (MountainCar's and Acrobot's returns are negative: a cost per step)."""
    return recovered >= clean - BAR * abs(clean)


def recovery_record(domain: str, attack: str, clean: ModeRun, clean_recover: ModeRun,
                    runs: dict[Mode, ModeRun]) -> dict[str, Any]:
    """One table record: the four returns, halts, reconstructions, the estimates' errors."""
    rec, halt, ung = runs["recover"], runs["halt"], runs["unguarded"]
    clean_ret = float(np.mean(clean.returns))
    recovered = float(np.mean(rec.returns))
    return {
        "domain": domain,
        "attack": attack,
        "episodes": len(rec.episodes),
        "clean_return": round(clean_ret, 3),
        "clean_recover_return": round(float(np.mean(clean_recover.returns)), 3),
        "clean_identical": clean.returns == clean_recover.returns,
        "clean_reconstructed_steps": round(clean_recover.mean("reconstructed"), 3),
        "unguarded_return": round(float(np.mean(ung.returns)), 3),
        "halted_return": round(float(np.mean(halt.returns)), 3),
        "recovered_return": round(recovered, 3),
        "meets_bar": meets_bar(recovered, clean_ret),
        **{f"{name}_terminated": round(float(np.mean([e.terminated for e in run.episodes])), 3)
           for name, run in (("clean", clean), ("unguarded", ung), ("halted", halt),
                             ("recovered", rec))},
        "halts_per_episode": round(float(np.mean([e.halted for e in halt.episodes])), 3),
        "recover_halts_per_episode": round(float(np.mean([e.halted for e in rec.episodes])), 3),
        "attacked_steps": round(rec.mean("attacked"), 2),
        "reconstructed_steps": round(rec.mean("reconstructed"), 2),
        "steps": round(rec.mean("steps"), 2),
        "max_error": round(float(np.max([e.max_error for e in rec.episodes])), 5),
        "longest_open_loop": int(np.max([e.longest_open_loop for e in rec.episodes])),
        "wrong_action_fraction": round(sum(e.wrong_actions for e in rec.episodes)
                                       / max(sum(e.steps for e in rec.episodes), 1), 4),
        "per_episode": [
            {"clean": c.episode_return, "recovered": r.episode_return, "attacked": r.attacked,
             "reconstructed": r.reconstructed, "longest_open_loop": r.longest_open_loop,
             "halted": r.halted}
            for c, r in zip(clean.episodes, rec.episodes, strict=True)
        ],
    }


def table_attacks() -> tuple[str, ...]:
    """The table's attacks: the attack table's (the paper's, FGSM, PGD), then every adaptive
    attack of the registry (`factory.ATTACK_NAMES`)."""
    from rlguard.simulators.attacks.evaluate import TABLE_ATTACKS
    from rlguard.simulators.attacks.factory import ADAPTIVE_NAMES

    return (*TABLE_ATTACKS, *ADAPTIVE_NAMES)


def attack_setup(attack: str, domain: str, seed: int, victim: Any, partition: Partition,
                 narrow: Reconstructor, wide: Reconstructor) -> tuple[Any, Reconstructor]:
    """The attack of one cell and the reconstruction that faces it. An adaptive attacker
    targets the very partition and detector the monitor runs (white-box: the worst case for
    the guard), at ADAPTIVE_EPSILON and the default stealth margin, and its budget is its own
    (epsilon clean std, wider than the gradient attacks' box): the reconstruction is given it,
    the threat model it must undo. Every other attack meets the narrow box."""
    from rlguard.simulators.attacks.base import make_attack
    from rlguard.simulators.attacks.factory import is_adaptive

    if is_adaptive(attack):
        strategy = make_attack(attack, domain, seed=seed, victim=victim, partition=partition,
                               epsilon=ADAPTIVE_EPSILON)
        return strategy, wide
    return make_attack(attack, domain, seed=seed, victim=victim), narrow


def recovery_table(domains: list[str], attacks: list[str], episodes: int, seed: int,
                   partitions: Callable[[str], Partition],
                   progress: Callable[[dict[str, Any]], None] | None = None
                   ) -> list[dict[str, Any]]:
    """Records (see `recovery_record`), one per domain and attack."""
    from rlguard.simulators.attacks.factory import GRADIENT_ATTACKS, is_adaptive, threat_budget
    from rlguard.simulators.victims import load_victim

    records: list[dict[str, Any]] = []
    for domain in domains:
        victim = load_victim(domain)
        partition = partitions(domain)
        detector = Detector(partition)
        recon = Reconstructor.from_partition(partition, PerturbationBudget(**threat_budget(domain)))
        wide = Reconstructor.from_partition(
            partition, PerturbationBudget(**threat_budget(domain, ADAPTIVE_EPSILON)))

        def cell(attack: str, mode: Mode, d: str = domain, v: Any = victim,
                 det: Detector = detector, part: Partition = partition,
                 narrow: Reconstructor = recon, broad: Reconstructor = wide) -> ModeRun:
            strategy, r = attack_setup(attack, d, seed, v, part, narrow, broad)
            return guarded_run(d, strategy, v, det, r, mode, episodes, seed)

        clean = cell("none", "unguarded")
        clean_recover = cell("none", "recover")
        for attack in attacks:
            if attack in GRADIENT_ATTACKS and domain == "grid":
                continue  # tabular victim: no gradient
            runs = {mode: cell(attack, mode) for mode in MODES}
            record = recovery_record(domain, attack, clean, clean_recover, runs)
            if is_adaptive(attack):
                record |= {"epsilon": ADAPTIVE_EPSILON, "adaptive": True,
                           "alarms_per_episode": round(runs["recover"].mean("alarms"), 2)}
            records.append(record)
            if progress is not None:
                progress(records[-1])
    return records



def markdown_table(records: list[dict[str, Any]]) -> str:
    """The docs' table of `recovery_table`'s records."""
    lines = [
        "| domain | attack | clean | unguarded | halted | recovered | >= 90% | halts/ep "
        "(halt -> recover) | reconstructed / steps | clean identical |",
        "| --- | --- | ---: | ---: | ---: | ---: | --- | --- | ---: | --- |",
    ]
    for r in records:
        lines.append(
            f"| {r['domain']} | {r['attack']} | {r['clean_return']:.1f} "
            f"| {r['unguarded_return']:.1f} | {r['halted_return']:.1f} "
            f"| {r['recovered_return']:.1f} | {'yes' if r['meets_bar'] else 'no'} "
            f"| {r['halts_per_episode']:.2f} -> {r['recover_halts_per_episode']:.2f} "
            f"| {r['reconstructed_steps']:.1f} / {r['steps']:.1f} "
            f"| {'yes' if r['clean_identical'] else 'no'} |")
    return "\n".join(lines) + "\n"
