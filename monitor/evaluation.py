"""The whole evaluation on a tree of folders in the authors' format (`rlguard paper-data`).

Per folder: fit on `standard_transitions` (once per k and feature variant), split `validation`
by episode into a calibration part and a clean test part, score every attack file, and apply
every rule. False-alarm figures come from the clean test episodes, used neither for fitting nor
for calibrating.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from monitor.elbow import DEFAULT_ELBOW_KS, ElbowPoint, elbow
from monitor.features import TransitionLayout
from monitor.metrics import (
    adversarial_mask,
    auc,
    episode_outcomes,
    false_halts_per_100,
    mean_run_length,
    roc_curve,
    step_rates,
)
from monitor.paper_data import PaperFolder, read_paper_file
from monitor.partition import Partition, fit_partition
from monitor.rules import (
    GlobalThresholdRule,
    PaperRadiusRule,
    calibrate_episode_threshold,
    calibrate_global_threshold,
    mean_std_rule,
    per_cluster_quantile_rule,
)
from monitor.sequential import CusumDetector, PageHinkleyDetector, SequentialDetector
from monitor.splits import episode_masks
from protocol.batch import TransitionBatch

__all__ = [
    "DEPLOYABLE_RULES",
    "PAPER_TABLE3",
    "PAPER_TABLE4",
    "EvalConfig",
    "FolderResult",
    "Variant",
    "evaluate_folder",
    "paper_attack_column",
    "paper_domain",
]

# Table 3 (accuracy, paper rule, k = 1024): MO (high), MO (low), Uniform, Q-value, ST-attack.
PAPER_TABLE3: dict[str, dict[str, float]] = {
    "grid": {"MO (high)": 1.00, "MO (low)": 1.00, "Uniform": 0.84, "Q-value": 1.00, "ST": 1.00},
    "cartpole": {"MO (high)": 0.85, "MO (low)": 0.86, "Uniform": 0.80, "Q-value": 0.77, "ST": 0.69},
    "mountain car": {
        "MO (high)": 0.74,
        "MO (low)": 0.80,
        "Uniform": 0.61,
        "Q-value": 0.69,
        "ST": 0.63,
    },
    "acrobot": {"MO (high)": 0.88, "MO (low)": 0.86, "Uniform": 0.83, "Q-value": 0.91, "ST": 1.00},
}
# Table 4 (distortion mean, std over 10 initialisations).
PAPER_TABLE4: dict[str, dict[int, tuple[float, float]]] = {
    "grid": {
        8: (1606202.8, 31307.1),
        16: (306451.4, 24823.7),
        32: (67827.8, 3674.1),
        64: (20793.1, 572.7),
        128: (3740.5, 82.8),
        256: (444.6, 7.9),
        512: (0.0, 0.0),
        1024: (0.0, 0.0),
        2048: (0.0, 0.0),
    },
    "cartpole": {
        8: (7582.1, 218.8),
        16: (3186.0, 107.0),
        32: (1292.7, 14.4),
        64: (613.8, 8.1),
        128: (291.3, 2.0),
        256: (139.6, 0.5),
        512: (76.5, 0.2),
        1024: (40.9, 0.1),
        2048: (22.4, 0.1),
    },
    "mountain car": {
        8: (338.9, 15.4),
        16: (111.6, 3.7),
        32: (30.5, 0.3),
        64: (9.8, 0.2),
        128: (3.4, 0.1),
        256: (1.3, 0.1),
        512: (0.5, 0.0),
        1024: (0.2, 0.0),
        2048: (0.1, 0.0),
    },
    "acrobot": {
        8: (99099.4, 274.4),
        16: (66985.2, 280.4),
        32: (42092.5, 318.6),
        64: (25867.1, 185.1),
        128: (15856.7, 65.1),
        256: (9768.1, 39.9),
        512: (5648.1, 9.8),
        1024: (2995.3, 9.0),
        2048: (1223.5, 6.6),
    },
}
PAPER_AUC_FLOOR = {"grid": 0.8, "cartpole": 0.8}  # Fig. 5 / Section 6.4: "over 0.8", k = 1024

# Rules whose threshold is set for a false-alarm target on clean data (deployable as a halt).
DEPLOYABLE_RULES = (
    "calibrated",
    "calibrated-episode",
    "cusum",
    "page-hinkley",
    "cusum-p",
    "page-hinkley-p",
)


def paper_domain(name: str) -> str | None:
    """The paper's domain for a folder name like `2-cartpole`."""
    low = name.lower().replace("_", " ").replace("-", " ")
    for key, pattern in (
        ("grid", "grid"),
        ("cartpole", "cart"),
        ("mountain car", "mountain"),
        ("acrobot", "acrobot"),
    ):
        if pattern in low:
            return key
    return None


