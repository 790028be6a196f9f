"""Reconstruct attacked observations so the agent can keep going (docs/recovery.md).

While the monitor flags the stream, the agent acts on a secure state estimate instead of the
observation: the partition's forward-model ensemble predicts the next state from the last
estimate and the action taken, and the prediction is fused with the observation under the
perturbation budget (the threat model: the true state is the observation less one of a finite
set of perturbation vectors, or anywhere in an L-inf box of a given radius around it):

1. hypotheses: the true state is the observation itself, or the observation less one vector
   of the set (each a point), or anywhere in the box (uniform);
2. each is weighed by its likelihood under the prediction, a normal of the model's clean
   residual spread widened by the members' disagreement and by the last estimate's own
   uncertainty: a point hypothesis by a heavy-tailed (Student t) density there, the box by the
   normal's mass
   inside it over its volume (so a precise model that lands on a candidate undoes the attack
   exactly, and one that lands on none keeps to the box);
3. the estimate is the posterior mean: the candidates, and for the box the prediction
   projected onto it (the nearest point of the set the true state must lie in). Its spread is
   carried to the next prediction, so an open-loop chain knows it is uncertain.

The first flagged step after an unflagged one also re-judges the state before it (it was
acted on as observed, and an attack that shifts two states alike may have gone unflagged): each
of its candidates is propagated and the most consistent pair wins.

Where the ensemble's members disagree past `max_spread` (the estimate has left what the model
saw fitted, so its prediction is a guess), the step is not safe: the caller halts as it would
without recovery. Pure numpy, deterministic: the same stream gives the same estimates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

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

#: The members' disagreement (standard deviation, in clean residual units, largest dimension)
#: past which the prediction is not trusted and the agent halts.
DEFAULT_MAX_SPREAD = 25.0

Source = Literal["observed", "candidate", "projected"]
#: Prior probability that an unflagged previous observation was perturbed after all (shared by
#: its candidates) when the first flagged step judges it again.
REJUDGE_PRIOR = 0.1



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
    #: The members' disagreement at the prediction (std, residual units, largest dimension).
    spread: float
    #: The estimate's distance from the prediction (RMS, in units of the prediction's spread;
    #: 0 if observed).
    distance: float
    #: Steps since the estimate was last anchored (observed, or a candidate most likely).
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
        self._was_observed = True
        self._open_loop = 0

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
        self._was_observed = True
        self._open_loop = 0

    def step(self, action: ArrayLike, observation: ArrayLike, flagged: bool) -> RecoveryStep:
        """The estimate of the state after `action`, observed as `observation`: the
        observation itself unless `flagged` (the monitor's verdict on this transition)."""
        if self._estimate is None or self._observed_prev is None:
            raise RecoveryError("reset() must come before the first step")
        obs = self._state(observation)
        a = self._action(action)
        if not flagged:
            self._estimate, self._observed_prev = obs, obs
            self._variance = np.zeros_like(obs)
            self._was_observed, self._open_loop = True, 0
            return RecoveryStep(obs.copy(), "observed", 0.0, 0.0, 0, True)
        # The previous state is judged again if it was taken as observed (see the module doc).
        if self._was_observed:
            starts = self.budget.candidates(self._observed_prev)
            start_var = np.zeros_like(starts)
        else:
            starts, start_var = self._estimate[None, :], self._variance[None, :]
        pred, spread = self._predict(starts, a)
        # The prediction's spread in raw units: the model's clean residual widened by the
        # members' disagreement, plus what the start itself was uncertain by.
        scale = np.sqrt(self._unit * self._unit * (1.0 + spread) + start_var)  # (s, n)
        cands = self.budget.candidates(obs)  # (c, n)
        z = (cands[None, :, :] - pred[:, None, :]) / scale[:, None, :]  # (s, c, n)
        log_c = _log_student(z).sum(axis=2)
        lo = (obs - self.budget.radius - pred) / scale  # (s, n): the box in the same units
        hi = (obs + self.budget.radius - pred) / scale
        log_box = _log_uniform_box(lo, hi)  # (s,)
        log_w = np.concatenate([log_c, log_box[:, None]], axis=1)  # (s, c + 1)
        if len(starts) > 1:  # unflagged, the previous observation is likelier as it came
            log_w[0] += math.log(1.0 - REJUDGE_PRIOR)
            log_w[1:] += math.log(REJUDGE_PRIOR / (len(starts) - 1))
        w = np.exp(log_w - log_w.max())
        w /= w.sum()
        box_mean = self.budget.project(pred, obs)  # (s, n): the prediction, within budget
        box_var = np.minimum(scale * scale, (2.0 * self.budget.radius) ** 2 / 12.0)
        points = np.concatenate([np.broadcast_to(cands, (len(starts), *cands.shape)),
                                 box_mean[:, None, :]], axis=1)  # (s, c + 1, n)
        flat_w, flat_p = w.reshape(-1), points.reshape(-1, obs.size)
        best = int(np.argmax(flat_w))
        estimate = flat_p[best].copy()
        own_var = np.concatenate([np.zeros((len(starts), len(cands), obs.size)),
                                  box_var[:, None, :]], axis=1).reshape(-1, obs.size)
        self._variance = flat_w @ (own_var + (flat_p - estimate) ** 2)
        i, k = np.unravel_index(best, w.shape)
        if k < len(cands):
            source: Source = "candidate"
            self._open_loop = 0
        else:
            source = "projected"
            self._open_loop += 1
        distance = float(np.sqrt((((estimate - pred[i]) / scale[i]) ** 2).mean()))
        spread_i = float(np.sqrt(spread[i].max()))
        self._estimate = estimate
        self._observed_prev = obs
        self._was_observed = False
        return RecoveryStep(estimate.copy(), source, spread_i, distance, self._open_loop,
                            spread_i <= self.max_spread)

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



_SQRT2 = math.sqrt(2.0)
#: Degrees of freedom of the point hypotheses' likelihood: a forward model's residuals are
#: heavy-tailed (contacts, walls, regions seldom fitted), so a candidate a few spreads away
#: is still far likelier than the box when the box is wide.
STUDENT_DOF = 2.0
_STUDENT_CONST = (math.lgamma((STUDENT_DOF + 1) / 2) - math.lgamma(STUDENT_DOF / 2)
                  - 0.5 * math.log(STUDENT_DOF * math.pi))


def _log_student(z: NDArray[np.float64]) -> NDArray[np.float64]:
    """Log-density of Student's t (`STUDENT_DOF`) at each standardised value."""
    return _STUDENT_CONST - 0.5 * (STUDENT_DOF + 1) * np.log1p(z * z / STUDENT_DOF)
_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def _log_uniform_box(lo: NDArray[np.float64], hi: NDArray[np.float64]) -> NDArray[np.float64]:
    """Log-likelihood, per start (rows), that the true state lies uniformly in the box whose
    dimensions span [lo, hi] in units of the prediction's spread: per dimension the mass of
    the prediction's normal inside it over the box's length; a box of no width (no budget in
    that dimension) is the normal's density at its point."""
    out = np.zeros(lo.shape[0])
    for row in range(lo.shape[0]):
        total = 0.0
        for a, b in zip(lo[row].tolist(), hi[row].tolist(), strict=True):
            if b - a <= 1e-12:
                total += -0.5 * a * a - _LOG_SQRT_2PI
                continue
            mass = 0.5 * (math.erf(b / _SQRT2) - math.erf(a / _SQRT2))
            if mass <= 1e-300:  # the prediction is far outside: the nearest edge's density
                edge = a if a > 0 else b
                total += -0.5 * edge * edge - _LOG_SQRT_2PI - math.log(b - a)
            else:
                total += math.log(mass) - math.log(b - a)
        out[row] = total
    return out
