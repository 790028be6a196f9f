"""The whole evaluation on a tree of folders in the authors' format (`rlguard paper-data`).

Per folder: fit on `standard_transitions` (once per k and feature variant) exactly as
`rlguard fit` does, split `validation` by episode into a calibration part (references and
thresholds) and a clean test part, and score the test episodes and every attack file with
every calibrated detector. False-halt figures come from the clean test episodes, used neither
for fitting nor for calibrating. The folder's deployed configuration (variant, k, detector) is
the one that detects most synthetic perturbations of clean episodes: no attack file is read to
choose it. The oracle best per attack file is reported beside it, as an upper bound.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rlguard.evaluation.elbow import DEFAULT_ELBOW_KS, ElbowPoint, elbow
from rlguard.evaluation.metrics import (
    adversarial_mask,
    auc,
    episode_outcomes,
    roc_curve,
    step_rates,
)
from rlguard.evaluation.paper_data import PaperFolder, read_paper_file
from rlguard.monitor.conformal import clopper_pearson
from rlguard.monitor.detector import Detector, DetectorSpec, step_scores
from rlguard.monitor.features import TransitionLayout
from rlguard.monitor.fitting import DEFAULT_RULES, FitConfig, choice_key, fit_monitor
from rlguard.monitor.splits import episode_masks
from rlguard.protocol.batch import TransitionBatch

__all__ = [
    "PAPER_TABLE3",
    "PAPER_TABLE4",
    "EvalConfig",
    "FolderResult",
    "Variant",
    "evaluate_folder",
    "oracle_best",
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

    ks: tuple[int, ...] = (1024,)
    variants: tuple[Variant, ...] = field(default_factory=default_variants)
    seed: int = 0
    n_init: int = 1
    max_iter: int = 100
    calibration_fraction: float = 0.5
    #: Per clean episode, what every detector is calibrated for (as `rlguard fit`).
    target_rate: float = 0.005
    rules: tuple[str, ...] = DEFAULT_RULES
    elbow_ks: tuple[int, ...] = DEFAULT_ELBOW_KS
    elbow_runs: int = 3
    sma_window: int = 1000
    #: The budget a detector must meet on the clean test episodes to count as the oracle best.
    max_false_halts_per_100: float = 1.0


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


def _variant_rank(variant: Variant) -> int:
    """Tie-break among equally good deployments: fewer features, then standardised first."""
    order = [("transition", False, "standard"), ("transition", True, "standard"),
             ("transition", False, "raw"), ("transition", True, "raw")]
    key = (variant.features, variant.reward_column, variant.scaling)
    return order.index(key) if key in order else len(order)


def evaluate_folder(
    folder: PaperFolder,
    config: EvalConfig,
    *,
    progress: Callable[[str], None] | None = None,
    tick: Callable[[int], None] | None = None,
) -> FolderResult:
    """All records of one folder; `tick(n)` is called as fits and elbow runs complete.

    Every partition is made by `rlguard.monitor.fitting.fit_monitor` (what `rlguard fit` runs) and
    every detector scored with `rlguard.monitor.detector.Detector` (what the monitor node serves).
    """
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
    dynamics = None
    deploy_candidates: list[dict[str, Any]] = []
    n_test = int(np.unique(split.test.episode).size)
    for variant in config.variants:
        layout = variant.layout(state_dim)
        for k in config.ks:
            label = f"{folder.domain}/{folder.folder} {variant.label} k={k}"
            if progress is not None:
                progress(label)
            X_fit = layout.from_batch(split.fit)
            fit_config = FitConfig(k=k, seed=config.seed, scaling=variant.scaling,
                                   n_init=config.n_init, max_iter=config.max_iter,
                                   target_rate=config.target_rate, rules=config.rules)
            p = fit_monitor(X_fit, split.fit.episode, layout.from_batch(split.calibration),
                            split.calibration.episode, layout=layout, env_id=folder.domain,
                            config=fit_config, dynamics=dynamics)
            if layout.kind == "transition" and dynamics is None:
                dynamics = p.score_models.get("dynamics")
            X_test = layout.from_batch(split.test)
            X_att = {a: layout.from_batch(b) for a, b in attacks.items()}
            # Every score's per-step values once per data set; each detector then only runs
            # its rule over them (Detector.judge, the arithmetic of Detector.score_episodes).
            present = tuple(dict.fromkeys(DetectorSpec.parse(n).score for n in p.detector_names))
            test_steps = step_scores(p, X_test, present)
            att_steps = {a: step_scores(p, X, present) for a, X in X_att.items()}
            group: list[dict[str, Any]] = []
            scored_scores: set[str] = set()
            for name in p.detector_names:
                det = Detector(p, name)
                clean_v = det.judge(test_steps[det.spec.score], split.test.episode)
                halted = int(np.unique(split.test.episode[clean_v.alarm]).size)
                ci = clopper_pearson(halted, n_test)
                first = len(group)
                pooled = [halted, n_test]  # + the unattacked episodes of every attack file
                for a, b in attacks.items():
                    pos = positives[a]
                    v = det.judge(att_steps[a][det.spec.score], b.episode)
                    score = v.steps.score
                    auc_file = auc(score, pos)
                    both = np.concatenate([score[pos], clean_v.steps.score])
                    lab = np.concatenate([np.ones(int(pos.sum()), bool),
                                          np.zeros(len(clean_v), bool)])
                    auc_clean = auc(both, lab)
                    if det.spec.score not in scored_scores and pos.any() and k == k_max:
                        fpr_c, tpr_c, _ = roc_curve(both, lab)
                        roc.setdefault(variant.label, {}).setdefault(k, {})[
                            f"{a} {det.spec.score}"] = (fpr_c, tpr_c, float(auc_clean or 0.0))
                    tpr, fpr_file = step_rates(v.alarm, pos)
                    _, fpr_clean = step_rates(clean_v.alarm, np.zeros(len(clean_v), bool))
                    out = episode_outcomes(v.alarm, pos, b.episode)
                    pooled[0] += out.unattacked_alarm_episodes
                    pooled[1] += out.unattacked_episodes
                    cal = p.calibrated(name)
                    group.append({
                        "domain": folder.domain,
                        "folder": folder.folder,
                        "attack": a,
                        "k": k,
                        "k_used": p.k,
                        "rule": name,
                        "score": det.spec.score,
                        "rule_kind": det.spec.rule,
                        "features": variant.features,
                        "reward_column": variant.reward_column,
                        "scaling": variant.scaling,
                        "deployed": False,
                        "auc": _none_if_nan(auc_file),
                        "auc_vs_clean": _none_if_nan(auc_clean),
                        "tpr": tpr,
                        "fpr": fpr_clean,
                        "fpr_attack_file": fpr_file,
                        "accuracy": float(np.mean(v.alarm == pos)),
                        "episode_detection_rate": out.detection_rate,
                        "attacked_episodes": out.attacked_episodes,
                        "pre_attack_alarm_episodes": out.pre_attack_alarm_episodes,
                        "false_halts_per_100_clean_episodes": 100.0 * halted / n_test,
                        "false_halts_ci95_per_100": [100.0 * ci[0], 100.0 * ci[1]],
                        "clean_test_episodes": n_test,
                        "false_halts_per_100_unattacked_episodes": (
                            out.false_halts_per_100_unattacked),
                        "unattacked_episodes": out.unattacked_episodes,
                        "median_delay_steps": out.median_delay,
                        "p90_delay_steps": out.p90_delay,
                        "median_delay_attacked_steps": out.median_attacked_delay,
                        "n_rows": len(pos),
                        "n_adversarial": int(pos.sum()),
                        "inertia": p.fit_stats.inertia,
                        "params": {
                            "threshold": det.threshold,
                            "target_false_halt_rate": None if cal is None else cal.target_rate,
                            "calibration_episodes": None if cal is None else cal.episodes,
                            "resolved": None if cal is None else cal.resolved,
                            "synthetic_detection": p.selection.get("candidates", {}).get(
                                name, {}).get("mean_detection"),
                        },
                    })
                for rec in group[first:]:
                    rec["false_halts_per_100_clean_and_unattacked_episodes"] = (
                        100.0 * pooled[0] / pooled[1])
                    rec["clean_and_unattacked_episodes"] = pooled[1]
                scored_scores.add(det.spec.score)
                if name == "centroid/paper" and k == k_max and variant.features == "transition":
                    gamma[variant.label] = (
                        clean_v.steps.distance,
                        {a: att_steps[a]["centroid"].distance for a in attacks},
                    )
            if variant.features == "transition" and p.deployed is not None:
                row = p.selection["candidates"][p.deployed]
                deploy_candidates.append({
                    "detection": row["mean_detection"], "variant": variant.label, "k": k,
                    "tie_break": (*choice_key(row, config.target_rate), _variant_rank(variant),
                                  -k),
                    "rule": p.deployed, "group": group})
            records.extend(group)
            if tick is not None:
                tick(1)
    if deploy_candidates:
        # As within one fit (monitor.fitting.choice_key): the best synthetic detection up to 1%,
        # a threshold that holds out of sample, the shorter delay, fewer features, larger k.
        best = max(c["detection"] for c in deploy_candidates)
        chosen = min((c for c in deploy_candidates if c["detection"] >= best - 0.01),
                     key=lambda c: c["tie_break"])
        for rec in chosen["group"]:
            if rec["rule"] == chosen["rule"]:
                rec["deployed"] = True
        notes.append(f"deployed: {chosen['rule']} on {chosen['variant']} k={chosen['k']} "
                     "(chosen on synthetic perturbations of clean episodes)")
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


def oracle_best(records: Iterable[dict[str, Any]], max_false_halts: float = 1.0) -> dict | None:
    """With hindsight: the calibrated detector within the false-halt budget that detects most.

    It is chosen per attack file, which no deployed monitor can do: an upper bound.
    """
    ok = [
        r
        for r in records
        if r["rule"] != "centroid/paper"
        and r["false_halts_per_100_clean_episodes"] is not None
        and r["false_halts_per_100_clean_episodes"] <= max_false_halts
        and r["episode_detection_rate"] is not None
    ]
    if not ok:
        return None
    return max(ok, key=_detection_key)


def _detection_key(r: dict[str, Any]) -> tuple[float, float]:
    delay = r["median_delay_steps"]
    return (r["episode_detection_rate"], -(delay if delay is not None else 1e9))