def paper_attack_column(attack: str, folder: str) -> str | None:
    """Table 3's column for an attack file stem in a folder (`w-0.7` -> MO (high))."""
    if attack == "multiobj":
        m = re.search(r"w-([0-9.]+)", folder)
        if m is None:
            return None
        return "MO (high)" if float(m.group(1).rstrip(".")) >= 0.5 else "MO (low)"
    return {"uniform": "Uniform", "q_attack": "Q-value", "strategic": "ST"}.get(attack)


@dataclass(frozen=True)
class Variant:
    """Which features the detector sees and how they are scaled."""

    features: str = "transition"  # or "state" (the Section 6.2 baseline)
    reward_column: bool = True
    scaling: str = "raw"

    def layout(self, state_dim: int) -> TransitionLayout:
        kind = "state" if self.features == "state" else "transition"
        return TransitionLayout(state_dim, include_reward=self.reward_column, kind=kind)

    @property
    def label(self) -> str:
        if self.features == "state":
            return f"state-{self.scaling}"
        return f"{'reward' if self.reward_column else 'noreward'}-{self.scaling}"


def default_variants(
    scalings: Sequence[str] = ("raw", "standard"),
    rewards: Sequence[bool] = (True, False),
    state_baseline: bool = True,
) -> tuple[Variant, ...]:
    out = [Variant("transition", r, s) for r in rewards for s in scalings]
    if state_baseline:
        out += [Variant("state", False, s) for s in scalings]
    return tuple(out)


@dataclass(frozen=True)
class EvalConfig:
    """Everything one evaluation run depends on (recorded in the report)."""

    ks: tuple[int, ...] = (64, 256, 1024)
    variants: tuple[Variant, ...] = field(default_factory=default_variants)
    seed: int = 0
    n_init: int = 1
    max_iter: int = 100
    calibration_fraction: float = 0.5
    target_fpr: float = 0.001  # per step, rule "calibrated"
    target_false_halt_rate: float = 0.01  # per clean episode: calibrated-episode, cusum, PH
    quantile: float = 0.99
    std_c: float = 3.0
    cusum_drift: float = 5.0  # z-scores: allowance of 5 clean std (see monitor.sequential)
    ph_delta: float = 5.0
    cusum_drift_p: float = 2.0  # p-value scores: evidence when p < exp(-(mean0 + 2)) ~ 0.05
    ph_delta_p: float = 2.0
    ph_prior_weight: float = 20.0
    elbow_ks: tuple[int, ...] = DEFAULT_ELBOW_KS
    elbow_runs: int = 3
    sma_window: int = 1000


@dataclass
class CleanSplit:
    """Clean data of a folder: fit rows, calibration episodes, clean test episodes."""

    fit: TransitionBatch
    calibration: TransitionBatch
    test: TransitionBatch
    note: str = ""


def _split_by_episode(
    batch: TransitionBatch, fractions: Sequence[float], seed: int
) -> list[TransitionBatch]:
    return [batch.subset(mask) for mask in episode_masks(batch.episode, fractions, seed)]


