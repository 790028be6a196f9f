"""`Detector`: a partition, one score and one rule, for a live stream and a recording alike.

A detector is named `<score>/<rule>`, e.g. `combined/window-8` or `centroid/paper`. Its per-step
evidence is e = -log p, p the score's split-conformal p-value against clean calibration
scores (`rlguard.monitor.conformal`); a pooled score pools base scores' p-values with
Bonferroni, p = min(1, m * min_i p_i), so a transition surprising to any of them is surprising:
`combined` centroid, mahalanobis and dynamics, `physics` dynamics and displacement
(`rlguard.monitor.scores.POOLS`). The rule
turns evidence into a statistic; the partition stores each detector's threshold, calibrated on
clean episodes for a false-halt rate.

`stream()` gives the online form (`reset` per episode, `score_one` per step, one per run);
`score_episodes` the batch form. Both run the same arithmetic, so a recording scored offline
reproduces the live verdicts bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rlguard.monitor.conformal import reference_table
from rlguard.monitor.errors import DetectorInputError, PartitionError
from rlguard.monitor.kernels import (
    OUT_CENTROID,
    OUT_D2,
    OUT_DISPLACEMENT,
    OUT_DYNAMICS,
    OUT_MAHALANOBIS,
    OUT_P,
    step_row,
)
from rlguard.monitor.rules import Rule, make_rule
from rlguard.monitor.scores import (
    BASE_SCORES,
    POOLS,
    SCORE_NAMES,
    DisplacementScore,
    DynamicsScore,
    MahalanobisScore,
    ScoringBatch,
)

if TYPE_CHECKING:
    from rlguard.monitor.partition import Partition


__all__ = [
    "BatchVerdict",
    "Detector",
    "DetectorInputError",
    "DetectorSpec",
    "DetectorStream",
    "StepScores",
    "Verdict",
    "step_scores",
]


def base_scores_of(score: str) -> tuple[str, ...]:
    """The base scores a score needs computed (a pooled score's, `POOLS`)."""
    return POOLS.get(score, (score,))


@dataclass(frozen=True)
class DetectorSpec:
    """Which score and which rule: the name `<score>/<rule label>`."""

    score: str
    rule: str

    def __post_init__(self) -> None:
        if self.score not in SCORE_NAMES:
            msg = f"unknown score {self.score!r}: scores are {', '.join(SCORE_NAMES)}"
            raise PartitionError(msg)
        rule = make_rule(self.rule)  # validates the label
        if rule.label != self.rule:
            object.__setattr__(self, "rule", rule.label)
        if not rule.reads_evidence and self.score != "centroid":
            msg = "the paper's rule reads the centroid distance: use 'centroid/paper'"
            raise PartitionError(msg)

    @property
    def name(self) -> str:
        return f"{self.score}/{self.rule}"

    @property
    def memory(self) -> float | None:
        """How many of the latest per-step values the rule reads; None: all since the episode
        began (stored in JSON, which has no inf)."""
        steps = make_rule(self.rule).memory
        return steps if math.isfinite(steps) else None

    @classmethod
    def parse(cls, name: str) -> DetectorSpec:
        score, sep, rule = name.partition("/")
        if not sep:
            msg = f"a detector is named <score>/<rule>, e.g. combined/window-8; got {name!r}"
            raise PartitionError(msg)
        return cls(score, rule)

    def make_rule(self) -> Rule:
        return make_rule(self.rule)

    @property
    def uses(self) -> tuple[str, ...]:
        """The base scores this detector needs computed."""
        return base_scores_of(self.score)


class Verdict(NamedTuple):
    """One transition: the paper's distance and radius, the detector's evidence and alarm.

    A named tuple, not a frozen dataclass: as immutable, and made in a fifth of the time (one
    is made a step, and a frozen dataclass sets each field through `object.__setattr__`)."""

    distance: float
    nearest: int
    radius: float
    paper_alarm: bool
    score: float
    p_value: float
    statistic: float
    threshold: float
    alarm: bool


@dataclass(frozen=True, eq=False)
class StepScores:
    """Per-row values before any rule: distance, nearest, radius, the score and its evidence."""

    distance: NDArray[np.float64]
    nearest: NDArray[np.int64]
    radius: NDArray[np.float64]
    score: NDArray[np.float64]
    p_value: NDArray[np.float64]

    @property
    def evidence(self) -> NDArray[np.float64]:
        return 0.0 - np.log(self.p_value)  # 0.0 - x: p = 1 gives 0, not -0

    def rule_input(self, rule: Rule) -> NDArray[np.float64]:
        return self.evidence if rule.reads_evidence else self.distance - self.radius


@dataclass(frozen=True, eq=False)
class BatchVerdict:
    """The fields of `Verdict` as arrays, one entry per row."""

    steps: StepScores
    statistic: NDArray[np.float64]
    threshold: float
    alarm: NDArray[np.bool_]

    def __len__(self) -> int:
        return len(self.statistic)

    def __getitem__(self, i: int) -> Verdict:
        s = self.steps
        return Verdict(
            float(s.distance[i]), int(s.nearest[i]), float(s.radius[i]),
            bool(s.distance[i] > s.radius[i]), float(s.score[i]), float(s.p_value[i]),
            float(self.statistic[i]), self.threshold, bool(self.alarm[i]),
        )


def step_scores(
    partition: Partition, X: NDArray[np.float64], scores: tuple[str, ...]
) -> dict[str, StepScores]:
    """Per-step values of checked rows under each named score, every base score computed once.

    The one path from rows to p-values: the live detector, the calibration and the evaluation
    all go through it.
    """
    p = partition
    needed = sorted({b for s in scores for b in base_scores_of(s)}, key=BASE_SCORES.index)
    missing = [s for s in needed if s not in p.score_models or s not in p.references]
    if missing:
        msg = f"partition {p.partition_id} has no fitted and referenced {', '.join(missing)} score"
        raise PartitionError(msg)
    m = max(p.score_models[s].clusters_needed for s in needed)
    with np.errstate(over="ignore", invalid="ignore"):
        Z = p.transform(X)
        # One search serves the centroid distance and the Mahalanobis candidates.
        if len(Z) == 1:
            j, d2 = p.search.one(Z[0], m)
            cand = np.array([j], dtype=np.int64)
            dist = np.array([math.sqrt(d2[0])])
        else:
            cand, d2_all = p.search.many(Z, m)
            dist = np.sqrt(d2_all[:, 0])
        nearest = cand[:, 0]
        batch = ScoringBatch(X, Z, dist, nearest, p.centroids, p.layout, candidates=cand)
        values = {s: p.score_models[s].score(batch) for s in needed}
    for s, v in values.items():
        if not np.isfinite(v).all():
            row = int(np.argmax(~np.isfinite(v)))
            msg = f"{s} score overflows for row {row}: its values are too large to score"
            raise DetectorInputError(msg)
    if not np.isfinite(dist).all():  # reported in every verdict, whichever score is used
        row = int(np.argmax(~np.isfinite(dist)))
        msg = f"centroid distance overflows for row {row}: its values are too large to score"
        raise DetectorInputError(msg)
    pvals = {s: p.references[s].p_values(v, dist) for s, v in values.items()}
    radius = p.radii[nearest]
    out = {}
    for s in scores:
        if s in POOLS:
            pooled = [pvals[b] for b in POOLS[s]]
            p_value = np.minimum(1.0, len(pooled) * np.minimum.reduce(pooled))
            out[s] = StepScores(dist, nearest, radius, 0.0 - np.log(p_value), p_value)
        else:
            out[s] = StepScores(dist, nearest, radius, values[s], pvals[s])
    return out


def _neg_log(p_value: float) -> float:
    """-log p of one value by numpy's log, as `StepScores.evidence` takes it (0 for p = 1).

    numpy's log, not libm's: they differ in the last bit for some values. On a numpy scalar
    it runs the same loop as on an array, at a third of the cost of making one."""
    return 0.0 - float(np.log(np.float64(p_value)))


class _RowKernel:
    """One row through `rlguard.monitor.kernels.step_row`: the partition's arrays and work buffers.

    Used by one thread at a time (a detector serves one node's loop).
    """

    def __init__(self, partition: Partition, needed: tuple[str, ...]) -> None:
        p = partition
        w = p.layout.width
        maha = p.score_models.get("mahalanobis") if "mahalanobis" in needed else None
        dyn = p.score_models.get("dynamics") if "dynamics" in needed else None
        m_maha = min(maha.candidates, p.k) if isinstance(maha, MahalanobisScore) else 0
        if isinstance(dyn, DynamicsScore):
            m_dyn, widest = dyn.scale_candidates(p.k), dyn.widest
            dyn_args = dyn.kernel_args()
            planes = np.empty((dyn.members + 2, dyn.state_dim, 1))
        else:
            m_dyn, widest = 0, 0
            dyn_args = (np.zeros(1), np.zeros(4, dtype=np.int64), np.zeros((1, 1)))
            planes = np.empty((1, 1, 1))
        # One search serves the distance and every score's candidates, as in `step_scores`.
        m = max(1, m_maha, m_dyn)
        scale = (np.ones((2, w)) if p.scaling is None
                 else np.ascontiguousarray(np.stack([p.scaling.mean, p.scaling.std])))
        shift = p.score_models.get("displacement") if "displacement" in needed else None
        if isinstance(shift, DisplacementScore):
            shift_args = (shift.moves, shift.scale, shift.tolerance, shift.lattice)
            shift_dims = (True, shift.state_dim, shift.action_width)
        else:
            shift_args = (np.zeros((1, 1)), np.ones(2), np.zeros(2), np.zeros((2, 1)))
            shift_dims = (False, 0, 0)
        #: Where each base score lands in `out`.
        slots = {"centroid": OUT_CENTROID, "mahalanobis": OUT_MAHALANOBIS,
                 "dynamics": OUT_DYNAMICS, "displacement": OUT_DISPLACEMENT}
        #: The kernel's flags (`rlguard.monitor.kernels.step_row`).
        self.flags = np.array([m, p.scaling is not None, m_maha, dyn is not None, m_dyn,
                               *shift_dims, *(slots[s] for s in needed)], dtype=np.int64)
        self.idx = np.empty(m, dtype=np.int64)
        self.out = np.empty(OUT_D2 + m)
        self.args = (
            scale, p.search.ct,
            maha.means if isinstance(maha, MahalanobisScore) else np.zeros((1, 1)),
            maha.whiten if isinstance(maha, MahalanobisScore) else np.zeros((1, 1, 1)),
            *dyn_args, *shift_args, *reference_table(tuple(p.references[s] for s in needed)),
            self.flags, np.empty(p.k + w + 2 * widest), planes, self.idx, self.out,
        )
        self.radii: list[float] = p.radii.tolist()
        #: Where the detector's own score lands in `out` (a pooled score: its p-value).
        self.slot = OUT_P if len(needed) > 1 else slots[needed[0]]

    @classmethod
    def of(cls, partition: Partition, score: str) -> _RowKernel | None:
        """The kernel for `score`, or None when a model or reference is missing (the array
        path then raises the usual error)."""
        needed = base_scores_of(score)
        fitted = all(s in partition.score_models and s in partition.references for s in needed)
        return cls(partition, needed) if fitted else None

    def run(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """`x`: a C-contiguous float64 row (`Detector.step_one` makes it one)."""
        step_row(x, *self.args)
        return self.out


class Detector:
    """Scores feature rows (in the partition's layout) with one calibrated detector."""

    def __init__(self, partition: Partition, name: str | None = None) -> None:
        self.partition = partition
        self.width = partition.layout.width
        chosen = name or partition.deployed
        if chosen is None:
            msg = (f"partition {partition.partition_id} deploys no detector; name one "
                   f"(it has: {', '.join(partition.detector_names) or 'none'})")
            raise PartitionError(msg)
        self.spec = DetectorSpec.parse(chosen)
        self.name = self.spec.name
        self.threshold = partition.threshold_of(self.name)
        self._rule_kind = self.spec.make_rule()
        self._row = _RowKernel.of(partition, self.spec.score)

    # -- per-row values -------------------------------------------------------------------

    def check(self, X: ArrayLike, ndim: int) -> NDArray[np.float64]:
        """Rows as a float array of the right shape, or a `DetectorInputError` saying why."""
        try:
            arr = np.asarray(X, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            msg = f"transition is not numeric ({exc})"
            raise DetectorInputError(msg) from exc
        if arr.ndim != ndim or arr.shape[-1] != self.width:
            what = "one row" if ndim == 1 else "a (N, width) batch"
            msg = f"expected {what} of width {self.width}, got shape {arr.shape}"
            raise DetectorInputError(msg)
        if not np.isfinite(arr).all():
            bad = np.argwhere(~np.isfinite(np.atleast_2d(arr)))[0].tolist()
            msg = f"transition contains NaN or inf (row {bad[0]}, column {bad[1]})"
            raise DetectorInputError(msg)
        return arr

    def step_scores(self, X: NDArray[np.float64]) -> StepScores:
        """Distance, radius, score and p-value of checked rows (no rule, no state)."""
        return step_scores(self.partition, X, (self.spec.score,))[self.spec.score]

    def step_one(self, x: ArrayLike) -> tuple[float, int, float, float, float]:
        """(distance, nearest, radius, score, p-value) of one row: `step_scores`'s values for
        it, bit for bit, from one compiled call and plain floats.

        A float64 row of the right width goes to the kernel unchecked: a NaN or inf in it
        makes the distance non-finite, and the row is then checked and reported as any."""
        row = self._row
        if (row is None or type(x) is not np.ndarray or x.dtype != np.float64
                or x.shape != (self.width,)):
            return self._step_one_array(self.check(x, 1))
        if not x.flags.c_contiguous:  # the compiled calls take one layout only
            x = np.ascontiguousarray(x)
        # Plain floats from here on (numpy scalars are slower at everything).
        out = row.run(x).tolist()
        p_value = out[OUT_P]
        if not math.isfinite(p_value):  # a score or the distance is not finite
            return self._step_one_array(self.check(x, 1))
        value = _neg_log(p_value) if row.slot == OUT_P else out[row.slot]
        j = int(row.idx[0])
        return out[OUT_CENTROID], j, row.radii[j], value, p_value

    def _step_one_array(self, x: NDArray[np.float64]) -> tuple[float, int, float, float, float]:
        steps = self.step_scores(x[None, :])  # raises on overflow, as for any batch
        return (float(steps.distance[0]), int(steps.nearest[0]), float(steps.radius[0]),
                float(steps.score[0]), float(steps.p_value[0]))

    def warm_up(self) -> None:
        """Load the compiled kernels now (~0.4 s from numba's cache, seconds on a first run
        on this machine), not at the first transition: a row at a centroid, alone and as a
        batch of two. (A detector without its models raises at its first row instead.)"""
        if self._row is None:
            return
        c = self.partition.centroids[:2]
        X = c if self.partition.scaling is None else self.partition.scaling.std * c + \
            self.partition.scaling.mean
        self.step_one(np.ascontiguousarray(X[0]))
        if len(X) == 2:
            self.step_scores(X)

    # -- batch and stream -------------------------------------------------------------------

    def score_episodes(self, X: ArrayLike, episodes: ArrayLike) -> BatchVerdict:
        """Verdicts for a recorded stream, the rule reset at each new episode."""
        return self.judge(self.step_scores(self.check(X, 2)), episodes)

    def judge(self, steps: StepScores, episodes: ArrayLike) -> BatchVerdict:
        """The rule over per-step values already computed for this detector's score."""
        ep = np.asarray(episodes)
        if ep.shape != steps.distance.shape:
            msg = f"{steps.distance.size} rows but {ep.size} episode indices"
            raise DetectorInputError(msg)
        rule = self.spec.make_rule()
        stat = rule.run(steps.rule_input(rule), episodes)
        return BatchVerdict(steps, stat, self.threshold, stat > self.threshold)

    def describe(self) -> dict[str, Any]:
        return {"detector": self.name, "threshold": self.threshold,
                "partition_id": self.partition.partition_id}

    def stream(self) -> DetectorStream:
        """The online form: one per run, `reset()` at every episode start."""
        return DetectorStream(self)

    def rule_inputs(self, steps: StepScores) -> NDArray[np.float64]:
        """What the rule reads for each row (evidence, or d - beta_j for the paper's rule)."""
        return steps.rule_input(self._rule_kind)


class DetectorStream:
    """One run's detector state: the rule's statistic within the current episode."""

    def __init__(self, detector: Detector) -> None:
        self.detector = detector
        self.rule = detector.spec.make_rule()
        #: The episode the statistic belongs to (None before the first).
        self.episode: int | None = None

    def reset(self, episode: int | None = None) -> None:
        self.rule.reset()
        self.episode = episode

    def enter(self, episode: int) -> None:
        """Reset when `episode` is not the current one (a stream whose start was not seen)."""
        if episode != self.episode:
            self.reset(episode)

    def snapshot(self) -> dict[str, Any]:
        """The stream's state (rule, episode, the rule's numbers): `restore` resumes from it
        bit for bit, in another process too (a monitor taking the run over)."""
        return {"rule": self.rule.label, "episode": self.episode, "state": self.rule.state()}

    def restore(self, snapshot: dict[str, Any]) -> None:
        """Continue from another stream's `snapshot()` of the same rule."""
        if not isinstance(snapshot, dict) or set(snapshot) != {"rule", "episode", "state"}:
            msg = "a detector stream snapshot has rule, episode and state"
            raise DetectorInputError(msg)
        if snapshot["rule"] != self.rule.label:
            msg = (f"a snapshot of rule {snapshot['rule']!r} cannot resume a stream of "
                   f"{self.rule.label!r}")
            raise DetectorInputError(msg)
        episode = snapshot["episode"]
        if episode is not None and (isinstance(episode, bool) or not isinstance(episode, int)
                                    or episode < 0):
            msg = f"a snapshot's episode must be an int >= 0 or None, got {episode!r}"
            raise DetectorInputError(msg)
        state = snapshot["state"]
        if not isinstance(state, dict):
            raise DetectorInputError("a snapshot's state must be a map")
        self.rule.restore(state)
        self.episode = episode

    def update(self, value: float) -> float:
        """The rule's statistic after one more row (its `Detector.rule_inputs` value)."""
        return self.rule.update(value)

    def score_one(self, x: ArrayLike) -> Verdict:
        d = self.detector
        dist, nearest, radius, score, p_value = d.step_one(x)
        if self.rule.reads_evidence:
            value = score if d.spec.score in POOLS else _neg_log(p_value)
        else:
            value = dist - radius
        stat = self.rule.update(value)
        return Verdict(dist, nearest, radius, dist > radius, score, p_value, stat, d.threshold,
                       stat > d.threshold)
