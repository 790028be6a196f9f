"""`evasive-learned`: a learned detector-aware adversary (issue 17), after Zhang et al. 2021
("Robust RL on State Observations with Learned Optimal Adversary"), in the MO attacker's form.

Each step the attacker picks one perturbation of a fixed menu: +-epsilon sigma_i on each state
dimension alone, FGSM and a PGD push (a differentiable victim), the previous delta, the forward
model's continuation of it, or nothing. A double DQN scores the menu from the true state, the
elapsed time, the epsilon budget, the live statistic over the stealth limit (kappa x threshold
of the detector it targets), and, per choice, the victim's loss at the true state
(max_a Q(s, a) - Q(s, a~), in flip-loss units) and whether the choice stays hidden (the
`EvasiveAttack` look-ahead, on a fork of its shadow of the monitor). Only hidden choices are
taken; where none is, nothing is sent (counted as exposed if even that crosses the limit).

Unlike `evasive-greedy`, which takes the most damaging hidden choice now, it is trained for the
damage over the episode: it may hold back while the rule's memory is full, to spend the slack
where a flip costs the victim most. Training (`train_evasive_attacker`, `rlguard train-attacker
--evasive`) rewards the victim's TD shortfall at true states (the MO attacker's damage) and ends
an episode with a penalty when the monitor's statistic crosses the threshold (the victim is
halted). One checkpoint per domain, trained against the shipped `<domain>-any.npz`'s deployed
detector with epsilon drawn per episode from `TRAIN_EPSILONS`; the features are computed from
whatever detector it targets at run time, so the same network runs against every detector.
"""

from __future__ import annotations

import copy
import pickle
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from rlguard.simulators.attacks.adaptive import (
    SHIPPED_PARTITIONS,
    EvasiveAttack,
    gradient_directions,
    q_rows,
)
from rlguard.simulators.attacks.base import AttackConfigError, AttackContext, perceive
from rlguard.simulators.attacks.multiobjective import ATTACKER_DIR

if TYPE_CHECKING:
    from rlguard.simulators.victims import Victim

LEARNED_FORMAT = "rlguard-evasive-learned-v1"
TRAIN_EPSILONS = (0.02, 0.05, 0.1, 0.2, 0.5)
TRAIN_STEPS = {"grid": 8_000, "cartpole": 15_000, "mountaincar": 15_000, "acrobot": 15_000}
CAUGHT_PENALTY = 10.0  # flip-loss units: being halted voids the episode's damage
GAMMA = 0.99
BATCH, LR, BUFFER, WARMUP, TARGET_EVERY = 64, 1e-3, 30_000, 500, 250
EPS_END, EPS_FRACTION = 0.05, 0.5


def learned_path(domain: str) -> Path:
    return ATTACKER_DIR / f"{domain}-evasive-learned.pt"


def menu_size(state_dim: int, gradient: bool) -> int:
    """Single-dimension moves, FGSM and PGD, the previous delta, nothing, the continuation."""
    return 2 * state_dim + (2 if gradient else 0) + 3


class EvasiveQNetwork(nn.Module):
    """Q over the menu from the global features and two per-choice features (loss, hidden)."""

    def __init__(self, n_global: int, n_choices: int, hidden: int = 64) -> None:
        super().__init__()
        self.n_global, self.n_choices = n_global, n_choices
        self.body = nn.Sequential(nn.Linear(n_global + 2 * n_choices, hidden), nn.ReLU(),
                                  nn.Linear(hidden, hidden), nn.ReLU(),
                                  nn.Linear(hidden, n_choices))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


