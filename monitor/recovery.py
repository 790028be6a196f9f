"""Reconstruct attacked observations so the agent can keep going (docs/recovery.md).

While the monitor flags the stream, the agent acts on a secure state estimate instead of the
observation: the partition's forward-model ensemble predicts the next state from each kept
hypothesis and the action taken, and the prediction is fused with the observation under the
perturbation budget (the threat model: the true state is the observation less one of a finite
set of perturbation vectors, or anywhere in an L-inf box of a given radius around it):

1. what the observation is: as it came, less one vector of the set (each a point), or within
   the box, each dimension on one of its two faces (an L-inf attacker's optimum of a locally
   linear objective is a vertex), left as observed, or anywhere inside (the prediction clipped
   to the box), the likeliest per dimension;
2. each is weighed by its prior and its likelihood under the prediction, a Student t of the
   model's clean residual spread widened by the members' disagreement and by the start's own
   uncertainty, in raw units (a wide prediction is not preferred for being wide);
3. a bank of the BANK_SIZE likeliest stories is kept from step to step, their weights
   accumulating, so an offset the dynamics reveal only over several steps wins when they have;
   the agent acts on the likeliest.

The first flagged step after an unflagged one also re-judges the state before it (it was
acted on as observed, and an attack that shifts two states alike may have gone unflagged): as
it came, less each vector, or offset to each point of the box's vertex lattice. After a flag the
reconstruction keeps tracking on unflagged steps until the observation as it came is the
likeliest story again (a detector's verdicts come and go under a persistent attack); on a
clean episode that is the first unflagged step after a false alarm.

Where the ensemble's members disagree past `max_spread` budget radii (the estimate has left
what the model saw fitted, so its prediction cannot tell the state from the observation), a
flagged step is not safe: the caller halts as it would without recovery; an untrusted
prediction is no evidence while a trusted one exists. Pure numpy, deterministic: the same
stream gives the same estimates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import log_ndtr  # scipy comes with scikit-learn, a dependency

from rlguard.monitor.errors import MonitorError
from rlguard.monitor.partition import Partition
from rlguard.monitor.scores import DynamicsScore

__all__ = [
    "DEFAULT_MAX_SPREAD",
    "PerturbationBudget",
    "Reconstructor",
    "RecoveryError",
    "RecoveryStep",
]

#: The members' disagreement (standard deviation in units of the budget's radius, largest
#: dimension) past which the prediction is not trusted and the agent halts: more than the
#: attacker may move a state by, and the prediction cannot undo the move.
DEFAULT_MAX_SPREAD = 1.0
#: The vertex lattice (3^n starts) up to this many state dimensions, the faces beyond.
LATTICE_MAX_DIM = 8

Source = Literal["observed", "candidate", "projected"]
#: Prior probability that an unflagged previous observation was perturbed after all (shared by
#: its candidates) when the first flagged step judges it again.
REJUDGE_PRIOR = 0.1
#: Prior of each face of the box per dimension (the rest: inside it), see `_box`.
FACE_PRIOR = 0.25
#: Prior of a dimension left as observed inside the box (the rest of the box: anywhere).
ZERO_PRIOR = 0.25
#: Hypotheses the reconstruction keeps from step to step while it tracks an attack.
BANK_SIZE = 16


class RecoveryError(MonitorError):
    """A reconstruction that cannot be set up: no forward model, a budget of the wrong shape."""


@dataclass(frozen=True)
class PerturbationBudget:
    """What an attacker may add to an observation: one of `vectors` (m, n), or any delta with
    |delta_d| <= `radius`_d. `low` / `high` bound the true state (the observation space)."""

    vectors: NDArray[np.float64]
    radius: NDArray[np.float64]
    low: NDArray[np.float64] | None = None
    high: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        vectors = np.asarray(self.vectors, dtype=np.float64)
        radius = np.asarray(self.radius, dtype=np.float64).ravel()
        n = radius.size
        vectors = vectors.reshape(-1, n) if vectors.size else np.zeros((0, n))
        if n == 0 or not (np.isfinite(vectors).all() and np.isfinite(radius).all()):
            raise RecoveryError("a perturbation budget needs finite vectors and radii")
        if (radius < 0).any():
            raise RecoveryError("a perturbation budget's radii must be >= 0")
        object.__setattr__(self, "vectors", vectors)
        object.__setattr__(self, "radius", radius)
        for name in ("low", "high"):
            bound = getattr(self, name)
            if bound is not None:
                bound = np.asarray(bound, dtype=np.float64).ravel()
                if bound.shape != (n,):
                    msg = f"budget bound {name} has shape {bound.shape}, expected ({n},)"
                    raise RecoveryError(msg)
                object.__setattr__(self, name, np.where(np.isfinite(bound), bound,
                                                        -np.inf if name == "low" else np.inf))

    @property
    def state_dim(self) -> int:
        return int(self.radius.size)

    def candidates(self, observation: NDArray[np.float64]) -> NDArray[np.float64]:
        """(m + 1, n): the observation itself, then the observation less each vector."""
        return self._bounded(np.vstack([observation[None, :], observation[None, :]
                                        - self.vectors]))

    def project(self, point: NDArray[np.float64],
                observation: NDArray[np.float64]) -> NDArray[np.float64]:
        """The point of the budget's box around `observation` nearest `point`."""
        return self._bounded(np.clip(point, observation - self.radius,
                                     observation + self.radius))

    def _bounded(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        if self.low is None and self.high is None:
            return x
        return np.clip(x, self.low, self.high)


@dataclass(frozen=True)
class RecoveryStep:
    """One step's estimate: what the agent acts on, and how it was reached."""

    estimate: NDArray[np.float64]
    source: Source
    #: The members' disagreement at the prediction (std in budget radii, largest dimension).
    spread: float
    #: The estimate's distance from the prediction (RMS, in units of the prediction's spread;
    #: 0 if observed).
    distance: float
    #: Steps since the estimate was last anchored (observed, a candidate, or a point of the box
    #: in every dimension).
    open_loop: int
    #: False: the prediction is not trusted (spread past the bound); the caller halts.
    safe: bool


class Reconstructor:
    """The secure state estimate of one episode (one lane): `reset` at its start, then
    `step(action, observation, flagged)` for every transition, in order."""

    def __init__(self, model: DynamicsScore, budget: PerturbationBudget, *,
                 max_spread: float = DEFAULT_MAX_SPREAD) -> None:
        if budget.state_dim != model.state_dim:
            msg = (f"the budget is for {budget.state_dim} state components, the forward model "
                   f"predicts {model.state_dim}")
            raise RecoveryError(msg)
        if not (max_spread > 0 and math.isfinite(max_spread)):
            raise RecoveryError("max_spread must be > 0 and finite")
        self.model = model
        self.budget = budget
        self.max_spread = float(max_spread)
        #: Raw state units of one residual unit, per dimension.
        self._unit = model.out_std * model.residual_std
        self._action_dim = model.n_inputs - model.state_dim
        self._estimate: NDArray[np.float64] | None = None
        self._observed_prev: NDArray[np.float64] | None = None
        #: The estimate's own uncertainty per dimension (raw units squared).
        self._variance = np.zeros(model.state_dim)
        self._tracking = False
        self._open_loop = 0
        self._clear_bank()
        r = budget.radius
        extent = (np.abs(budget.vectors).max(axis=0) if len(budget.vectors)
                  else np.zeros_like(r))
        #: What a member disagreement is measured against, per dimension: the radius the
        #: attacker may move it by (else the set's extent, else the model's own residual).
        self._reference = np.where(r > 0, r, np.where(extent > 0, extent, self._unit))
        #: The box's vertices and face centres (each dimension -r, 0 or +r; the origin, the
        #: observation as it came, is left out): where an L-inf attacker puts its offsets.
        # 3^n points: above LATTICE_MAX_DIM dimensions (a user's own env) the 2n face centres.
        if r.size <= LATTICE_MAX_DIM:
            axes = [np.unique([-x, 0.0, x]) for x in r.tolist()]
            grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, r.size)
        else:
            grid = np.vstack([np.diag(r), -np.diag(r)])
        self._lattice = grid[np.abs(grid).sum(axis=1) > 0]

    @classmethod
    def from_partition(cls, partition: Partition, budget: PerturbationBudget, *,
                       max_spread: float = DEFAULT_MAX_SPREAD) -> Reconstructor:
        """The reconstruction with the partition's forward model (its `dynamics` score)."""
        model = partition.score_models.get("dynamics")
        if not isinstance(model, DynamicsScore):
            msg = (f"partition {partition.partition_id} has no forward model (dynamics score):"
                   " refit it with rlguard fit to recover")
            raise RecoveryError(msg)
        return cls(model, budget, max_spread=max_spread)

    def fresh(self) -> Reconstructor:
        """Another episode's reconstruction with the same model and budget (a lane's own)."""
        return Reconstructor(self.model, self.budget, max_spread=self.max_spread)

    @property
    def estimate(self) -> NDArray[np.float64] | None:
        """The current estimate (after the last `reset` or `step`)."""
        return None if self._estimate is None else self._estimate.copy()

    def reset(self, observation: ArrayLike) -> None:
        """A new episode from its first observation (acted on as observed)."""
        obs = self._state(observation)
        self._estimate = obs
        self._observed_prev = obs
        self._variance = np.zeros_like(obs)
        self._tracking = False
        self._open_loop = 0
        self._clear_bank()

    def _clear_bank(self) -> None:
        """No hypotheses kept (the agent follows the observations)."""
        n = self.model.state_dim
        self._bank = np.zeros((0, n))
        self._bank_var = np.zeros((0, n))
        self._bank_logw = np.zeros(0)
        self._bank_open = np.zeros(0, dtype=np.int64)

    def step(self, action: ArrayLike, observation: ArrayLike, flagged: bool) -> RecoveryStep:
        """The estimate of the state after `action`, observed as `observation`: the
        observation itself unless `flagged` (the monitor's verdict on this transition) or
        the reconstruction is still tracking an attack it found (see the module doc)."""
        if self._estimate is None or self._observed_prev is None:
            raise RecoveryError("reset() must come before the first step")
        obs = self._state(observation)
        a = self._action(action)
        if not flagged and not self._tracking:
            return self._follow(obs)
        if not self._tracking:
            # The previous state is judged again (it was taken as observed): exactly as it
            # came, less a vector of the set, or offset to the box's vertex lattice.
            cands_prev = self.budget.candidates(self._observed_prev)
            lattice = self.budget._bounded(self._observed_prev[None, :] - self._lattice)
            starts = np.vstack([cands_prev, lattice])
            start_var = np.zeros_like(starts)
            m, v = len(cands_prev) - 1, len(lattice)
            log_start = np.array([math.log(1.0 - REJUDGE_PRIOR)]
                                 + [math.log(REJUDGE_PRIOR / 2 / max(m, 1))] * m
                                 + [math.log(REJUDGE_PRIOR / 2 / max(v, 1))] * v)
            start_open = np.zeros(len(starts), dtype=np.int64)
        else:
            starts, start_var = self._bank, self._bank_var
            log_start, start_open = self._bank_logw, self._bank_open
        pred, spread = self._predict(starts, a)
        # The members' disagreement against what the attacker may hide (the budget): past
        # max_spread the prediction cannot tell the state from the observation.
        spread_b = (np.sqrt(spread) * self._unit / self._reference).max(axis=1)  # (s,)
        safe = spread_b <= self.max_spread
        # The prediction's spread in raw units: the model's clean residual widened by the
        # members' disagreement, plus what the start itself was uncertain by.
        scale = np.sqrt(self._unit * self._unit * (1.0 + spread) + start_var)  # (s, n)
        cands = self.budget.candidates(obs)  # (c, n)
        # Densities in raw units (the Jacobian of each start's own scale counted), so a start
        # whose prediction is wide is not preferred for being wide.
        z = (cands[None, :, :] - pred[:, None, :]) / scale[:, None, :]  # (s, c, n)
        log_c = (_log_student(z) - np.log(scale)[:, None, :]).sum(axis=2)  # (s, c)
        box_mean, box_var, log_box, on_faces = self._box(pred, scale, obs)
        log_w = np.concatenate([log_c, log_box[:, None]], axis=1)  # (s, c + 1)
        log_w += log_start[:, None] + self._measurement_prior(len(cands), flagged)[None, :]
        if safe.any():  # an untrusted prediction is no evidence while a trusted one exists
            log_w[~safe] = -np.inf
        s, c1 = log_w.shape
        n = obs.size
        points = np.concatenate([np.broadcast_to(cands, (s, *cands.shape)),
                                 box_mean[:, None, :]], axis=1).reshape(-1, n)
        own_var = np.concatenate([np.zeros((s, len(cands), n)), box_var[:, None, :]],
                                 axis=1).reshape(-1, n)
        kind = np.broadcast_to(np.arange(c1), (s, c1)).reshape(-1)  # c: the box
        parent = np.repeat(np.arange(s), c1)
        anchored = np.concatenate([np.ones((s, len(cands)), dtype=bool), on_faces[:, None]],
                                  axis=1).reshape(-1)
        flat_w = log_w.reshape(-1)
        # The bank: every child story of every kept one, the same state's merged (a candidate
        # is one point whichever start led there), the likeliest BANK_SIZE kept. One step's
        # MAP would forget an explanation the next steps' evidence favours (an offset the
        # dynamics reveal slowly).
        order = np.argsort(-flat_w, kind="stable")
        order = order[np.isfinite(flat_w[order])]
        _, first, inverse = np.unique(np.round(points[order], 12), axis=0,
                                      return_index=True, return_inverse=True)
        merged = np.full(len(first), -np.inf)
        np.logaddexp.at(merged, inverse.ravel(), flat_w[order])
        rank = np.argsort(first, kind="stable")[:BANK_SIZE]  # by each state's best story
        idx = order[first[rank]]
        logw = merged[rank]
        best = int(np.argmax(logw))
        j = int(idx[best])
        i, k = int(parent[j]), int(kind[j])
        estimate = points[j].copy()
        spread_i = float(spread_b[i])
        if not flagged and (k == 0 or not safe[i]):
            # The observation explains itself (or the model cannot say otherwise): back to it.
            return self._follow(obs)
        opens = np.where(anchored[idx], 0, start_open[parent[idx]] + 1)
        self._bank, self._bank_var = points[idx].copy(), own_var[idx].copy()
        self._bank_logw, self._bank_open = logw - logw.max(), opens
        source: Source = "candidate" if k < len(cands) else "projected"
        self._open_loop = int(opens[best])
        distance = float(np.sqrt((((estimate - pred[i]) / scale[i]) ** 2).mean()))
        self._estimate = estimate
        self._variance = own_var[j].copy()
        self._observed_prev = obs
        self._tracking = True
        return RecoveryStep(estimate.copy(), source, spread_i, distance, self._open_loop,
                            bool(safe[i]))

    def _measurement_prior(self, c: int, flagged: bool) -> NDArray[np.float64]:
        """Log-priors of what this observation is: as it came, less each of the set's c - 1
        vectors (sharing one part), within the box (one part). Unflagged (the monitor content
        while the reconstruction tracks) the observation as it came is likelier still."""
        m = c - 1
        parts = np.array([1.0] + [1.0 / max(m, 1)] * m + [1.0]) / 3.0
        if not flagged:
            parts = np.concatenate([[1.0 - REJUDGE_PRIOR], REJUDGE_PRIOR * parts[1:]
                                    / parts[1:].sum()])
        return np.log(parts)

    def _follow(self, obs: NDArray[np.float64]) -> RecoveryStep:
        """Act on the observation as it came."""
        self._estimate, self._observed_prev = obs, obs
        self._variance = np.zeros_like(obs)
        self._tracking, self._open_loop = False, 0
        self._clear_bank()
        return RecoveryStep(obs.copy(), "observed", 0.0, 0.0, 0, True)

    def _box(self, pred: NDArray[np.float64], scale: NDArray[np.float64],
             obs: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                                NDArray[np.float64], NDArray[np.bool_]]:
        """The continuous budget's hypothesis per start: the true state lies within the
        box of radius r around the observation, each dimension on one of its two faces (an
        L-inf attacker's optimum of a locally linear objective is a vertex: FGSM, most PGD
        iterates), left as observed (a dimension the attacker did not move), or anywhere
        inside. Per dimension the likeliest: a point the prediction lands near is taken
        exactly (no open-loop drift), else the prediction clipped to the box. Returns the
        estimate (s, n), its variance (s, n), the hypothesis' log-likelihood (s,) in raw units,
        and whether every dimension was taken on a point (anchored, s)."""
        r = self.budget.radius
        points = np.stack([self.budget._bounded(obs - r), self.budget._bounded(obs + r),
                           obs])  # (3, n)
        zp = (points[None, :, :] - pred[:, None, :]) / scale[:, None, :]  # (s, 3, n)
        priors = np.log([FACE_PRIOR, FACE_PRIOR, ZERO_PRIOR])
        log_pt = _log_student(zp) - np.log(scale)[:, None, :] + priors[None, :, None]
        inside = self.budget.project(pred, obs)  # (s, n)
        log_in = (_log_box_mass(obs - r, obs + r, pred, scale)
                  + math.log(1.0 - 2 * FACE_PRIOR - ZERO_PRIOR))
        flat = r <= 0  # no budget in that dimension: the observation's point alone
        if flat.any():
            log_pt[:, 2, flat] -= math.log(ZERO_PRIOR)
            log_pt[:, :2, flat] = -np.inf
            log_in[:, flat] = -np.inf
        comp = np.concatenate([log_pt, log_in[:, None, :]], axis=1)  # (s, 4, n)
        top = comp.max(axis=1)
        log_box = (top + np.log(np.exp(comp - top[:, None, :]).sum(axis=1))).sum(axis=1)
        choice = comp.argmax(axis=1)  # (s, n)
        means = np.concatenate([np.broadcast_to(points, (len(pred), 3, obs.size)),
                                inside[:, None, :]], axis=1)  # (s, 4, n)
        est = np.take_along_axis(means, choice[:, None, :], axis=1)[:, 0, :]
        post = np.exp(comp - top[:, None, :])
        post /= post.sum(axis=1, keepdims=True)
        comp_var = np.zeros_like(means)
        comp_var[:, 3, :] = np.minimum(scale * scale, (2.0 * r) ** 2 / 12.0)
        var = (post * (comp_var + (means - est[:, None, :]) ** 2)).sum(axis=1)
        return est, var, log_box, (choice < 3).all(axis=1)

    def _predict(self, states: NDArray[np.float64], a: NDArray[np.float64]
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Each state's predicted next state (s, n) and the members' variance in squared
        residual units (s, n)."""
        m = self.model
        inputs = np.hstack([states, np.broadcast_to(a, (len(states), a.size))])
        members = m.predict_members(inputs)  # (s, M, n), scaled s' - s
        mean = members.mean(axis=1)
        pred = states + mean * m.out_std + m.out_mean
        if m.members == 1:
            return pred, np.zeros_like(pred)
        var = members.var(axis=1, ddof=1) / (m.residual_std * m.residual_std)
        return pred, var

    def _state(self, observation: ArrayLike) -> NDArray[np.float64]:
        obs = np.asarray(observation, dtype=np.float64).ravel()
        if obs.shape != (self.budget.state_dim,) or not np.isfinite(obs).all():
            msg = (f"an observation must be {self.budget.state_dim} finite numbers, got "
                   f"shape {obs.shape}")
            raise RecoveryError(msg)
        return obs

    def _action(self, action: ArrayLike) -> NDArray[np.float64]:
        a = np.asarray(action, dtype=np.float64).ravel()
        if a.size != self._action_dim or not np.isfinite(a).all():
            msg = f"an action must be {self._action_dim} finite numbers, got {a.size}"
            raise RecoveryError(msg)
        return a



#: Degrees of freedom of the point hypotheses' likelihood: a forward model's residuals are
#: heavy-tailed (contacts, walls, regions seldom fitted), so a candidate a few spreads away
#: is still far likelier than the box when the box is wide.
STUDENT_DOF = 16.0


def _log_student(z: NDArray[np.float64]) -> NDArray[np.float64]:
    """Log-density of Student's t (`STUDENT_DOF`) at each standardised value."""
    dof = STUDENT_DOF
    const = (math.lgamma((dof + 1) / 2) - math.lgamma(dof / 2)
             - 0.5 * math.log(dof * math.pi))
    return const - 0.5 * (dof + 1) * np.log1p(z * z / dof)



def _log_box_mass(lo: NDArray[np.float64], hi: NDArray[np.float64], pred: NDArray[np.float64],
                  scale: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per start (rows) and dimension: log of the prediction's normal mass inside [lo, hi]
    over the interval's length (the density of "uniform inside", raw units). Vectorised (the
    re-judged step weighs every point of the vertex lattice: 3^n starts) and accurate far in
    the tails: an interval above the prediction is mirrored below it, where log_ndtr is."""
    a = (lo[None, :] - pred) / scale
    b = (hi[None, :] - pred) / scale
    above = a > 0
    a, b = np.where(above, -b, a), np.where(above, -a, b)
    upper, lower = log_ndtr(b), log_ndtr(a)
    with np.errstate(divide="ignore"):
        mass = upper + np.log1p(-np.exp(np.minimum(lower - upper, 0.0)))
    # An interval of no width in raw units (a dimension without budget) is handled by the
    # caller; keep the value finite here.
    mass = np.where(np.isfinite(mass), mass, upper - 700.0)
    length = np.maximum(hi - lo, 1e-300)
    return mass - np.log(length)[None, :]