def clean_split(folder: PaperFolder, config: EvalConfig) -> CleanSplit:
    fit = read_paper_file(folder.clean_path, labelled=False, domain=folder.domain).batch
    vpath = folder.validation_path
    note = ""
    if vpath is None:
        fit, cal, test = _split_by_episode(fit, (0.6, 0.2, 0.2), config.seed)
        note = "no validation.txt: standard_transitions split 60/20/20 by episode"
    else:
        val = read_paper_file(vpath, labelled=False, domain=folder.domain).batch
        f = config.calibration_fraction
        cal, test = _split_by_episode(val, (f, 1 - f), config.seed)
        if vpath.read_bytes() == folder.clean_path.read_bytes():
            note = "validation.txt is byte-identical to standard_transitions.txt"
    return CleanSplit(fit=fit, calibration=cal, test=test, note=note)


@dataclass
class _Scored:
    d: NDArray[np.float64]
    j: NDArray[np.int64]
    episode: NDArray[np.int64]


def _score(p: Partition, layout: TransitionLayout, batch: TransitionBatch) -> _Scored:
    d, j = p.score_batch(layout.from_batch(batch))
    return _Scored(d, j, batch.episode)


AlarmFn = Callable[[_Scored], NDArray[np.bool_]]


def sequential_alarms(det: SequentialDetector) -> AlarmFn:
    """Alarm function of a sequential detector (bound now, not at call time)."""
    return lambda s: det.run(s.d, s.episode)[1]


def build_rules(
    p: Partition, fit: _Scored, cal: _Scored, config: EvalConfig
) -> dict[str, tuple[AlarmFn, dict[str, Any]]]:
    """Every rule for one partition, each with its parameters (for the report)."""
    rate = config.target_false_halt_rate
    rules: dict[str, tuple[AlarmFn, dict[str, Any]]] = {}

    def static(rule: Any) -> AlarmFn:
        return lambda s: rule.apply(s.d, s.j)[1]

    rules["paper"] = (static(PaperRadiusRule(p.radii)), {})
    q_rule = per_cluster_quantile_rule(fit.d, fit.j, p.k, config.quantile)
    rules["quantile"] = (static(q_rule), {"q": config.quantile, "on": "fit members"})
    rules["mean-std"] = (static(mean_std_rule(p, config.std_c)), {"c": config.std_c})
    t_step = calibrate_global_threshold(cal.d, config.target_fpr)
    rules["calibrated"] = (
        static(GlobalThresholdRule(t_step)),
        {"threshold": t_step, "target_fpr_per_step": config.target_fpr},
    )
    t_ep = calibrate_episode_threshold(cal.d, cal.episode, rate)
    rules["calibrated-episode"] = (
        static(GlobalThresholdRule(t_ep, name="calibrated-episode")),
        {"threshold": t_ep, "target_false_halt_rate": rate},
    )
    for score, suffix in (("zscore", ""), ("pvalue", "-p")):
        drift = config.cusum_drift if score == "zscore" else config.cusum_drift_p
        cusum = CusumDetector.from_clean(cal.d, cal.episode, rate, drift=drift, score=score)
        rules["cusum" + suffix] = (
            sequential_alarms(cusum),
            {
                "threshold": cusum.threshold,
                "drift": drift,
                "score": score,
                "target_false_halt_rate": rate,
            },
        )
        delta = config.ph_delta if score == "zscore" else config.ph_delta_p
        ph = PageHinkleyDetector.from_clean(
            cal.d,
            cal.episode,
            rate,
            delta=delta,
            prior_weight=config.ph_prior_weight,
            score=score,
        )
        rules["page-hinkley" + suffix] = (
            sequential_alarms(ph),
            {
                "threshold": ph.threshold,
                "delta": delta,
                "score": score,
                "target_false_halt_rate": rate,
            },
        )
    return rules


@dataclass
class FolderResult:
    """Records and what the plots need for one folder."""

    folder: PaperFolder
    records: list[dict[str, Any]]
    elbow: list[ElbowPoint]
    roc: dict[str, dict[int, dict[str, tuple[np.ndarray, np.ndarray, float]]]]
    gamma: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]]
    notes: list[str]
    seconds: float


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _none_if_nan(x: float | None) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else x