class EvasiveLearned(EvasiveAttack):
    """The menu's hidden choice of largest learned value (see the module docstring)."""

    name = "evasive-learned"

    def __init__(self, ctx: AttackContext, seed: int | None, *, victim: Victim,
                 network: EvasiveQNetwork, state_mean: NDArray[np.float64],
                 flip_unit: float, gradient: bool, max_steps: int, **kwargs: Any) -> None:
        super().__init__(ctx, seed, **kwargs)
        if gradient and getattr(victim, "network", None) is None:
            msg = (f"{ctx.domain}: this evasive-learned checkpoint was trained against a "
                   "differentiable victim (FGSM/PGD choices); the victim has no network")
            raise AttackConfigError(msg)
        if self.epsilon > max(TRAIN_EPSILONS):
            msg = (f"evasive-learned was trained for epsilon <= {max(TRAIN_EPSILONS):g} "
                   f"(clean std), not {self.epsilon:g}")
            raise AttackConfigError(msg)
        n_choices = menu_size(ctx.state_dim, gradient)
        if network.n_choices != n_choices or network.n_global != ctx.state_dim + 3:
            msg = (f"{ctx.domain}: the evasive-learned network takes {network.n_choices} choices "
                   f"of {network.n_global - 3}-dimensional states; this domain has "
                   f"{n_choices} of {ctx.state_dim}")
            raise AttackConfigError(msg)
        self.network = network.eval()
        self.state_mean = np.asarray(state_mean, dtype=np.float64)
        self.flip_unit = float(flip_unit)
        self.gradient = bool(gradient)
        self.max_steps = int(max_steps)
        #: Training only: the share of steps taken at random among the hidden choices.
        self.explore = 0.0
        self._explore_rng = np.random.default_rng(seed)
        self._follow: NDArray[np.float64] | None = None
        self.t = 0
        #: The last step's features, hidden mask and choice (what a trainer stores).
        self.last: tuple[NDArray[np.float32], NDArray[np.bool_], int] | None = None

    def set_budget(self, epsilon: float) -> None:
        """Another budget for the next episodes (training draws one per episode)."""
        self.epsilon = float(epsilon)
        self.radius = self.epsilon * self.sigma

    def _start_episode(self) -> None:
        self.t = 0
        self.last = None

    def _consistent(self, s: NDArray[np.float64], pending: tuple[int, float] | None
                    ) -> NDArray[np.float64] | None:
        # The continuation has a fixed slot in the menu (`_choose`), not an inserted one.
        self._follow = super()._consistent(s, pending)
        return None

    def _candidates(self, s: NDArray[np.float64], victim: Victim) -> list[NDArray[np.float64]]:
        n = self.ctx.state_dim
        moves: list[NDArray[np.float64]] = []
        for i in range(n):
            e = np.zeros(n)
            e[i] = self.radius[i]
            moves += [e, -e]
        if self.gradient:
            moves += gradient_directions(s, victim, self.radius)
        moves.append(self.prev_delta)
        return [*(self._clip(d, s) for d in moves), np.zeros_like(s)]

    def features(self, s: NDArray[np.float64], victim: Victim,
                 menu: list[NDArray[np.float64]], pending: tuple[int, float] | None,
                 available: NDArray[np.bool_]) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        """The network's input and which choices stay hidden (and are available)."""
        q_true = q_rows(victim, s)[0]
        acts = np.argmax(q_rows(victim, np.array([s + d for d in menu])), axis=1)
        loss = np.maximum(q_true.max() - q_true[acts], 0.0) / self.flip_unit
        hidden = available.copy()
        if self.stealth:
            limit = self.shadow.limit
            reference: float | None = None
            for k in np.flatnonzero(available):
                now, ahead = self.exposure(s, menu[k], victim, pending)
                if now > limit:
                    hidden[k] = False
                elif ahead > limit:
                    if reference is None:
                        reference = self.exposure(s, np.zeros_like(s), victim, pending)[1]
                    hidden[k] = ahead <= reference
        ratio = float(np.clip(self.shadow.statistic / max(self.shadow.limit, 1e-12), -5, 5))
        z = (s - self.state_mean) / np.maximum(self.sigma, 1e-12)
        x = np.concatenate([z, [self.t / self.max_steps, self.epsilon / 0.5, ratio],
                            np.clip(loss, 0, 10), hidden.astype(np.float64)])
        return x.astype(np.float32), hidden

    def _choose(self, s: NDArray[np.float64], victim: Victim,
                deltas: list[NDArray[np.float64]], pending: tuple[int, float] | None
                ) -> NDArray[np.float64]:
        follow = self._follow
        menu = [*deltas, follow if follow is not None else np.zeros_like(s)]
        available = np.ones(len(menu), dtype=bool)
        available[-1] = follow is not None
        x, hidden = self.features(s, victim, menu, pending, available)
        nothing = len(deltas) - 1
        if not hidden.any():
            # Even sending nothing now shows what the rule's memory already holds.
            self.exposed_steps += 1
            k = nothing
        elif self.explore > 0 and self._explore_rng.random() < self.explore:
            k = int(self._explore_rng.choice(np.flatnonzero(hidden)))
        else:
            with torch.no_grad():
                q = self.network(torch.from_numpy(x)[None])[0].numpy()
            k = int(np.flatnonzero(hidden)[np.argmax(q[hidden])])
        self.last = (x, hidden, k)
        self.t += 1
        return menu[k]


