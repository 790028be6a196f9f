"""Train the MO attacker (double DQN) against a domain's shipped victim.

The attacker sees the true observation s_t (and t / K) and picks k in {0 = no attack, 1..N =
vector k}; the victim acts on the perceived state s_t + v_k; the env steps. Its reward is

    r_t = w * damage_t / u - (1 - w) * cost_t

- damage_t = V(s_t) - (r_env_t + gamma * V(s_{t+1})), with V(s_{t+1}) = 0 when the episode ends
  there (terminated or truncated at K), V(s) = max_a Q_victim(s, a) at TRUE states and gamma the
  victim's discount (0.99). It is the victim's own TD shortfall: its expectation is the Q-gap
  Q(s, a*) - Q(s, a_taken), and over an episode it telescopes to "the value the victim expected
  at the start minus the discounted true return it got", in the victim's reward units. It equals
  -r_env_t plus a potential-based shaping term (potential -V), so with the attacker's discount
  equal to gamma it has the same optimal attacker as the zero-sum damage -r_env_t, but it is
  dense: an attack that flips the victim to a worse action is paid at once.
- u, the unit of damage (`damage_unit="flip"`, the default): the mean Q the victim loses at a
  clean state to the set's most harmful action flip, where one exists (`flip_loss_mean` in
  `domain_stats`). One unit of damage is one typical exploitable mistake, the same in every
  domain, so the cost (in [0.5, 1] per attacked step) is weighed against damage on one scale:
  a step that only buys its immediate flip breaks even at w ~ 0.4-0.5, and at w = 0.2 an attack
  pays where it does several flips' worth of harm (e.g. a sustained bias the victim's values do
  not foresee). `damage_unit="victim"` (u = 1, the raw victim reward units) is the former
  reward: there a victim with small action gaps and long episodes (acrobot: discounted damage
  at most ~30 per episode against ~0.8 per attacked step) is never worth attacking.
- cost_t = 1[k > 0] * (0.5 + 0.5 * |v_k / std|_2 / max_j |v_j / std|_2): an attack always costs at
  least 0.5 (detection risk) and up to 1 for the largest vector of the set (std = clean-state
  standard deviation per dimension).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from rlguard.simulators.attacks.base import AttackConfigError, flip_losses, perceived_states
from rlguard.simulators.attacks.domain_stats import DOMAIN_STATS
from rlguard.simulators.attacks.factory import domain_context
from rlguard.simulators.attacks.multiobjective import (
    INPUTS,
    AttackerNetwork,
    FlipAttackerNetwork,
    attacker_input,
    attacker_path,
    save_attacker,
)
from rlguard.simulators.attacks.stats import victim_checksum

# Per domain: training steps (env steps), and a constant dividing the reward for learning only
# (cartpole/acrobot terminal damages are O(100); it does not change the optimal policy).
TRAIN_STEPS = {"grid": 15_000, "cartpole": 40_000, "mountaincar": 40_000, "acrobot": 40_000}
REWARD_SCALE = {"grid": 1.0, "cartpole": 10.0, "mountaincar": 10.0, "acrobot": 10.0}
DAMAGE_UNITS = ("flip", "victim")
DAMAGES = ("td", "reward")  # the victim's TD shortfall, or the zero-sum -r_env

GAMMA = 0.99  # the attacker's discount; equal to the victims' so the shaping argument holds
BATCH = 64
LR = 5e-4
BUFFER = 50_000
WARMUP = 1_000
TARGET_EVERY = 500
EPS_END = 0.05
EPS_FRACTION = 0.4  # of the steps, for the linear exploration decay
EVAL_EVERY_FRACTION = 0.1
EVAL_EPISODES = 5


@dataclass
class TrainResult:
    path: Any
    seconds: float
    steps: int
    eval: dict[str, float]


def attack_costs(vectors: NDArray[np.float64], std: NDArray[np.float64]) -> NDArray[np.float64]:
    """cost of choice k (index 0 = no attack = 0)."""
    scale = np.where(std > 1e-8, std, 1.0)
    norms = np.linalg.norm(vectors / scale, axis=1)
    rel = norms / norms.max() if norms.max() > 0 else np.zeros_like(norms)
    return np.concatenate([[0.0], 0.5 + 0.5 * rel])


def damage_unit(domain: str, unit: str) -> float:
    """u in victim reward units: the mean loss of a harmful flip ("flip") or 1 ("victim")."""
    if unit not in DAMAGE_UNITS:
        raise AttackConfigError(f"unknown damage unit {unit!r}; expected one of {DAMAGE_UNITS}")
    if unit == "victim":
        return 1.0
    value = DOMAIN_STATS.get(domain, {}).get("flip_loss_mean")
    if not isinstance(value, float) or value <= 0:
        raise AttackConfigError(
            f"{domain}: no flip_loss_mean in domain_stats; run "
            "`python -m rlguard.simulators.attacks.stats`"
        )
    return value


def mo_reward(
    w: float,
    v: float,
    r: float,
    v_next: float,
    ended: bool,
    gamma: float,
    cost: float,
    unit: float = 1.0,
    kind: str = "td",
) -> tuple[float, float]:
    """(damage, attacker reward) of one step; `v`, `v_next` = victim's max Q at true states;
    `ended`: the episode ends at s_{t+1} (terminated, or truncated at K); damage in victim
    units, divided by `unit` in the reward. `kind="reward"`: damage = -r."""
    damage = -r if kind == "reward" else v - (r + (0.0 if ended else gamma * v_next))
    return damage, w * damage / unit - (1.0 - w) * cost


class _AttackEnv:
    """The victim's env with the victim inside: the attacker's MDP."""

    def __init__(
        self,
        domain: str,
        victim: Any,
        seed: int,
        w: float,
        unit: float,
        inputs: str,
        damage: str = "td",
    ) -> None:
        from rlguard.simulators.domains import get_domain, make_env

        self.ctx = domain_context(domain)
        self.max_steps = get_domain(domain).max_steps
        self.t = 0
        self.victim = victim
        self.env = make_env(domain, seed=seed)
        self.gamma_v = get_domain(domain).gamma
        self.w = w
        self.unit = unit
        self.inputs = inputs
        self.damage = damage
        std = np.asarray(DOMAIN_STATS[domain]["state_std"], dtype=np.float64)
        self.costs = attack_costs(self.ctx.vectors, std)
        self.obs = np.zeros(self.ctx.state_dim)
        self.v = 0.0

    def value(self, obs: NDArray[np.float64]) -> float:
        return float(np.max(self.victim.q_values(obs)))

    def observe(self) -> NDArray[np.float64]:
        losses = None
        if self.inputs == "flips":
            losses = flip_losses(self.ctx, self.victim, self.obs) / self.unit
        return attacker_input(self.obs, self.t, self.max_steps, losses)

    def reset(self) -> NDArray[np.float64]:
        obs, _ = self.env.reset()
        self.obs = np.asarray(obs, dtype=np.float64).ravel()
        self.v = self.value(self.obs)
        self.t = 0
        return self.observe()

    def step(self, k: int) -> tuple[NDArray[np.float64], float, float, float, bool, bool]:
        perceived = self.obs if k == 0 else perceived_states(self.ctx, self.obs)[k - 1]
        a = int(self.victim.act(perceived))
        obs, r, terminated, truncated, _ = self.env.step(a)
        obs = np.asarray(obs, dtype=np.float64).ravel()
        ended = bool(terminated or truncated)
        v_next = self.value(obs)
        damage, reward = mo_reward(
            self.w,
            self.v,
            float(r),
            v_next,
            ended,
            self.gamma_v,
            float(self.costs[k]),
            self.unit,
            self.damage,
        )
        self.obs, self.v = obs, v_next
        self.t += 1
        return self.observe(), reward, damage, float(r), bool(terminated), bool(truncated)


def _evaluate(net: nn.Module, env: _AttackEnv, episodes: int) -> dict[str, float]:
    totals, returns, attacked, steps = [], [], 0, 0
    for _ in range(episodes):
        obs, done, total, ret = env.reset(), False, 0.0, 0.0
        while not done:
            with torch.no_grad():
                k = int(torch.argmax(net(torch.as_tensor(obs[None], dtype=torch.float32))[0]))
            obs, reward, _, r, term, trunc = env.step(k)
            total += reward
            ret += r
            attacked += k > 0
            steps += 1
            done = term or trunc
        totals.append(total)
        returns.append(ret)
    env.env.close()
    return {
        "attacker_return": float(np.mean(totals)),
        "victim_return": float(np.mean(returns)),
        "attacked_fraction": attacked / max(steps, 1),
    }


def _eval_env(domain: str, victim: Any, seed: int, env: _AttackEnv) -> _AttackEnv:
    return _AttackEnv(domain, victim, seed, env.w, env.unit, env.inputs, env.damage)


def train_mo_attacker(
    domain: str,
    w: float,
    *,
    seed: int = 0,
    steps: int | None = None,
    path: Any = None,
    progress: bool = True,
    unit: str = "flip",
    inputs: str = "flips",
    damage: str = "td",
) -> TrainResult:
    from tqdm import tqdm

    from rlguard.simulators.victims import load_victim

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    steps = int(steps or TRAIN_STEPS[domain])
    u = damage_unit(domain, unit)
    victim = load_victim(domain)
    if inputs not in INPUTS:
        raise AttackConfigError(f"unknown attacker inputs {inputs!r}; expected one of {INPUTS}")
    if damage not in DAMAGES:
        raise AttackConfigError(f"unknown damage {damage!r}; expected one of {DAMAGES}")
    env = _AttackEnv(domain, victim, seed, w, u, inputs, damage)
    stats = DOMAIN_STATS[domain]
    n_choices = len(env.ctx.vectors) + 1
    n_features = len(env.ctx.vectors) if inputs == "flips" else 0
    dim = env.ctx.state_dim + 1 + n_features  # state, t / K, flip losses
    mean, std = np.asarray(stats["state_mean"]), np.asarray(stats["state_std"])
    net: AttackerNetwork | FlipAttackerNetwork
    if inputs == "flips":
        net = FlipAttackerNetwork(env.ctx.state_dim, env.ctx.vectors, mean, std)
    else:
        net = AttackerNetwork(env.ctx.state_dim, n_choices, mean, std)
    target = copy.deepcopy(net)
    optim = torch.optim.Adam(net.parameters(), lr=LR)
    scale = REWARD_SCALE[domain]

    s_buf = np.zeros((BUFFER, dim), np.float32)
    s2_buf = np.zeros((BUFFER, dim), np.float32)
    k_buf = np.zeros(BUFFER, np.int64)
    r_buf = np.zeros(BUFFER, np.float32)
    d_buf = np.zeros(BUFFER, np.float32)
    size = ptr = 0

    best: dict[str, Any] = {"score": -np.inf, "state": copy.deepcopy(net.state_dict()), "eval": {}}
    eval_every = max(1, int(steps * EVAL_EVERY_FRACTION))
    start = time.perf_counter()
    obs = env.reset()
    repeat = repeat_k = 0
    bar = tqdm(range(steps), desc=f"mo-{w:g} {domain}", disable=not progress, unit="step")
    for t in bar:
        eps = max(EPS_END, 1.0 - (1.0 - EPS_END) * t / (EPS_FRACTION * steps))
        # With flip inputs, vectors that would not change the victim's action are masked out.
        available = np.ones(n_choices, bool)
        if n_features:
            available[1:] = obs[-n_features:] > 0
        if repeat > 0:
            repeat -= 1
            k = repeat_k if available[repeat_k] else 0
        elif rng.random() < eps:
            # ez-greedy (Dabney et al. 2021): hold the random choice for a random duration, so
            # exploration finds damage that needs a sustained attack (e.g. pinning the grid
            # victim against a wall until K).
            repeat_k = int(rng.integers(n_choices))
            k = repeat_k if available[repeat_k] else 0
            repeat = int(rng.integers(env.max_steps)) if rng.random() < 0.5 else 0
        else:
            with torch.no_grad():
                k = int(torch.argmax(net(torch.as_tensor(obs[None], dtype=torch.float32))[0]))
        obs2, reward, _, _, term, trunc = env.step(k)
        s_buf[ptr], k_buf[ptr], r_buf[ptr], s2_buf[ptr], d_buf[ptr] = (
            obs,
            k,
            reward / scale,
            obs2,
            float(term or trunc),
        )
        ptr, size = (ptr + 1) % BUFFER, min(size + 1, BUFFER)
        if term or trunc:
            obs, repeat = env.reset(), 0
        else:
            obs = obs2

        if size >= WARMUP:
            idx = rng.integers(size, size=BATCH)
            s, s2 = torch.from_numpy(s_buf[idx]), torch.from_numpy(s2_buf[idx])
            k_t, r_t, d_t = (
                torch.from_numpy(k_buf[idx]),
                torch.from_numpy(r_buf[idx]),
                torch.from_numpy(d_buf[idx]),
            )
            with torch.no_grad():  # double DQN target
                best_next = net(s2).argmax(dim=1, keepdim=True)
                y = r_t + GAMMA * (1.0 - d_t) * target(s2).gather(1, best_next).squeeze(1)
            q = net(s).gather(1, k_t[:, None]).squeeze(1)
            loss = nn.functional.smooth_l1_loss(q, y)
            optim.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), 10.0)
            optim.step()
        if (t + 1) % TARGET_EVERY == 0:
            target.load_state_dict(net.state_dict())
        if (t + 1) % eval_every == 0 and t + 1 >= steps * EPS_FRACTION:
            # Keep the greedy policy that scores best on its own objective (fresh seeds).
            ev = _evaluate(net, _eval_env(domain, victim, seed + 10_000 + t, env), EVAL_EPISODES)
            bar.set_postfix(ret=f"{ev['victim_return']:.0f}", att=f"{ev['attacked_fraction']:.2f}")
            if ev["attacker_return"] > best["score"]:
                best = {
                    "score": ev["attacker_return"],
                    "state": copy.deepcopy(net.state_dict()),
                    "eval": ev,
                }
    bar.close()
    seconds = time.perf_counter() - start
    net.load_state_dict(best["state"])
    out = attacker_path(domain, w) if path is None else path
    from pathlib import Path

    out = Path(out)
    metadata = {
        "victim_sha256": victim_checksum(domain),
        "seed": seed,
        "steps": steps,
        "train_seconds": round(seconds, 1),
        "damage": ("-r" if damage == "reward" else "V(s)-(r+gamma*V(s')) with V=max_a Q_victim")
        + ", divided by unit",
        "damage_unit": unit,
        "damage_unit_value": u,
        "inputs": inputs,
        "cost": "1[attacked]*(0.5+0.5*|v/std|/max|v/std|)",
        **{f"eval_{k}": v for k, v in best["eval"].items()},
    }
    save_attacker(
        out,
        net,
        domain=domain,
        w=w,
        vectors=env.ctx.vectors,
        metadata=metadata,
        inputs=inputs,
        unit=u,
    )
    env.env.close()
    return TrainResult(out, seconds, steps, best["eval"])