def evaluate_folder(
    folder: PaperFolder,
    config: EvalConfig,
    *,
    progress: Callable[[str], None] | None = None,
    tick: Callable[[int], None] | None = None,
) -> FolderResult:
    """All records of one folder; `tick(n)` is called as fits and elbow runs complete."""
    t0 = time.perf_counter()
    split = clean_split(folder, config)
    notes = [split.note] if split.note else []
    attacks: dict[str, TransitionBatch] = {}
    for path in folder.attack_paths():
        pf = read_paper_file(path, domain=folder.domain)
        if not pf.labelled:
            notes.append(f"{path.name}: no label column, skipped")
            continue
        if pf.state_dim != split.fit.state_dim:
            notes.append(f"{path.name}: state dim {pf.state_dim} != {split.fit.state_dim}, skipped")
            continue
        attacks[path.stem] = pf.batch
    positives = {a: adversarial_mask(b.label, b.episode) for a, b in attacks.items()}
    for a, pos in positives.items():
        if not pos.any():
            notes.append(f"{a}: no attacked row in {len(pos)} rows: detection metrics are null")
    state_dim = split.fit.state_dim
    records: list[dict[str, Any]] = []
    roc: dict[str, dict[int, dict[str, tuple[np.ndarray, np.ndarray, float]]]] = {}
    gamma: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]] = {}
    k_max = max(config.ks)
    for variant in config.variants:
        layout = variant.layout(state_dim)
        for k in config.ks:
            if progress is not None:
                progress(f"{folder.domain}/{folder.folder} {variant.label} k={k}")
            p = fit_partition(
                layout.from_batch(split.fit),
                k,
                seed=config.seed,
                env_id=folder.domain,
                layout=layout,
                scaling=variant.scaling,
                n_init=config.n_init,
                max_iter=config.max_iter,
            )
            fit_s = _score(p, layout, split.fit)
            cal_s = _score(p, layout, split.calibration)
            test_s = _score(p, layout, split.test)
            rules = build_rules(p, fit_s, cal_s, config)
            att_s = {a: _score(p, layout, b) for a, b in attacks.items()}
            clean_alarms = {name: fn(test_s) for name, (fn, _) in rules.items()}
            arl = {  # null = no false halt at all on the clean test episodes
                name: _finite_or_none(mean_run_length(al, test_s.episode))
                for name, al in clean_alarms.items()
            }
            group: list[dict[str, Any]] = []
            pooled = {
                name: [int(np.unique(test_s.episode[al]).size), int(np.unique(test_s.episode).size)]
                for name, al in clean_alarms.items()
            }
            for a, s in att_s.items():
                pos = positives[a]
                auc_file = auc(s.d, pos)
                both = np.concatenate([s.d[pos], test_s.d])
                lab = np.concatenate([np.ones(int(pos.sum()), bool), np.zeros(len(test_s.d), bool)])
                auc_clean = auc(both, lab)
                if pos.any() and (~pos).any():
                    fpr_c, tpr_c, _ = roc_curve(s.d, pos)
                    roc.setdefault(variant.label, {}).setdefault(k, {})[a] = (
                        fpr_c,
                        tpr_c,
                        float(auc_file or 0.0),
                    )
                elif pos.any():  # every row attacked: the curve against clean test rows
                    fpr_c, tpr_c, _ = roc_curve(both, lab)
                    roc.setdefault(variant.label, {}).setdefault(k, {})[f"{a} vs clean"] = (
                        fpr_c,
                        tpr_c,
                        float(auc_clean or 0.0),
                    )
                for name, (fn, params) in rules.items():
                    alarm = fn(s)
                    tpr, fpr_file = step_rates(alarm, pos)
                    _, fpr_clean = step_rates(clean_alarms[name], np.zeros(len(test_s.d), bool))
                    out = episode_outcomes(alarm, pos, s.episode)
                    acc = float(np.mean(alarm == pos))
                    pooled[name][0] += out.unattacked_alarm_episodes
                    pooled[name][1] += out.unattacked_episodes
                    group.append(
                        {
                            "domain": folder.domain,
                            "folder": folder.folder,
                            "attack": a,
                            "k": k,
                            "k_used": p.k,
                            "rule": name,
                            "features": variant.features,
                            "reward_column": variant.reward_column,
                            "scaling": variant.scaling,
                            "auc": _none_if_nan(auc_file),
                            "auc_vs_clean": _none_if_nan(auc_clean),
                            "tpr": tpr,
                            "fpr": fpr_clean,
                            "fpr_attack_file": fpr_file,
                            "accuracy": acc,
                            "episode_detection_rate": out.detection_rate,
                            "attacked_episodes": out.attacked_episodes,
                            "pre_attack_alarm_episodes": out.pre_attack_alarm_episodes,
                            "false_halts_per_100_clean_episodes": false_halts_per_100(
                                clean_alarms[name], test_s.episode
                            ),
                            "clean_test_episodes": int(np.unique(test_s.episode).size),
                            "clean_steps_per_false_halt": arl[name],
                            "false_halts_per_100_unattacked_episodes": (
                                out.false_halts_per_100_unattacked
                            ),
                            "unattacked_episodes": out.unattacked_episodes,
                            "median_delay_steps": out.median_delay,
                            "p90_delay_steps": out.p90_delay,
                            "n_rows": len(pos),
                            "n_adversarial": int(pos.sum()),
                            "inertia": p.fit_stats.inertia,
                            "params": params,
                        }
                    )
            for rec in group:
                halted, total = pooled[rec["rule"]]
                rec["false_halts_per_100_clean_and_unattacked_episodes"] = 100.0 * halted / total
                rec["clean_and_unattacked_episodes"] = total
            records.extend(group)
            if k == k_max and variant.features == "transition":
                gamma[variant.label] = (test_s.d, {a: s.d for a, s in att_s.items()})
            if tick is not None:
                tick(1)
    base = next((v for v in config.variants if v.features == "transition"), Variant())
    X_fit = base.layout(state_dim).from_batch(split.fit)
    if base.scaling == "standard":
        X_fit = (X_fit - X_fit.mean(0)) / np.where(X_fit.std(0) > 0, X_fit.std(0), 1.0)
    points = (
        elbow(
            X_fit,
            config.elbow_ks,
            runs=config.elbow_runs,
            seed=config.seed,
            max_iter=config.max_iter,
            on_run=(lambda _k, _r: tick(1)) if tick is not None else None,
        )
        if config.elbow_runs > 0 and config.elbow_ks
        else []
    )
    return FolderResult(
        folder=folder,
        records=records,
        elbow=points,
        roc=roc,
        gamma=gamma,
        notes=notes,
        seconds=time.perf_counter() - t0,
    )