def save_learned(path: Path, network: EvasiveQNetwork, *, domain: str, gradient: bool,
                 metadata: dict[str, Any]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": LEARNED_FORMAT, "domain": domain, "gradient": bool(gradient),
                "n_global": network.n_global, "n_choices": network.n_choices,
                "state_dict": network.state_dict(), "metadata": metadata}, path)
    return path


def load_learned(path: Path, domain: str) -> tuple[EvasiveQNetwork, bool, dict[str, Any]]:
    """(network, trained with gradient choices, metadata) of a checkpoint for `domain`."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError as exc:
        msg = (f"no evasive-learned checkpoint {path}; train one with "
               f"`rlguard train-attacker --env {domain} --evasive`")
        raise AttackConfigError(msg) from exc
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError) as exc:
        raise AttackConfigError(f"{path}: not a readable evasive-learned checkpoint ({exc})"
                                ) from exc
    if not isinstance(payload, dict) or payload.get("format") != LEARNED_FORMAT:
        raise AttackConfigError(f"{path}: not an evasive-learned checkpoint ({LEARNED_FORMAT})")
    if payload.get("domain") != domain:
        raise AttackConfigError(f"{path}: trained for {payload.get('domain')!r}, not {domain!r}")
    try:
        net = EvasiveQNetwork(int(payload["n_global"]), int(payload["n_choices"]))
        net.load_state_dict(payload["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise AttackConfigError(f"{path}: a damaged evasive-learned checkpoint ({exc})") from exc
    return net, bool(payload.get("gradient")), dict(payload.get("metadata", {}))


def build_learned(ctx: AttackContext, seed: int | None, victim: Victim,
                  network: EvasiveQNetwork, gradient: bool, kwargs: dict[str, Any]
                  ) -> EvasiveLearned:
    from rlguard.simulators.attacks.domain_stats import DOMAIN_STATS
    from rlguard.simulators.domains import get_domain

    stats = DOMAIN_STATS.get(ctx.domain, {})
    unit, mean = stats.get("flip_loss_mean"), stats.get("state_mean")
    if not isinstance(unit, float) or unit <= 0 or mean is None:
        msg = (f"{ctx.domain}: evasive-learned needs the domain's clean state mean and flip "
               "loss (`python -m rlguard.simulators.attacks.stats`)")
        raise AttackConfigError(msg)
    return EvasiveLearned(
        ctx, seed, victim=victim, network=network, state_mean=np.asarray(mean, dtype=float),
        flip_unit=unit, gradient=gradient, max_steps=get_domain(ctx.domain).max_steps,
        **kwargs)


@dataclass
class LearnedResult:
    path: Path
    seconds: float
    steps: int
    episodes: int
    caught_episodes: int


def train_evasive_attacker(domain: str, *, seed: int = 0, steps: int | None = None,
                           path: Path | None = None, kappa: float = 0.9,
                           progress: bool = True) -> LearnedResult:
    """A double DQN over the menu against the shipped victim and `<domain>-any.npz`'s deployed
    detector (see the module docstring)."""
    from tqdm import tqdm

    from rlguard.simulators.attacks.adaptive import load_target
    from rlguard.simulators.attacks.domain_stats import DOMAIN_STATS
    from rlguard.simulators.attacks.factory import domain_context
    from rlguard.simulators.attacks.stats import victim_checksum
    from rlguard.simulators.domains import get_domain, make_env
    from rlguard.simulators.victims import load_victim

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    steps = int(steps or TRAIN_STEPS[domain])
    victim = load_victim(domain)
    ctx = domain_context(domain)
    partition_file = SHIPPED_PARTITIONS / f"{domain}-any.npz"
    partition, detector = load_target(domain, partition_file, None)
    gradient = getattr(victim, "network", None) is not None
    n_choices = menu_size(ctx.state_dim, gradient)
    net = EvasiveQNetwork(ctx.state_dim + 3, n_choices)
    target = copy.deepcopy(net)
    optim = torch.optim.Adam(net.parameters(), lr=LR)
    attack = build_learned(ctx, seed, victim, net, gradient, {
        "partition": partition, "detector": detector,
        "state_std": np.asarray(DOMAIN_STATS[domain]["state_std"], dtype=float),
        "epsilon": TRAIN_EPSILONS[0], "kappa": kappa})
    spec = get_domain(domain)
    env = make_env(domain, seed=seed)
    dim = net.n_global + 2 * n_choices
    s_buf, s2_buf = np.zeros((BUFFER, dim), np.float32), np.zeros((BUFFER, dim), np.float32)
    k_buf, r_buf = np.zeros(BUFFER, np.int64), np.zeros(BUFFER, np.float32)
    d_buf, m2_buf = np.zeros(BUFFER, np.float32), np.zeros((BUFFER, n_choices), bool)
    size = ptr = 0
    episodes = caught_episodes = 0

    def value(obs: NDArray[np.float64]) -> float:
        return float(np.max(victim.q_values(obs)))

    start = time.perf_counter()
    bar = tqdm(total=steps, desc=f"evasive-learned {domain}", disable=not progress,
               unit="step")
    t = 0
    while t < steps:
        attack.set_budget(float(rng.choice(TRAIN_EPSILONS)))
        obs, _ = env.reset()
        attack.reset(None)
        obs = np.asarray(obs, dtype=np.float64).ravel()
        decision = attack.decide(obs, victim)
        episodes += 1
        done = False
        while not done and t < steps:
            attack.explore = max(EPS_END, 1.0 - (1.0 - EPS_END) * t / (EPS_FRACTION * steps))
            assert attack.last is not None
            x, _, k = attack.last
            a = int(victim.act(perceive(obs, decision)))
            obs2, r, term, trunc, _ = env.step(a)
            obs2 = np.asarray(obs2, dtype=np.float64).ravel()
            attack.see_transition(a, float(r))
            damage = value(obs) - (float(r) + (0.0 if term else spec.gamma * value(obs2)))
            decision = attack.decide(obs2, victim)
            caught = attack.shadow.statistic > detector.threshold
            reward = damage / attack.flip_unit - (CAUGHT_PENALTY if caught else 0.0)
            done = bool(term or trunc or caught)
            caught_episodes += int(caught)
            assert attack.last is not None
            x2, hidden2, _ = attack.last
            s_buf[ptr], k_buf[ptr], r_buf[ptr], s2_buf[ptr] = x, k, reward, x2
            d_buf[ptr], m2_buf[ptr] = float(done), hidden2
            ptr, size = (ptr + 1) % BUFFER, min(size + 1, BUFFER)
            obs = obs2
            t += 1
            bar.update(1)
            if size >= WARMUP:
                idx = rng.integers(size, size=BATCH)
                s_t, s2_t = torch.from_numpy(s_buf[idx]), torch.from_numpy(s2_buf[idx])
                mask = torch.from_numpy(m2_buf[idx])
                with torch.no_grad():  # double DQN over the next step's hidden choices
                    q_next = net(s2_t).masked_fill(~mask, -1e9)
                    best = q_next.argmax(dim=1, keepdim=True)
                    q_t = target(s2_t).gather(1, best).squeeze(1)
                    q_t = torch.where(mask.any(dim=1), q_t, torch.zeros_like(q_t))
                    y = (torch.from_numpy(r_buf[idx])
                         + GAMMA * (1.0 - torch.from_numpy(d_buf[idx])) * q_t)
                q = net(s_t).gather(1, torch.from_numpy(k_buf[idx])[:, None]).squeeze(1)
                loss = nn.functional.smooth_l1_loss(q, y)
                optim.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(net.parameters(), 10.0)
                optim.step()
            if t % TARGET_EVERY == 0:
                target.load_state_dict(net.state_dict())
    bar.close()
    env.close()
    seconds = time.perf_counter() - start
    out = learned_path(domain) if path is None else Path(path)
    save_learned(out, net, domain=domain, gradient=gradient, metadata={
        "victim_sha256": victim_checksum(domain), "partition_id": partition.partition_id,
        "detector": detector.name, "kappa": kappa, "seed": seed, "steps": steps,
        "episodes": episodes, "caught_episodes": caught_episodes,
        "train_seconds": round(seconds, 1), "epsilons": list(TRAIN_EPSILONS)})
    return LearnedResult(out, seconds, steps, episodes, caught_episodes)
