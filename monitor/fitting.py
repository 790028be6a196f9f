"""From clean episodes to a deployable monitor: fit, reference, calibrate, choose.

1. Algorithm 1: k-means over the fit episodes' transitions, eq. 6 radii (`fit_partition`), and
   every score's model on the same rows (`rlguard.monitor.scores`), except that the forward model of
   the dynamics score trains on a share of the fit episodes only: its regional residual scales
   come from the others, rows it never saw (a model is tighter on its own training rows, and
   scales taken there make new rows of a region it overfits look like attacks).
2. The calibration episodes are split by episode: the reference part gives each score's clean
   distribution (its p-values), the threshold part sets each candidate detector's threshold
   for the target false-halt rate per clean episode (`rlguard.monitor.conformal`).
3. The threshold part is split again by episode. The selection half chooses the deployed
   detector: each candidate, calibrated on the selection episodes, is run on their synthetic
   perturbations (`monitor.synthetic`), and the candidate that detects most is deployed; among
   candidates within 1% of the best, those whose threshold holds out of sample are kept (the
   selection episodes are halved at random several times, each half calibrates and the other
   counts its false halts: at most twice the target rate), and of those the shortest delay
   wins, then the lower out-of-sample rate, then the earlier candidate (simpler scores and
   rules first). The other half sets every detector's stored threshold and its rate bound
   (`CalibratedDetector.rate_bound`): a choice made on the episodes that then report the rate
   favours the candidate whose threshold those episodes happened to set low, and its promised
   rate would not hold on fresh ones. No attack data is used anywhere.
4. When the calibration episodes come from several behaviours (`groups`: a policy-independent
   fit on a mixture, one group per recorded batch), the threshold is also tested on a behaviour
   it was not calibrated on: for each group, a threshold set on the other groups' selection
   episodes counts that group's false halts (leave one behaviour out). Random halvings cannot
   see a rule that halts one behaviour only (a biased residual added up over many steps): both
   halves hold every behaviour. Among the tied candidates, those whose mean rate over the
   groups is at most twice the target come first (if none is, the lowest mean), then the
   halvings as above, then the rule of shorter memory (a per-step rule before windows): an
   agent no behaviour was misfits a little at every step, and a window adds that up
   (`choice_key`; figure `rule-memory`).
5. A fit for any policy (`groups` given) promises its rate for an episode of any length up to
   the longest the data hold, under every behaviour it was fitted on. An episode's maximum
   grows with its length, and in a mixture the behaviours whose steps score highest need not be
   those that run long (Acrobot: the trained victim swings fast and finishes in ~85 steps, a
   partly trained one barely swings and runs 500): agents that swing like the first for longer
   were halted in 10-20% of their clean episodes beside a threshold that held for both.
   So each behaviour g, of mean episode length L_g, gets the threshold at which an episode of
   the longest length T made of its steps is halted at the target rate: its own episodes'
   maxima at the rate 1 - (1 - rate)^(L_g / T) (T / L_g of its episodes end to end, the tail
   model's estimate beyond its largest), and every threshold is at least the largest of these.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from itertools import pairwise
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rlguard.monitor.conformal import DEFAULT_STRATA, Reference, conformal_threshold, episode_maxima
from rlguard.monitor.detector import DetectorSpec, StepScores, base_scores_of, step_scores
from rlguard.monitor.errors import PartitionError
from rlguard.monitor.features import TransitionLayout
from rlguard.monitor.partition import CalibratedDetector, Partition, fit_partition
from rlguard.monitor.scores import (
    DEFAULT_SCORES,
    CentroidScore,
    DynamicsScore,
    ScoreModel,
    ScoringBatch,
    action_columns,
    fit_displacement,
    fit_dynamics,
    fit_mahalanobis,
)
from rlguard.monitor.splits import episode_masks
from rlguard.monitor.synthetic import FAMILIES, perturb_episodes

__all__ = [
    "DEFAULT_RULES",
    "POLICY_INDEPENDENT_RULES",
    "FitConfig",
    "candidate_names",
    "dynamics_split",
    "fit_monitor",
]

DEFAULT_RULES = ("step", "window-4", "window-8", "window-16", "cusum-1", "page-hinkley-1")
#: The candidates of a partition for any policy. Beside an agent it was not fitted on, a monitor
#: knows that agent's clean residuals only approximately, and a rule of unbounded memory (CUSUM,
#: Page-Hinkley) adds up the smallest steady misfit until it halts a clean episode, the longer
#: the episode the surer; a window bounds what it adds. (A CartPole partition clustered
#: otherwise deployed cusum-1 and halted 66-100 of 100 clean episodes of retrained agents.)
POLICY_INDEPENDENT_RULES = ("step", "window-4", "window-8", "window-16")
_TIE = 0.01  # detection rates this close are a tie, broken by out-of-sample false halts
_HALVINGS = 16
#: Where the threshold episodes cannot resolve the target, a deployed threshold comes from the
#: tail scale's upper bound at this confidence (the choice's own calibrations use its estimate).
DEPLOYED_TAIL_CONFIDENCE = 0.95


@dataclass(frozen=True)
class FitConfig:
    """Everything a fit depends on (recorded in the partition's fit statistics)."""

    k: int = 1024
    seed: int = 0
    scaling: str = "standard"
    n_init: int = 1
    max_iter: int = 300
    #: Per clean episode: the false-halt rate every detector is calibrated for.
    target_rate: float = 0.005
    #: Of the calibration episodes, the fraction that gives the scores' clean references (rows
    #: matter there); the rest set the thresholds, where episodes matter: with the largest of
    #: n clean maxima as threshold, P(false-halt rate > 1%) = 0.99^n, 2% at n = 400.
    reference_fraction: float = 1 / 3
    scores: tuple[str, ...] = DEFAULT_SCORES
    rules: tuple[str, ...] = DEFAULT_RULES
    #: A detector name to deploy, or None to choose one on synthetic perturbations.
    deploy: str | None = None
    families: tuple[str, ...] = tuple(FAMILIES)
    #: Centroid-distance quantiles that stratify the shape scores' references.
    strata: tuple[float, ...] = DEFAULT_STRATA
    #: Of the fit episodes, the share the forward model does not train on: the dynamics
    #: score's regional residual scales come from them.
    scale_fraction: float = 0.2
    #: Of the threshold episodes, the share that chooses the deployed detector; the others set
    #: the thresholds and their rate bounds (none when a detector is given with `deploy`).
    selection_fraction: float = 0.5


@dataclass(frozen=True)
class Behaviours:
    """The behaviour and the length (steps) of each of a set of episodes (in the order of
    `episode_maxima`), and the longest episode of the fit's data: what the full-length
    threshold (module docstring, 5) needs."""

    groups: NDArray[np.int64]
    lengths: NDArray[np.int64]
    longest: int

    def subset(self, mask: NDArray[np.bool_]) -> Behaviours:
        return Behaviours(self.groups[mask], self.lengths[mask], self.longest)


def full_length_thresholds(
    maxima: NDArray[np.float64], behaviours: Behaviours, rate: float
) -> dict[str, tuple[float, bool]]:
    """Per behaviour: (threshold, resolved), the threshold that halts a clean episode of
    `behaviours.longest` steps of that behaviour at `rate`, from its own episodes' maxima
    (module docstring, 5); resolved False where they are too few for that rate and the tail
    model extrapolates."""
    out: dict[str, tuple[float, bool]] = {}
    for g in np.unique(behaviours.groups).tolist():
        mine = behaviours.groups == g
        share = float(np.mean(behaviours.lengths[mine])) / behaviours.longest
        out[str(g)] = conformal_threshold(maxima[mine], 1.0 - (1.0 - rate) ** share)
    return out


def _threshold(maxima: NDArray[np.float64], rate: float, behaviours: Behaviours | None, *,
               tail_confidence: float | None = None) -> tuple[float, bool]:
    """The conformal threshold of `maxima`, raised to the full-length one of every behaviour
    when there are behaviours; resolved only if the pooled target and the threshold that binds
    both are (a raise the tail model extrapolated is a promise the episodes cannot check)."""
    pooled, resolved = conformal_threshold(maxima, rate, tail_confidence=tail_confidence)
    if behaviours is None:
        return pooled, resolved
    threshold, binding = max([(pooled, resolved),
                              *full_length_thresholds(maxima, behaviours, rate).values()],
                             key=lambda pair: pair[0])
    return threshold, resolved and binding


def _per_episode(episodes: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Each episode's first row and its number of rows, in the order of `episode_maxima`
    (first appearance): index a per-row array with the first to get one value per episode."""
    _, first, counts = np.unique(episodes, return_index=True, return_counts=True)
    order = np.argsort(first)
    return first[order], counts[order]


def candidate_names(scores: tuple[str, ...], rules: tuple[str, ...]) -> list[str]:
    return [DetectorSpec(s, r).name for s in scores for r in rules]


def fit_monitor(
    X_fit: NDArray[np.float64],
    ep_fit: NDArray[np.int64],
    X_cal: NDArray[np.float64],
    ep_cal: NDArray[np.int64],
    *,
    layout: TransitionLayout,
    env_id: str,
    config: FitConfig = FitConfig(),
    meta: dict[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
    dynamics: ScoreModel | None = None,
    groups: NDArray[np.int64] | None = None,
    on_epoch: Callable[[int, int, float], None] | None = None,
) -> Partition:
    """A partition with its scores, references, calibrated detectors and the deployed one.

    `dynamics`: a forward model already fitted on these fit rows (it does not depend on the
    partition, so an evaluation over several k and scalings fits it once).
    `groups`: the behaviour each calibration row comes from (one value per episode, aligned
    with `ep_cal`), for a fit on a mixture of behaviours; with two or more groups among the
    threshold episodes the choice also weighs leave-one-behaviour-out false halts.
    `on_epoch`: told after each epoch of the forward model's training (`fit_dynamics`).
    """
    say = progress or (lambda _msg: None)
    cal_ids = np.unique(ep_cal)
    if cal_ids.size < 2:
        msg = (f"calibration needs at least 2 held-out clean episodes, got {cal_ids.size}: "
               "hold out more episodes")
        raise PartitionError(msg)
    if groups is not None:
        _check_groups(groups, ep_cal)
    scores = tuple(s for s in config.scores if s != "dynamics" or layout.kind == "transition")
    if not scores:
        msg = f"no candidate score among {', '.join(config.scores)} fits layout {layout.kind}"
        raise PartitionError(msg)
    say(f"k-means k={config.k} on {len(X_fit)} transitions")
    base = fit_partition(X_fit, config.k, seed=config.seed, env_id=env_id, layout=layout,
                         scaling=config.scaling, n_init=config.n_init, max_iter=config.max_iter,
                         meta=meta)
    models: dict[str, ScoreModel] = {"centroid": CentroidScore()}
    Z_fit = base.transform(X_fit)
    _, near_fit = base.nearest(Z_fit)
    needed = {b for s in scores for b in base_scores_of(s)}
    if "mahalanobis" in needed:
        say("cluster shapes (mahalanobis)")
        models["mahalanobis"] = fit_mahalanobis(Z_fit, near_fit, base.centroids)
    if layout.kind == "transition" and "dynamics" in needed:
        model_rows, scale_rows = dynamics_split(ep_fit, config)
        if dynamics is None:
            say(f"forward dynamics model (dynamics) on {np.unique(ep_fit[model_rows]).size} "
                f"episodes, regional scales on {np.unique(ep_fit[scale_rows]).size} others")
            dynamics = fit_dynamics(X_fit[model_rows], ep_fit[model_rows], layout,
                                    seed=config.seed, on_epoch=on_epoch)
        if isinstance(dynamics, DynamicsScore):
            dynamics = dynamics.localized(X_fit[scale_rows], near_fit[scale_rows], base.k,
                                          centroids=base.centroids)
        models["dynamics"] = dynamics
    if "displacement" in needed:
        moves = fit_displacement(X_fit, layout)
        if moves is not None:
            say(f"move set (displacement): {len(moves.moves)} distinct s' - s")
            models["displacement"] = moves
    ref_mask, thr_mask = episode_masks(
        ep_cal, (config.reference_fraction, 1 - config.reference_fraction), config.seed + 1
    )
    if not thr_mask.any():
        ref_mask, thr_mask = _halve(ep_cal)
    say(f"clean references on {np.unique(ep_cal[ref_mask]).size} episodes")
    X_ref = X_cal[ref_mask]
    Z_ref = base.transform(X_ref)
    d_ref, j_ref = base.nearest(Z_ref)
    batch = ScoringBatch(X_ref, Z_ref, d_ref, j_ref, base.centroids, layout)
    # Shape scores are referenced within strata of the centroid distance (monitor.conformal).
    references = {
        name: Reference.fit(m.score(batch), d_ref, () if name == "centroid" else config.strata)
        for name, m in models.items()
    }
    available = tuple(s for s in scores if all(b in models for b in base_scores_of(s)))
    if not available:
        msg = (f"none of the scores {', '.join(scores)} can be fitted here (displacement needs "
               "moves that repeat: a few distinct s' - s)")
        raise PartitionError(msg)
    unfit = replace(base, score_models=models, references=references)

    X_thr, ep_thr = X_cal[thr_mask], ep_cal[thr_mask]
    names = candidate_names(available, config.rules)
    sel_rows, fin_rows = _selection_split(ep_thr, config)
    disjoint = not np.array_equal(sel_rows, fin_rows)
    say(f"{len(names)} candidate detectors: thresholds on {np.unique(ep_thr[fin_rows]).size} "
        f"episodes" + (f", chosen on {np.unique(ep_thr[sel_rows]).size} others"
                       if disjoint else ""))
    clean = step_scores(unfit, X_thr, available)
    first, lengths = _per_episode(ep_thr)
    order = ep_thr[first]
    sel_ep, fin_ep = (np.isin(order, ep_thr[rows]) for rows in (sel_rows, fin_rows))
    maxima = {name: _clean_maxima(name, clean, ep_thr) for name in names}
    behaviours = None if groups is None else Behaviours(
        groups[thr_mask][first], lengths,
        int(max(_per_episode(ep_fit)[1].max(), _per_episode(ep_cal)[1].max())))
    fin_behaviours = None if behaviours is None else behaviours.subset(fin_ep)
    detectors = [_calibrate(name, maxima[name][fin_ep], config.target_rate, fin_behaviours)
                 for name in names]
    partition = replace(unfit, detectors=tuple(detectors))
    if config.deploy is not None:
        if config.deploy not in names:
            msg = f"--deploy {config.deploy!r} is not a candidate ({', '.join(names)})"
            raise PartitionError(msg)
        selection = {"chosen_by": "given", "deployed": config.deploy,
                     **_split_record(order, sel_ep, fin_ep, disjoint=False),
                     **_full_length_record(names, maxima, fin_ep, fin_behaviours, config)}
        return replace(partition, deployed=config.deploy, selection=selection)

    n = layout.state_dim
    states = np.vstack([X_fit[:, :n], X_fit[:, n + action_columns(layout):2 * n
                                              + action_columns(layout)]]) if (
        layout.kind == "transition") else X_fit
    sel_max = {name: maxima[name][sel_ep] for name in names}
    sel_behaviours = None if behaviours is None else behaviours.subset(sel_ep)
    sel_threshold = {name: _threshold(sel_max[name], config.target_rate, sel_behaviours)[0]
                     for name in names}
    perturbed = perturb_episodes(X_thr[sel_rows], ep_thr[sel_rows], layout, states.std(axis=0),
                                 states.mean(axis=0), seed=config.seed, families=config.families)
    say(f"choosing among {len(names)} detectors on {len(perturbed)} synthetic perturbations")
    table: dict[str, dict[str, Any]] = {
        name: {"per_family": {}, "cv_false_halt_rate": _cross_false_halts(
            sel_max[name], config.target_rate, config.seed)} for name in names
    }
    if sel_behaviours is not None and np.unique(sel_behaviours.groups).size >= 2:
        for name in names:
            table[name].update(mixture_columns(name, sel_max[name], sel_behaviours,
                                               config.target_rate))
    for ps in perturbed:
        steps = step_scores(partition, ps.X, available)
        for name in names:
            spec = DetectorSpec.parse(name)
            rule = spec.make_rule()
            stat = rule.run(steps[spec.score].rule_input(rule), ps.episode)
            table[name]["per_family"][ps.family] = _detection(
                stat > sel_threshold[name], ps.episode, ps.attack_start)
    for row in table.values():
        fam = row["per_family"].values()
        row["mean_detection"] = float(np.mean([f["detection"] for f in fam])) if fam else 0.0
        delays = [f["median_delay"] for f in fam if f["median_delay"] is not None]
        row["mean_delay"] = float(np.mean(delays)) if delays else None
    chosen = _choose(names, table, config.target_rate)
    selection = {
        "chosen_by": "synthetic perturbations of clean selection episodes",
        "deployed": chosen,
        "families": [ps.family for ps in perturbed],
        "target_rate": config.target_rate,
        "reference_episodes": int(np.unique(ep_cal[ref_mask]).size),
        **_split_record(order, sel_ep, fin_ep, disjoint=disjoint),
        "rate_bound": partition.calibrated(chosen).rate_bound,  # type: ignore[union-attr]
        **_full_length_record(names, maxima, fin_ep, fin_behaviours, config),
        "candidates": table,
    }
    say(f"deployed {chosen} ({table[chosen]['mean_detection']:.3f} of synthetic episodes)")
    return replace(partition, deployed=chosen, selection=selection)


def dynamics_split(
    ep_fit: NDArray[np.int64], config: FitConfig
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Rows of the fit episodes the forward model trains on, and the rows (other episodes) its
    regional residual scales come from; with too few episodes to split, all rows for both."""
    if np.unique(ep_fit).size < 2 or config.scale_fraction <= 0:
        every = np.ones(ep_fit.size, dtype=bool)
        return every, every
    model, scale = episode_masks(ep_fit, (1 - config.scale_fraction, config.scale_fraction),
                                 config.seed + 2)
    if not scale.any():
        return model, model
    return model, scale


def _selection_split(
    ep_thr: NDArray[np.int64], config: FitConfig
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Rows of the threshold episodes that choose the detector, and the rows (other episodes)
    that set the thresholds; the same rows twice when no choice is made or too few episodes."""
    every = np.ones(ep_thr.size, dtype=bool)
    if config.deploy is not None or np.unique(ep_thr).size < 2:
        return every, every
    sel, fin = episode_masks(ep_thr, (config.selection_fraction,
                                      1 - config.selection_fraction), config.seed + 3)
    if not sel.any() or not fin.any():
        return every, every
    return sel, fin


def _split_record(order: NDArray[np.int64], sel_ep: NDArray[np.bool_],
                  fin_ep: NDArray[np.bool_], *, disjoint: bool) -> dict[str, Any]:
    """Which calibration episodes chose the detector and which set the thresholds."""
    return {"threshold_episodes": int(fin_ep.sum()),
            "selection_episodes": int(sel_ep.sum()) if disjoint else 0,
            "disjoint": disjoint,
            "threshold_episode_ids": [int(e) for e in order[fin_ep]],
            "selection_episode_ids": [int(e) for e in order[sel_ep]] if disjoint else []}


def _check_groups(groups: NDArray[np.int64], ep_cal: NDArray[np.int64]) -> None:
    if groups.shape != ep_cal.shape:
        msg = f"groups has shape {groups.shape}, the calibration episodes {ep_cal.shape}"
        raise PartitionError(msg)
    starts = np.flatnonzero(np.r_[True, ep_cal[1:] != ep_cal[:-1]])
    per_run = np.repeat(groups[starts], np.diff(np.r_[starts, ep_cal.size]))
    if np.any(per_run != groups):
        msg = "groups must be constant within each calibration episode"
        raise PartitionError(msg)


def _full_length_record(names: list[str], maxima: dict[str, NDArray[np.float64]],
                        fin_ep: NDArray[np.bool_], behaviours: Behaviours | None,
                        config: FitConfig) -> dict[str, Any]:
    """What the full-length thresholds were (module docstring, 5), for the fit's report."""
    if behaviours is None:
        return {}
    raised = {name: full_length_thresholds(maxima[name][fin_ep], behaviours, config.target_rate)
              for name in names}
    return {"full_length": {
        "episode_steps": behaviours.longest,
        "behaviour_episode_steps": {
            str(g): float(np.mean(behaviours.lengths[behaviours.groups == g]))
            for g in np.unique(behaviours.groups).tolist()},
        "behaviour_episodes": {str(g): int(np.sum(behaviours.groups == g))
                               for g in np.unique(behaviours.groups).tolist()},
        "pooled_thresholds": {name: conformal_threshold(
            maxima[name][fin_ep], config.target_rate,
            tail_confidence=DEPLOYED_TAIL_CONFIDENCE)[0] for name in names},
        "thresholds": {name: {g: t for g, (t, _) in per.items()} for name, per in raised.items()},
        "resolved": {name: {g: ok for g, (_, ok) in per.items()} for name, per in raised.items()},
    }}


def mixture_columns(name: str, maxima: NDArray[np.float64], behaviours: Behaviours,
                    rate: float) -> dict[str, Any]:
    """A candidate's selection columns for a mixture of behaviours: each group's false halts
    left out (`_behaviour_false_halts`) and its rule's memory (None: unbounded)."""
    return {**_behaviour_false_halts(maxima, behaviours, rate),
            "memory": DetectorSpec.parse(name).memory}


def _behaviour_false_halts(
    maxima: NDArray[np.float64], behaviours: Behaviours, rate: float
) -> dict[str, Any]:
    """Each group's false halts under a threshold set on the other groups' episode maxima."""
    per_group: dict[str, float] = {}
    groups = behaviours.groups
    for g in np.unique(groups).tolist():
        held = groups == g
        threshold, _ = _threshold(maxima[~held], rate, behaviours.subset(~held))
        per_group[str(g)] = float(np.mean(maxima[held] > threshold))
    rates = list(per_group.values())
    return {"behaviour_false_halt_rates": per_group,
            "behaviour_false_halt_mean": float(np.mean(rates)),
            "behaviour_false_halt_max": float(np.max(rates))}


def _halve(ep: NDArray[np.int64]) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    ids = np.unique(ep)
    first = np.isin(ep, ids[: len(ids) // 2])
    return first, ~first


def _clean_maxima(
    name: str, clean: dict[str, StepScores], episodes: NDArray[np.int64]
) -> NDArray[np.float64]:
    spec = DetectorSpec.parse(name)
    rule = spec.make_rule()
    return episode_maxima(rule.run(clean[spec.score].rule_input(rule), episodes), episodes)


def _cross_false_halts(maxima: NDArray[np.float64], rate: float, seed: int) -> float:
    """False halts of half the clean episodes under a threshold set on the other half."""
    rng = np.random.default_rng(seed)
    halted = total = 0
    for _ in range(_HALVINGS):
        order = rng.permutation(maxima.size)
        a, b = maxima[order[: maxima.size // 2]], maxima[order[maxima.size // 2 :]]
        for fit_half, test_half in ((a, b), (b, a)):
            if fit_half.size and test_half.size:
                threshold, _ = conformal_threshold(fit_half, rate)
                halted += int(np.sum(test_half > threshold))
                total += test_half.size
    return halted / total if total else 0.0


def _calibrate(name: str, maxima: NDArray[np.float64], rate: float,
               behaviours: Behaviours | None = None) -> CalibratedDetector:
    # The deployed promise: an unresolved target takes the tail scale's 95% upper bound.
    threshold, resolved = _threshold(maxima, rate, behaviours,
                                     tail_confidence=DEPLOYED_TAIL_CONFIDENCE)
    return CalibratedDetector(name=name, threshold=threshold, target_rate=rate,
                              episodes=int(maxima.size), resolved=resolved,
                              halted=int(np.sum(maxima > threshold)))


def _detection(
    alarm: NDArray[np.bool_], episodes: NDArray[np.int64], start: dict[int, int]
) -> dict[str, Any]:
    """Share of episodes whose first alarm comes at or after the first perturbed row."""
    detected, delays = 0, []
    bounds = np.flatnonzero(np.r_[True, episodes[1:] != episodes[:-1], True])
    for lo, hi in pairwise(bounds.tolist()):
        e = int(episodes[lo])
        hits = np.flatnonzero(alarm[lo:hi])
        if hits.size and hits[0] >= start[e]:
            detected += 1
            delays.append(int(hits[0] - start[e]))
    total = len(bounds) - 1
    return {"detection": detected / total if total else 0.0,
            "median_delay": float(np.median(delays)) if delays else None}


def choice_key(row: dict[str, Any], target_rate: float) -> tuple[float, bool, float, float,
                                                              float]:
    """Among equally detecting candidates: holds on a left-out behaviour (when the row has
    behaviour groups; else, or if none does, the lowest such rate), holds out of sample, then
    for a mixture of behaviours the rule of shorter memory, then shorter delay, lower rate.

    A policy-independent partition serves agents none of its behaviours was: such an agent's
    residuals are a little above the clean ones at every step (its states and actions are
    others'), and a rule that averages steps adds that up where a per-step rule does not
    (figure `rule-memory`: each -any file's candidates beside the validation and test pools).
    """
    delay = row["mean_delay"] if row["mean_delay"] is not None else math.inf
    cv = row["cv_false_halt_rate"]
    behaviour = row.get("behaviour_false_halt_mean", 0.0)
    memory = row.get("memory", 0.0)  # only a mixture's rows have it (`mixture_columns`)
    return (behaviour if behaviour > 2.0 * target_rate else 0.0, cv > 2.0 * target_rate,
            math.inf if memory is None else float(memory), delay, cv)


def _choose(names: list[str], table: dict[str, dict[str, Any]], target_rate: float) -> str:
    best = max(table[n]["mean_detection"] for n in names)
    tied = [n for n in names if table[n]["mean_detection"] >= best - _TIE]
    return min(tied, key=lambda n: (*choice_key(table[n], target_rate), names.index(n)))
