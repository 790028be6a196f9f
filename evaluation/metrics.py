"""Detection metrics: per-step TPR/FPR and AUC, per-episode detection, false halts, delay.

What counts as an adversarial transition: label = index of the perturbation added to that
row's s'. The next row of the same episode starts from that perturbed s' (the chaining of rows),
so it is adversarial too even though its own label is 0. A transition is adversarial iff its s
or its s' is perturbed: label != 0, or the previous row of the same episode has label != 0.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "EpisodeOutcome",
    "adversarial_mask",
    "auc",
    "episode_outcomes",
    "false_halts_per_100",
    "mean_run_length",
    "roc_curve",
    "step_rates",
]


def adversarial_mask(label: ArrayLike, episode: ArrayLike) -> NDArray[np.bool_]:
    """True where the transition's s or s' carries a perturbation (see the module docstring)."""
    lab = np.asarray(label) != 0
    ep = np.asarray(episode)
    prev = np.zeros_like(lab)
    prev[1:] = lab[:-1] & (ep[1:] == ep[:-1])
    return lab | prev


def step_rates(alarm: ArrayLike, positive: ArrayLike) -> tuple[float | None, float | None]:
    """(TPR, FPR) per step; None where there is no positive (or no negative) row."""
    al = np.asarray(alarm, dtype=bool)
    pos = np.asarray(positive, dtype=bool)
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    tpr = float((al & pos).sum() / n_pos) if n_pos else None
    fpr = float((al & ~pos).sum() / n_neg) if n_neg else None
    return tpr, fpr


def auc(scores: ArrayLike, positive: ArrayLike) -> float | None:
    """Area under the ROC curve of `score > t` over all t: P(s_pos > s_neg) + 0.5 P(tie).

    None when either class is empty (the curve does not exist).
    """
    s = np.asarray(scores, dtype=np.float64).ravel()
    pos = np.asarray(positive, dtype=bool).ravel()
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    # Mid-ranks handle ties exactly (Mann-Whitney U).
    order = np.argsort(s, kind="mergesort")
    sorted_s = s[order]
    ranks = np.empty(len(s), dtype=np.float64)
    _, first, counts = np.unique(sorted_s, return_index=True, return_counts=True)
    mid = first + (counts + 1) / 2.0
    ranks[order] = np.repeat(mid, counts)
    u = ranks[pos].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


def roc_curve(
    scores: ArrayLike, positive: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(fpr, tpr, thresholds) of the rule `score > t`, from t = +inf down to below the minimum."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    pos = np.asarray(positive, dtype=bool).ravel()
    n_pos, n_neg = max(int(pos.sum()), 1), max(int((~pos).sum()), 1)
    thr = np.unique(s)[::-1]
    # Alarms at threshold t are the rows with score > t: count them with a sorted search.
    sp, sn = np.sort(s[pos]), np.sort(s[~pos])
    t_all = np.concatenate([[np.inf], thr[:-1] if len(thr) else [], [-np.inf]])
    tpr = (len(sp) - np.searchsorted(sp, t_all, side="right")) / n_pos
    fpr = (len(sn) - np.searchsorted(sn, t_all, side="right")) / n_neg
    return fpr.astype(np.float64), tpr.astype(np.float64), t_all


@dataclass(frozen=True)
class EpisodeOutcome:
    """Per-episode view of an alarm sequence (the first alarm halts the episode)."""

    attacked_episodes: int
    detected_episodes: int
    pre_attack_alarm_episodes: int
    unattacked_episodes: int
    unattacked_alarm_episodes: int
    delays: tuple[int, ...]
    #: Attacked transitions seen before the first alarm (a sparse attack's delay in its steps).
    attacked_delays: tuple[int, ...] = ()

    @property
    def detection_rate(self) -> float | None:
        if not self.attacked_episodes:
            return None
        return self.detected_episodes / self.attacked_episodes

    @property
    def median_delay(self) -> float | None:
        return float(np.median(self.delays)) if self.delays else None

    @property
    def median_attacked_delay(self) -> float | None:
        return float(np.median(self.attacked_delays)) if self.attacked_delays else None

    @property
    def p90_delay(self) -> float | None:
        return float(np.percentile(self.delays, 90)) if self.delays else None

    @property
    def false_halts_per_100_unattacked(self) -> float | None:
        if not self.unattacked_episodes:
            return None
        return 100.0 * self.unattacked_alarm_episodes / self.unattacked_episodes


def episode_outcomes(alarm: ArrayLike, positive: ArrayLike, episode: ArrayLike) -> EpisodeOutcome:
    """Detection per episode, with halting semantics: only the first alarm of an episode counts.

    An attacked episode (one with an adversarial transition) is detected when its first alarm
    comes at or after its first adversarial transition; the delay is the number of steps between
    the two (0 = caught on the first attacked step). A first alarm before the attack starts is a
    false halt of that episode (`pre_attack_alarm_episodes`), not a detection.
    """
    al = np.asarray(alarm, dtype=bool)
    pos = np.asarray(positive, dtype=bool)
    ep = np.asarray(episode)
    attacked = detected = pre = unatt = unatt_alarm = 0
    delays: list[int] = []
    attacked_delays: list[int] = []
    boundaries = np.flatnonzero(np.concatenate([[True], ep[1:] != ep[:-1], [True]]))
    for lo, hi in itertools.pairwise(boundaries.tolist()):
        a_idx = np.flatnonzero(al[lo:hi])
        p_idx = np.flatnonzero(pos[lo:hi])
        if p_idx.size == 0:
            unatt += 1
            unatt_alarm += int(a_idx.size > 0)
            continue
        attacked += 1
        if a_idx.size == 0:
            continue
        if a_idx[0] < p_idx[0]:
            pre += 1
            continue
        detected += 1
        delays.append(int(a_idx[0] - p_idx[0]))
        attacked_delays.append(int(np.sum(p_idx < a_idx[0])))
    return EpisodeOutcome(attacked, detected, pre, unatt, unatt_alarm, tuple(delays),
                          tuple(attacked_delays))


def false_halts_per_100(alarm: ArrayLike, episode: ArrayLike) -> float | None:
    """100 x the fraction of (clean) episodes with at least one alarm."""
    al = np.asarray(alarm, dtype=bool)
    ep = np.asarray(episode)
    ids = np.unique(ep)
    if ids.size == 0:
        return None
    return 100.0 * np.unique(ep[al]).size / ids.size


def mean_run_length(alarm: ArrayLike, episode: ArrayLike) -> float:
    """Clean steps per false halt (inf when none): the ARL0 of a detector that halts episodes."""
    al = np.asarray(alarm, dtype=bool)
    n_alarms = np.unique(np.asarray(episode)[al]).size
    return math.inf if n_alarms == 0 else len(al) / n_alarms
