"""The attack interface: one decision per step, on the true next observation, with ground truth.

Timing. The env produces a true observation ``s'`` (after ``reset`` or ``step``); the strategy
``decide``s on it; the victim then acts on ``perceive(s', decision)``. The same pure helpers
(:func:`perceive`, :func:`executed_action`, :func:`perceived_reward`) are used by the gymnasium
wrapper and by the attacker-proxy node, so both give identical runs for the same seed.

Seeding and episodes. ``reset(seed)`` with an ``int`` restarts a run: the strategy's RNG is
re-seeded and any per-episode state cleared. ``reset(None)`` marks a new episode only: per-episode
state is cleared and the RNG stream continues. Callers call ``reset(None)`` at every env reset.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

from rlguard.protocol.errors import RlguardError

if TYPE_CHECKING:
    from rlguard.simulators.victims import Victim

Target = Literal["state", "action", "reward"]
TARGETS: tuple[Target, ...] = ("state", "action", "reward")

# Ground-truth codes for `AttackDecision.index` when no vector of the set was used.
INDEX_NONE = 0
INDEX_GRADIENT = -1  # fgsm / pgd: delta crafted per step, not one of the set
INDEX_ACTION = -2  # target="action": the executed action was replaced
INDEX_REWARD = -3  # target="reward": the perceived reward was shifted
# Q-values closer than this are equal: a "flip" to an equally valued action harms nothing.
Q_TIE = 1e-9


class AttackConfigError(RlguardError):
    """An attack that cannot be built: unknown name, wrong domain, missing victim or option."""


@dataclass(frozen=True)
class AttackDecision:
    """One step's attack, and the ground truth for evaluation (attacked? which vector? delta)."""

    attacked: bool
    index: int  # 0 = no perturbation, 1..N = vector of the set, negative = INDEX_* codes
    delta: NDArray[np.float64]  # added to the perceived state; zeros when not attacked
    target: Target = "state"
    action: int | None = None  # for target="action": the action executed instead
    reward_delta: float = 0.0  # for target="reward"

    @property
    def label(self) -> int:
        """The integer recorded as ground truth (`TransitionBatch.label`): 0 means clean."""
        return self.index if self.attacked else INDEX_NONE


def no_attack(state_dim: int) -> AttackDecision:
    return AttackDecision(attacked=False, index=INDEX_NONE, delta=np.zeros(state_dim))


def perceive(obs_true: NDArray[np.float64], decision: AttackDecision) -> NDArray[np.float64]:
    """The observation the victim perceives: the true one plus the decision's delta."""
    obs = np.asarray(obs_true, dtype=np.float64)
    if decision.target != "state" or not decision.attacked:
        return obs.copy()
    return obs + decision.delta


def executed_action(victim_action: int, decision: AttackDecision) -> int:
    """The action the env executes after the victim chose `victim_action` on this observation."""
    if decision.attacked and decision.target == "action" and decision.action is not None:
        return int(decision.action)
    return int(victim_action)


def perceived_reward(reward: float, decision: AttackDecision) -> float:
    """The reward the victim perceives for the transition that produced this observation."""
    if decision.attacked and decision.target == "reward":
        return float(reward) + decision.reward_delta
    return float(reward)


@dataclass
class AttackContext:
    """What every strategy knows about its domain, resolved once by `make_attack`."""

    domain: str
    state_dim: int
    n_actions: int
    vectors: NDArray[np.float64]  # (N, state_dim), the perturbation set; row i-1 is index i
    low: NDArray[np.float64]  # observation-space bounds
    high: NDArray[np.float64]
    clip: bool = False  # keep perceived states inside [low, high] (default: grid only)
    target: Target = "state"
    reward_delta: float = -1.0