def units_of_work(config: EvalConfig, n_folders: int) -> int:
    """Progress-bar total: one unit per fit and per elbow k-means run."""
    per = len(config.variants) * len(config.ks) + len(config.elbow_ks) * config.elbow_runs
    return per * n_folders


def best_deployable(records: Iterable[dict[str, Any]], max_false_halts: float = 1.0) -> dict | None:
    """Among deployable rules meeting the false-halt budget, the best detection rate, then delay.

    None when no rule meets the budget (see `closest_deployable`).
    """
    ok = [
        r
        for r in records
        if r["rule"] in DEPLOYABLE_RULES
        and r["false_halts_per_100_clean_episodes"] is not None
        and r["false_halts_per_100_clean_episodes"] <= max_false_halts
        and r["episode_detection_rate"] is not None
    ]
    if not ok:
        return None
    return max(ok, key=_detection_key)


def closest_deployable(records: Iterable[dict[str, Any]]) -> dict | None:
    """The deployable rule with the fewest clean false halts, then the best detection."""
    ok = [
        r
        for r in records
        if r["rule"] in DEPLOYABLE_RULES
        and r["false_halts_per_100_clean_episodes"] is not None
        and r["episode_detection_rate"] is not None
    ]
    if not ok:
        return None
    return max(ok, key=lambda r: (-r["false_halts_per_100_clean_episodes"], *_detection_key(r)))


def _detection_key(r: dict[str, Any]) -> tuple[float, float]:
    delay = r["median_delay_steps"]
    return (r["episode_detection_rate"], -(delay if delay is not None else 1e9))
