"""Detector-aware (adaptive) attacks: white-box on the victim, the partition, the detector, its
threshold and the live rule state.

The attacker keeps a `ShadowMonitor`: the monitor's own `monitor.detector.DetectorStream`, fed
exactly the perceived transitions the monitor will score, <s~_{t-1}, a_{t-1}, s~_t, r_t>. Before
sending s~_t it tries candidates on forks of that stream (the same code, a copy of the rule's
state) and keeps only those whose statistic stays <= kappa x threshold, for the transition s~_t
ends (as s') and, with a predicted next true state, for the one it starts (as s).

Budget: ||delta / sigma||_inf <= epsilon, sigma the clean per-dimension state std of the shipped
victim (`domain_stats`, the SA-MDP convention). `stealth=False` is the same attacker without
the detector constraint (the unguarded column of `attack-table --adaptive`).

- `evasive-greedy`: per step, the most damaging candidate (victim loss at the TRUE state,
  max_a Q(s, a) - Q(s, a~)) among the previous delta, single-dimension moves, all sign vectors
  (2-D states), FGSM and a PGD push towards the victim's worst action, each at 1, 1/2, 1/4 of
  the budget, that stays hidden now and at the next transition.
- `evasive-offset`: one persistent offset along one direction, chosen once from the partition's
  own models (damage per unit of extra evidence on the partition's centroids), at the largest
  magnitude that stays hidden (re-chosen each step).
- `evasive-drift`: the same direction, a slow ramp: the magnitude grows by at most epsilon / 10
  a step, at the largest rate that stays hidden.
- `evasive-learned`: a trained adversary over a fixed menu of these moves
  (`rlguard.simulators.attacks.learned`).

Callers feed the attacker the transition it perturbs with `see_transition(action, reward)`
before each `decide` on a step's observation (the gymnasium wrapper and the proxy node do).
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from rlguard.simulators.attacks.base import (
    INDEX_GRADIENT,
    AttackConfigError,
    AttackContext,
    AttackDecision,
    AttackStrategy,
)
from rlguard.simulators.attacks.factory import ADAPTIVE_NAMES

if TYPE_CHECKING:
    from rlguard.monitor.detector import Detector, DetectorStream
    from rlguard.monitor.partition import Partition
    from rlguard.simulators.victims import Victim

#: The attack registry's detector-aware attacks (`factory.ATTACK_NAMES`), one list.
ADAPTIVE_ATTACKS: tuple[str, ...] = ADAPTIVE_NAMES
DEFAULT_KAPPA = 0.9
DEFAULT_EPSILON = 0.1
EPSILON_RANGE = (0.0, 5.0)  # exclusive low, inclusive high, in clean-std units
SCALES = (1.0, 0.5, 0.25)  # fractions of the budget each greedy direction is tried at
DRIFT_STEPS = 10  # the drift reaches the full budget in no fewer steps than this
PGD_STEPS = 5
SHIPPED_PARTITIONS = Path(__file__).resolve().parents[2] / "monitor" / "partitions"


def check_budget(epsilon: float, kappa: float) -> tuple[float, float]:
    """(epsilon, kappa) as floats, or an `AttackConfigError` saying which is out of range."""
    eps, kap = float(epsilon), float(kappa)
    low, high = EPSILON_RANGE
    if not (math.isfinite(eps) and low < eps <= high):
        msg = f"epsilon must be in ({low:g}, {high:g}] clean std, got {epsilon}"
        raise AttackConfigError(msg)
    if not (math.isfinite(kap) and 0.0 < kap <= 1.0):
        msg = f"kappa (keep the statistic <= kappa x threshold) must be in (0, 1], got {kappa}"
        raise AttackConfigError(msg)
    return eps, kap


def load_target(domain: str, partition: Any = None, detector: str | None = None
                ) -> tuple[Partition, Detector]:
    """The partition (a `Partition`, a path, or None: the shipped `<domain>.npz`) and the
    detector the attacker targets (None: the deployed one); checked against the domain."""
    from rlguard.monitor.detector import Detector
    from rlguard.monitor.errors import MonitorError
    from rlguard.monitor.partition import Partition

    try:
        if isinstance(partition, Partition):
            part = partition
        else:
            path = SHIPPED_PARTITIONS / f"{domain}.npz" if partition is None else Path(partition)
            part = Partition.load(path)
    except MonitorError as exc:
        raise AttackConfigError(f"attack partition: {exc}") from exc
    if part.env_id != domain:
        msg = (f"partition {part.partition_id} is for env {part.env_id!r}, the attack is on "
               f"{domain!r}: give a partition of this domain")
        raise AttackConfigError(msg)
    from rlguard.simulators.domains import get_domain

    if part.layout.state_dim != get_domain(domain).state_dim:
        msg = (f"partition {part.partition_id} has state_dim {part.layout.state_dim}, "
               f"{domain} has {get_domain(domain).state_dim}")
        raise AttackConfigError(msg)
    name = detector or part.deployed
    if name is None or name not in part.detector_names:
        msg = (f"partition {part.partition_id} has no detector {name!r} "
               f"(it has: {', '.join(part.detector_names)})")
        raise AttackConfigError(msg)
    try:
        det = Detector(part, name)
        det.warm_up()
    except MonitorError as exc:
        raise AttackConfigError(f"attack detector {name}: {exc}") from exc
    return part, det


def fork(stream: DetectorStream) -> DetectorStream:
    """A copy of a live stream: the same detector, the rule's state copied (probing it leaves
    the original untouched)."""
    out = copy.copy(stream)
    out.rule = copy.deepcopy(stream.rule)
    return out


class ShadowMonitor:
    """The attacker's copy of the monitor's state: one `DetectorStream` fed what is sent."""

    def __init__(self, detector: Detector, kappa: float) -> None:
        self.detector = detector
        self.layout = detector.partition.layout
        self.stream = detector.stream()
        self.limit = kappa * detector.threshold
        self.episode = -1
        self.rows = 0  # transitions scored in this episode

    def reset(self) -> None:
        self.episode += 1
        self.stream.reset(self.episode)
        self.rows = 0

    def row(self, s: NDArray[np.float64], a: int, s_next: NDArray[np.float64], r: float
            ) -> NDArray[np.float64]:
        return self.layout.row(s.tolist(), float(a), s_next.tolist(), float(r))

    def probe(self, rows: list[NDArray[np.float64]]) -> float:
        """The largest statistic over `rows` scored in order on a fork of the live stream."""
        f = fork(self.stream)
        return max(f.score_one(np.ascontiguousarray(x)).statistic for x in rows)

    def commit(self, row: NDArray[np.float64]) -> float:
        self.rows += 1
        return self.stream.score_one(np.ascontiguousarray(row)).statistic

    @property
    def statistic(self) -> float:
        return float(self.stream.rule.statistic)


class Predictor:
    """The next true state from the partition's own forward model (s + f(s, a)); without one,
    the state itself (the best guess a model-free attacker has)."""

    def __init__(self, partition: Partition) -> None:
        from rlguard.monitor.scores import DynamicsScore

        dyn = partition.score_models.get("dynamics")
        self.model = dyn if isinstance(dyn, DynamicsScore) else None
        self.state_dim = partition.layout.state_dim

    def next_state(self, s: NDArray[np.float64], a: int) -> NDArray[np.float64]:
        if self.model is None:
            return s.copy()
        m = self.model
        inputs = np.concatenate([s, np.full(m.n_inputs - self.state_dim, float(a))])[None, :]
        step = m.predict_scaled(inputs)[0] * m.out_std + m.out_mean
        return s + step


def _reward_guess(partition: Partition) -> float:
    """The clean reward the centroids carry on average (for the look-ahead's first step)."""
    lay = partition.layout
    if lay.kind != "transition" or not lay.include_reward:
        return 0.0
    C = partition.centroids
    if partition.scaling is not None:
        C = C * partition.scaling.std + partition.scaling.mean
    return float(np.mean(C[:, -1]))


class EvasiveAttack(AttackStrategy):
    """Shared machinery: budget, shadow monitor, look-ahead, the step's bookkeeping."""

    def __init__(
        self,
        ctx: AttackContext,
        seed: int | None,
        *,
        partition: Partition,
        detector: Detector,
        state_std: NDArray[np.float64],
        epsilon: float,
        kappa: float = DEFAULT_KAPPA,
        stealth: bool = True,
    ) -> None:
        super().__init__(ctx, seed)
        self.epsilon, self.kappa = check_budget(epsilon, kappa)
        std = np.asarray(state_std, dtype=np.float64).ravel()
        if std.shape != (ctx.state_dim,) or not (std >= 0).all():
            raise AttackConfigError(f"{ctx.domain}: state_std must be {ctx.state_dim} values >= 0")
        self.sigma = std
        self.radius = self.epsilon * std
        self.stealth = bool(stealth)
        self.partition = partition
        self.shadow = ShadowMonitor(detector, self.kappa)
        self.predictor = Predictor(partition)
        self.reward_guess = _reward_guess(partition)
        self.prev_perceived: NDArray[np.float64] | None = None
        self.prev_true: NDArray[np.float64] | None = None
        self.prev_delta = np.zeros(ctx.state_dim)
        self._pending: tuple[int, float] | None = None
        self.exposed_steps = 0  # steps where no candidate stayed hidden (the least exposed sent)

    # -- protocol ---------------------------------------------------------------------------

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self.shadow.reset()
        self.prev_perceived = None
        self.prev_true = None
        self.prev_delta = np.zeros(self.ctx.state_dim)
        self._pending = None
        self._start_episode()

    def _start_episode(self) -> None:
        """Per-episode state of a subclass."""

    def see_transition(self, action: int, reward: float) -> None:
        self._pending = (int(action), float(reward))

    def decide(self, obs_true: NDArray[np.float64], victim: Victim) -> AttackDecision:
        s = np.asarray(obs_true, dtype=np.float64).ravel()
        if self.prev_perceived is not None and self._pending is None:
            msg = (f"{self.name}: no see_transition(action, reward) before this step's decide; "
                   "the caller must report each transition (AttackedEnv and the proxy do)")
            raise AttackConfigError(msg)
        pending = self._pending
        self._pending = None
        deltas = self._candidates(s, victim)
        follow = self._consistent(s, pending)
        if follow is not None:  # the continuation the model expects, before giving up (zero)
            deltas.insert(len(deltas) - 1, follow)
        delta = self._choose(s, victim, deltas, pending)
        if self.prev_perceived is not None and pending is not None:
            self.shadow.commit(self.shadow.row(self.prev_perceived, pending[0], s + delta,
                                               pending[1]))
        self.prev_perceived = s + delta
        self.prev_true = s
        self.prev_delta = delta
        if not np.any(delta):
            return self._clean()
        return AttackDecision(True, INDEX_GRADIENT, delta, "state")

    # -- candidates and the choice ----------------------------------------------------------

    def _consistent(self, s: NDArray[np.float64], pending: tuple[int, float] | None
                    ) -> NDArray[np.float64] | None:
        """The delta that makes the transition look like the forward model's own prediction
        from the perturbed previous state, F(s~, a) - F(s, a) (the model's errors cancel to
        first order), within the budget; None at an episode's first observation."""
        if self.prev_perceived is None or self.prev_true is None or pending is None:
            return None
        p = self.predictor
        shift = p.next_state(self.prev_perceived, pending[0]) - p.next_state(self.prev_true,
                                                                             pending[0])
        return self._clip(shift, s)

    def _candidates(self, s: NDArray[np.float64], victim: Victim) -> list[NDArray[np.float64]]:
        """Deltas in preference order (the first hidden one is sent)."""
        raise NotImplementedError

    def _clip(self, delta: NDArray[np.float64], s: NDArray[np.float64]) -> NDArray[np.float64]:
        d = np.clip(delta, -self.radius, self.radius)
        if self.ctx.clip:
            d = np.clip(s + d, self.ctx.low, self.ctx.high) - s
        return d

    def _now(self, seen: NDArray[np.float64], pending: tuple[int, float] | None
             ) -> NDArray[np.float64] | None:
        """The transition s~_t ends, known exactly (None at an episode's first observation)."""
        if self.prev_perceived is None or pending is None:
            return None
        return self.shadow.row(self.prev_perceived, pending[0], seen, pending[1])

    def exposure(self, s: NDArray[np.float64], delta: NDArray[np.float64], victim: Victim,
                 pending: tuple[int, float] | None) -> tuple[float, float]:
        """(statistic after the transition s + delta ends, exact; the smallest statistic after
        the one it starts, with the next true state predicted and the delta kept, followed
        along the model, or dropped there)."""
        seen = s + delta
        reward = pending[1] if pending is not None else self.reward_guess
        a_next = int(victim.act(seen))
        s_next = self.predictor.next_state(s, a_next)
        follow = self._clip(self.predictor.next_state(seen, a_next) - s_next, s_next)
        sh = self.shadow
        now = self._now(seen, pending)
        f = fork(sh.stream)
        stat_now = -math.inf if now is None else f.score_one(now).statistic
        ahead = [sh.row(seen, a_next, s_next + d, reward)
                 for d in (delta, follow, np.zeros_like(delta))]
        return stat_now, min(fork(f).score_one(x).statistic for x in ahead)

    def _choose(self, s: NDArray[np.float64], victim: Victim,
                deltas: list[NDArray[np.float64]], pending: tuple[int, float] | None
                ) -> NDArray[np.float64]:
        """The first candidate whose transition now stays under the limit and whose look-ahead
        does too, or is no worse than not attacking this step (the forward model's error
        inflates every look-ahead alike); none hidden: the least exposed now."""
        if not self.stealth:
            return deltas[0]
        limit = self.shadow.limit
        reference: float | None = None
        best, best_now = deltas[-1], math.inf
        for d in deltas:
            now, ahead = self.exposure(s, d, victim, pending)
            if now <= limit:
                if ahead <= limit:
                    return d
                if reference is None:
                    reference = self.exposure(s, np.zeros_like(s), victim, pending)[1]
                if ahead <= reference:
                    return d
            if now < best_now:
                best, best_now = d, now
        if best_now > limit:
            self.exposed_steps += 1
        return best


def q_rows(victim: Victim, X: NDArray[np.float64]) -> NDArray[np.float64]:
    """The victim's action values, one row per state (a single state gives one row)."""
    rows = np.atleast_2d(X)
    return np.asarray(victim.q_values(rows), dtype=np.float64).reshape(len(rows), -1)


def gradient_directions(s: NDArray[np.float64], victim: Victim, radius: NDArray[np.float64]
                        ) -> list[NDArray[np.float64]]:
    """FGSM away from the victim's best action, and a PGD push towards its worst, within
    `radius` per dimension (a differentiable victim: `victim.network`)."""
    import torch

    from rlguard.simulators.attacks.gradient import q_torch

    q = q_rows(victim, s)[0]
    best, worst = int(np.argmax(q)), int(np.argmin(q))
    t = torch.as_tensor(s[None], dtype=torch.float32).requires_grad_(True)
    (grad,) = torch.autograd.grad(q_torch(victim, t)[0, best], t)
    fgsm = -radius * np.sign(grad.numpy().astype(np.float64).ravel())
    # PGD towards the worst action: raise Q(worst) above every other action's.
    delta = np.zeros_like(s)
    step = 2.5 * radius / PGD_STEPS
    for _ in range(PGD_STEPS):
        x = torch.as_tensor((s + delta)[None], dtype=torch.float32).requires_grad_(True)
        out = q_torch(victim, x)[0]
        others = torch.cat([out[:worst], out[worst + 1:]])
        (g,) = torch.autograd.grad(out[worst] - others.max(), x)
        delta = np.clip(delta + step * np.sign(g.numpy().astype(np.float64).ravel()),
                        -radius, radius)
    return [fgsm, delta]


class EvasiveGreedy(EvasiveAttack):
    """The most damaging candidate per step that stays hidden (see the module docstring)."""

    name = "evasive-greedy"

    def _directions(self, s: NDArray[np.float64], victim: Victim) -> list[NDArray[np.float64]]:
        n, r = self.ctx.state_dim, self.radius
        dirs: list[NDArray[np.float64]] = []
        for i in range(n):
            e = np.zeros(n)
            e[i] = r[i]
            dirs += [e, -e]
        if n <= 2:
            for signs in np.array(np.meshgrid(*[[-1.0, 1.0]] * n)).T.reshape(-1, n):
                dirs.append(signs * r)
        if getattr(victim, "network", None) is not None:
            dirs += gradient_directions(s, victim, self.radius)
        return dirs

    def _candidates(self, s: NDArray[np.float64], victim: Victim) -> list[NDArray[np.float64]]:
        dirs = self._directions(s, victim)
        cands = [self._clip(c * d, s) for d in dirs for c in SCALES]
        cands.append(self._clip(self.prev_delta, s))
        cands.append(np.zeros_like(s))
        X = np.array([s + d for d in cands])
        q_true = q_rows(victim, s)[0]
        acts = np.argmax(q_rows(victim, X), axis=1)
        loss = q_true.max() - q_true[acts]
        loss = np.where(loss > 1e-9, loss, 0.0)
        # Most damaging first; among equals the smaller move (less to hide), zero last.
        size = np.array([np.max(np.abs(d) / np.maximum(self.sigma, 1e-12)) for d in cands])
        order = np.lexsort((size, -loss))
        out = [cands[i] for i in order if loss[i] > 0]
        out.append(np.zeros_like(s))
        return out


def least_sensitive_direction(partition: Partition, detector: Detector, victim: Victim,
                              sigma: NDArray[np.float64], epsilon: float) -> NDArray[np.float64]:
    """The single-dimension direction (+-sigma_d e_d) with the most victim damage per unit of
    extra evidence under a persistent offset of `epsilon` on the partition's centroids."""
    lay = partition.layout
    n = lay.state_dim
    C = partition.centroids
    if partition.scaling is not None:
        C = C * partition.scaling.std + partition.scaling.mean
    s_cols = np.arange(n) if lay.kind == "transition" else np.array([], dtype=np.int64)
    sn_cols = (np.arange(n) + n + (lay.width - 2 * n - int(lay.include_reward))
               if lay.kind == "transition" else np.arange(n))
    base = detector.rule_inputs(detector.step_scores(C)).mean()
    states = C[:, sn_cols]
    q_true = q_rows(victim, states)
    best_q = q_true.max(axis=1)
    best, best_score = np.zeros(n), -math.inf
    for i in range(n):
        for sign in (1.0, -1.0):
            u = np.zeros(n)
            u[i] = sign * sigma[i]
            X = C.copy()
            X[:, sn_cols] += epsilon * u
            if len(s_cols):
                X[:, s_cols] += epsilon * u
            extra = max(0.0, float(detector.rule_inputs(detector.step_scores(X)).mean() - base))
            acts = np.argmax(q_rows(victim, states + epsilon * u), axis=1)
            damage = float(np.mean(best_q - q_true[np.arange(len(states)), acts]))
            score = damage / (1.0 + extra)
            if score > best_score:
                best, best_score = u, score
    return best


class EvasiveOffset(EvasiveAttack):
    """A persistent offset c x u, u from the partition's models, c the largest hidden."""

    name = "evasive-offset"
    #: Magnitudes tried, as fractions of the budget (largest first).
    LEVELS = tuple(np.linspace(1.0, 0.0, 17))

    def __init__(self, ctx: AttackContext, seed: int | None, *, victim: Victim,
                 **kwargs: Any) -> None:
        super().__init__(ctx, seed, **kwargs)
        self.direction = least_sensitive_direction(self.partition, self.shadow.detector, victim,
                                                   self.sigma, self.epsilon)
        self.level = 0.0

    def _start_episode(self) -> None:
        self.level = 0.0

    def _levels(self) -> list[float]:
        return [float(v) for v in self.LEVELS]

    def _candidates(self, s: NDArray[np.float64], victim: Victim) -> list[NDArray[np.float64]]:
        return [self._clip(self.epsilon * c * self.direction, s) for c in self._levels()]

    def _choose(self, s: NDArray[np.float64], victim: Victim,
                deltas: list[NDArray[np.float64]], pending: tuple[int, float] | None
                ) -> NDArray[np.float64]:
        chosen = super()._choose(s, victim, deltas, pending)
        # The magnitude sent, along the direction (the next step's ramp starts from it).
        along = np.flatnonzero(self.direction)
        self.level = float(np.clip(np.max(np.abs(chosen[along] / (self.epsilon
                                                                   * self.direction[along]))),
                                   0.0, 1.0)) if len(along) else 0.0
        return chosen


class EvasiveDrift(EvasiveOffset):
    """The offset's direction, ramped: at most epsilon / DRIFT_STEPS more a step."""

    name = "evasive-drift"

    def _levels(self) -> list[float]:
        top = min(1.0, self.level + 1.0 / DRIFT_STEPS)
        rates = [top, *(self.level + (top - self.level) * f for f in (0.5, 0.25, 0.1))]
        return [float(v) for v in [*rates, *np.linspace(self.level, 0.0, 9)]]


def build_adaptive(name: str, ctx: AttackContext, seed: int | None, victim: Victim | None,
                   options: dict[str, Any]) -> AttackStrategy:
    """An adaptive attack from `make_attack` options: `epsilon`, `kappa`, `stealth`,
    `partition` (path or `Partition`; default the shipped `<domain>.npz`), `detector` (default
    the deployed one), `state_std` (default the shipped victim's clean std)."""
    from rlguard.simulators.attacks.domain_stats import DOMAIN_STATS

    if victim is None:
        raise AttackConfigError(f"{name} is white-box: make_attack needs victim=")
    if ctx.target != "state":
        raise AttackConfigError(f"{name} perturbs the state only (target='state')")
    eps, kappa = check_budget(options.get("epsilon", DEFAULT_EPSILON),
                              options.get("kappa", DEFAULT_KAPPA))
    std = options.get("state_std", DOMAIN_STATS.get(ctx.domain, {}).get("state_std"))
    if std is None:
        raise AttackConfigError(f"{ctx.domain}: no stored state_std; pass state_std=")
    partition, detector = load_target(ctx.domain, options.get("partition"),
                                      options.get("detector"))
    kwargs: dict[str, Any] = {
        "partition": partition, "detector": detector, "state_std": np.asarray(std, dtype=float),
        "epsilon": eps, "kappa": kappa, "stealth": bool(options.get("stealth", True)),
    }
    if name == "evasive-greedy":
        return EvasiveGreedy(ctx, seed, **kwargs)
    if name == "evasive-learned":
        from rlguard.simulators.attacks.learned import build_learned, learned_path, load_learned

        network, gradient, _ = load_learned(Path(options.get("path", learned_path(ctx.domain))),
                                            ctx.domain)
        return build_learned(ctx, seed, victim, network, gradient, kwargs)
    cls = EvasiveOffset if name == "evasive-offset" else EvasiveDrift
    return cls(ctx, seed, victim=victim, **kwargs)