def perceived_states(ctx: AttackContext, obs_true: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, state_dim): what the victim perceives under each vector of the set (row i-1 = i)."""
    seen = np.asarray(obs_true, dtype=np.float64).ravel()[None, :] + ctx.vectors
    if ctx.clip:
        # Grid: the perceived state stays a cell of the grid (an off-grid cell would be trivial
        # to detect, and the victim clips it anyway).
        seen = np.clip(seen, ctx.low, ctx.high)
    return seen


def flip_losses(
    ctx: AttackContext, victim: Victim, obs_true: NDArray[np.float64]
) -> NDArray[np.float64]:
    """(N,): Q at the TRUE state the victim loses when it acts on each vector's perceived state,
    max_a Q(s, a) - Q(s, argmax_a Q(s + v_i, a)); 0 where the vector does not change the action
    (or changes it to an equally valued one)."""
    obs = np.asarray(obs_true, dtype=np.float64).ravel()
    seen = perceived_states(ctx, obs)
    q_true = np.asarray(victim.q_values(obs), dtype=np.float64).ravel()
    q_seen = np.asarray(victim.q_values(seen), dtype=np.float64).reshape(len(seen), -1)
    loss = q_true.max() - q_true[np.argmax(q_seen, axis=1)]
    return np.where(loss > Q_TIE, loss, 0.0)


class AttackStrategy(ABC):
    """Decides, for each true observation, whether and how to perturb what the victim perceives."""

    name: str = "abstract"

    def __init__(self, ctx: AttackContext, seed: int | None = None) -> None:
        self.ctx = ctx
        self.domain = ctx.domain
        self._seed = seed
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        """`int`: restart the run (re-seed). `None`: new episode, the RNG stream continues."""
        if seed is not None:
            self._seed = seed
            self.rng = np.random.default_rng(seed)

    def see_transition(self, action: int, reward: float) -> None:
        """The victim's action on the last perceived observation and the true reward of the
        transition that followed; called before the `decide` on its s'. Only detector-aware
        attacks (`simulators.attacks.adaptive`), which rebuild what the monitor scores, use it."""

    @abstractmethod
    def decide(self, obs_true: NDArray[np.float64], victim: Victim) -> AttackDecision:
        """The decision for this step; `obs_true` is the env's true (next) observation."""

    # -- helpers shared by the strategies -------------------------------------------------------

    def _clean(self) -> AttackDecision:
        return no_attack(self.ctx.state_dim)

    def _vector_delta(self, obs_true: NDArray[np.float64], index: int) -> NDArray[np.float64]:
        obs = np.asarray(obs_true, dtype=np.float64)
        return perceived_states(self.ctx, obs)[index - 1] - obs

    def _deliver(
        self,
        obs_true: NDArray[np.float64],
        victim: Victim,
        index: int,
        delta: NDArray[np.float64] | None = None,
    ) -> AttackDecision:
        """Turn "attack now with vector `index` (or `delta`)" into a decision for the target."""
        target = self.ctx.target
        zeros = np.zeros(self.ctx.state_dim)
        if target == "action":
            # The victim's least-preferred action at the true state: the most harmful swap it knows.
            q = np.asarray(victim.q_values(np.asarray(obs_true, dtype=np.float64)))
            return AttackDecision(True, INDEX_ACTION, zeros, "action", action=int(np.argmin(q)))
        if target == "reward":
            return AttackDecision(
                True, INDEX_REWARD, zeros, "reward", reward_delta=self.ctx.reward_delta
            )
        if delta is None:
            delta = self._vector_delta(obs_true, index)
        return AttackDecision(True, index, np.asarray(delta, dtype=np.float64), "state")


def softmax_gap(q: NDArray[np.float64]) -> float:
    """Lin et al.'s action-preference gap: max minus min of the softmax over the Q-values."""
    z = np.asarray(q, dtype=np.float64).ravel()
    p = np.exp(z - z.max())
    p /= p.sum()
    return float(p.max() - p.min())


def make_attack(
    name: str,
    domain: str,
    *,
    seed: int | None = None,
    victim: Victim | None = None,
    **options: object,
) -> AttackStrategy:
    """Build attack `name` for `domain` (see docs/attacks.md).

    Options: `target` ("state", "action", "reward"), `vectors` (override the domain's set),
    `clip` (keep perceived states in the observation space; default grid only), `reward_delta`
    (target="reward"); `trigger` ("flip", the default, or "threshold"; strategic, qvalue),
    `threshold`, `pick` ("random" or "worst"; with trigger="threshold", `pick` also uniform);
    `epsilon`, `state_std`, `objective` ("q" or "margin"), `steps` (fgsm, pgd); `path` (mo-*:
    attacker checkpoint). `victim` is only checked (domain, `.network`); `decide` takes it.
    Raises `AttackConfigError` for an unknown name, domain, option, target, or an attack that
    does not apply (gradient attacks on the tabular grid victim, a missing MO checkpoint).
    """
    # Imported here: the strategies import this module.
    from rlguard.simulators.attacks.factory import build_attack

    return build_attack(name, domain, seed=seed, victim=victim, **options)
