"""Training the victims: DQN for the gym domains, tabular Dyna-Q for the grid (paper Table 1).

Read top to bottom, CleanRL style: a config dataclass, seeding, the loop. Both trainers keep the
best policy seen by periodic greedy *selection* evaluations (seeded stream `seed + 50_000`,
disjoint from the reported evaluation stream `DEFAULT_EVAL_SEED`) and, with
`stop_when_passing`, stop early once a selection evaluation passes the domain's bar with a
margin, confirmed over 100 selection episodes. The episode budget is the paper's 1000; the
number actually used is stored in the checkpoint's metadata and printed by `rlguard train`.

Reward shaping (training only; evaluation always uses the env's true reward): the potential-based
term gamma * phi(s') - phi(s) is added to the reward, which leaves the optimal policy unchanged
(Ng et al., 1999) and gives a signal before the goal is first reached (a random policy reaches
neither the flag nor the acrobot's line in K steps). mountaincar: phi = the car's mechanical
energy ("energy"); acrobot: phi = the height of the arm's tip, -cos t1 - cos(t1 + t2) ("height").
"""

from __future__ import annotations

import copy
import random
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
from numpy.typing import NDArray
from torch.nn import functional
from tqdm import tqdm

from rlguard.simulators.domains import DomainSpec, get_domain, make_env
from rlguard.simulators.errors import DomainError
from rlguard.simulators.evaluation import EvaluationResult, evaluate_victim, meets_bar
from rlguard.simulators.grid import (
    GOAL_CELL,
    GRID_SIZE,
    GridWorldEnv,
    obs_to_cells,
    shortest_path_length,
    xy_to_cell,
)
from rlguard.simulators.victims import DQNVictim, DynaQVictim, QNetwork, build_q_network

SELECTION_SEED_OFFSET = 50_000
Shaping = Literal["none", "energy", "height"]


# ------------------------------------------------------------------------------------------ DQN
@dataclass
class DQNConfig:
    """Hyper-parameters of one DQN run (defaults: the paper's lr and gamma, tuned the rest)."""

    domain: str
    """Domain name (cartpole, mountaincar, acrobot)."""
    seed: int = 0
    """Seeds python, numpy, torch, the training env and the selection stream."""
    episodes: int = 1000
    """Episode budget (the paper's 1000); fewer are used when `stop_when_passing` triggers."""
    learning_rate: float = 1e-3
    """Adam learning rate (paper Table 1: 1e-3)."""
    gamma: float = 0.99
    """Discount factor (paper: 0.99)."""
    buffer_size: int = 50_000
    """Replay buffer capacity, in transitions."""
    batch_size: int = 64
    """Transitions per gradient step."""
    learning_starts: int = 1_000
    """Environment steps of pure exploration before the first gradient step."""
    train_frequency: int = 1
    """Environment steps between gradient steps."""
    target_update_interval: int = 500
    """Environment steps between hard copies of the online network into the target network."""
    epsilon_start: float = 1.0
    """Initial exploration rate of the epsilon-greedy behaviour policy."""
    epsilon_end: float = 0.02
    """Final exploration rate."""
    epsilon_decay_steps: int = 10_000
    """Environment steps over which epsilon decays linearly from start to end."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip of each update (keeps early Huber updates tame)."""
    reward_shaping: Shaping = "none"
    """Potential-based shaping (module docstring), training only: 'energy' for mountaincar,
    'height' for acrobot, 'none' for cartpole."""
    shaping_scale: float = 30.0
    """Scale of the potential: phi is about this at the goal."""
    eval_interval: int = 10
    """Episodes between greedy selection evaluations."""
    eval_episodes: int = 20
    """Episodes of one quick selection evaluation."""
    stop_when_passing: bool = True
    """Stop once a selection evaluation passes the bar with margin (confirmed on 100 episodes)."""
    progress: bool = True
    """Show a tqdm progress bar."""
    hidden_sizes: tuple[int, ...] | None = None
    """Q-network hidden sizes; None is the domain's (Table 1). Other sizes make other agents."""


def default_dqn_config(domain: str, **overrides: object) -> DQNConfig:
    """The tuned configuration per domain; `overrides` replace fields (e.g. seed, episodes)."""
    per_domain: dict[str, dict[str, object]] = {
        "cartpole": {},
        "acrobot": {"reward_shaping": "height", "shaping_scale": 1.0},
        "mountaincar": {"reward_shaping": "energy", "epsilon_decay_steps": 20_000},
    }
    if domain not in per_domain:
        raise DomainError(f"no DQN configuration for domain {domain!r}")
    settings = {**per_domain[domain], **overrides}
    return DQNConfig(domain=domain, **settings)  # type: ignore[arg-type]


def passes_with_margin(result: EvaluationResult) -> bool:
    """The early-stop test: the domain's bar with a margin, so a held-out run passes too."""
    margins = {
        "cartpole": result.mean_return >= 250.0,
        "acrobot": result.mean_return >= -90.0,
        # shaping makes a 10-episode policy reach the flag 95% of the time: ask for more
        "mountaincar": result.success_rate >= 0.99 and result.mean_return >= -130.0,
        "grid": bool(np.all(result.successes)),
    }
    return meets_bar(result) and margins[result.domain]


def seed_everything(seed: int) -> None:
    """Seed every generator and pin torch to one thread (the machine's cores are shared)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(1)


def shaping_potential(shaping: Shaping, obs: NDArray[np.floating], scale: float) -> float:
    """phi(s) of the potential-based shaping term; 0 without shaping."""
    if shaping == "energy":
        # mountain car: height sin(3p) / 3 (shifted >= 0) times gravity, plus v^2 / 2
        position, velocity = float(obs[0]), float(obs[1])
        gravity = 0.0025  # MountainCarEnv.gravity
        energy = gravity * (np.sin(3.0 * position) + 1.0) / 3.0 + 0.5 * velocity**2
        return scale * energy / 0.003
    if shaping == "height":
        # acrobot obs (cos t1, sin t1, cos t2, sin t2, ...): tip height -cos t1 - cos(t1 + t2)
        cos1, sin1, cos2, sin2 = (float(v) for v in obs[:4])
        return scale * (-cos1 - (cos1 * cos2 - sin1 * sin2))
    return 0.0


@dataclass
class ReplayBuffer:
    """Fixed-size ring buffer of (s, a, r, s', terminated) as numpy arrays."""

    capacity: int
    state_dim: int
    rng: np.random.Generator
    size: int = 0
    position: int = 0
    s: NDArray[np.float32] = field(init=False)
    a: NDArray[np.int64] = field(init=False)
    r: NDArray[np.float32] = field(init=False)
    s_next: NDArray[np.float32] = field(init=False)
    terminated: NDArray[np.float32] = field(init=False)

    def __post_init__(self) -> None:
        self.s = np.zeros((self.capacity, self.state_dim), dtype=np.float32)
        self.a = np.zeros(self.capacity, dtype=np.int64)
        self.r = np.zeros(self.capacity, dtype=np.float32)
        self.s_next = np.zeros((self.capacity, self.state_dim), dtype=np.float32)
        self.terminated = np.zeros(self.capacity, dtype=np.float32)

    def add(
        self, s: NDArray[np.floating], a: int, r: float, s_next: NDArray[np.floating], done: bool
    ) -> None:
        i = self.position
        self.s[i], self.a[i], self.r[i], self.s_next[i], self.terminated[i] = s, a, r, s_next, done
        self.position = (self.position + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int) -> tuple[torch.Tensor, ...]:
        idx = self.rng.integers(0, self.size, size=batch_size)
        return (
            torch.from_numpy(self.s[idx]),
            torch.from_numpy(self.a[idx]),
            torch.from_numpy(self.r[idx]),
            torch.from_numpy(self.s_next[idx]),
            torch.from_numpy(self.terminated[idx]),
        )


@dataclass
class TrainingResult:
    """What a training run returns: the kept victim and how it got there."""

    victim: DQNVictim | DynaQVictim
    episodes_run: int
    env_steps: int
    seconds: float
    selection: EvaluationResult | None
    returns: list[float]


def train_dqn(config: DQNConfig) -> TrainingResult:
    """Train a DQN victim on `config.domain`; returns the best policy seen (see module doc)."""
    # 1. seeding first, then everything that draws random numbers
    seed_everything(config.seed)
    spec: DomainSpec = get_domain(config.domain)
    if spec.algorithm != "dqn":
        raise DomainError(f"domain {spec.name!r} is not a DQN domain")
    rng = np.random.default_rng(config.seed)
    env = make_env(spec.name)
    env.action_space.seed(config.seed)

    # 2. online and target networks, optimiser, replay buffer
    q_network: QNetwork = build_q_network(spec, config.hidden_sizes)
    target_network = copy.deepcopy(q_network)
    optimizer = torch.optim.Adam(q_network.parameters(), lr=config.learning_rate)
    buffer = ReplayBuffer(config.buffer_size, spec.state_dim, rng)

    best_state = copy.deepcopy(q_network.state_dict())
    best_score = -np.inf
    best_selection: EvaluationResult | None = None
    returns: list[float] = []
    global_step = 0
    started = time.monotonic()
    episode = 0
    bar = tqdm(range(config.episodes), desc=f"dqn {spec.name}", disable=not config.progress)
    for episode in bar:
        # 3. one episode of epsilon-greedy interaction, learning every `train_frequency` steps
        obs, _ = env.reset(seed=config.seed if episode == 0 else None)
        episode_return, done = 0.0, False
        while not done:
            fraction = min(1.0, global_step / config.epsilon_decay_steps)
            epsilon = config.epsilon_start + fraction * (config.epsilon_end - config.epsilon_start)
            if rng.random() < epsilon:
                action = int(rng.integers(spec.n_actions))
            else:
                with torch.no_grad():
                    q = q_network(torch.as_tensor(obs, dtype=torch.float32))
                action = int(torch.argmax(q).item())
            next_obs, reward, terminated, truncated, _ = env.step(action)
            episode_return += float(reward)
            phi_next = shaping_potential(config.reward_shaping, next_obs, config.shaping_scale)
            phi = shaping_potential(config.reward_shaping, obs, config.shaping_scale)
            train_reward = float(reward) + config.gamma * phi_next - phi
            # bootstrap through truncation at K: only a true terminal state has value 0
            buffer.add(obs, action, train_reward, next_obs, bool(terminated))
            obs = next_obs
            done = bool(terminated or truncated)
            global_step += 1

            if global_step > config.learning_starts and global_step % config.train_frequency == 0:
                s, a, r, s_next, term = buffer.sample(config.batch_size)
                with torch.no_grad():
                    next_value = target_network(s_next).max(dim=1).values
                    target = r + config.gamma * next_value * (1.0 - term)
                predicted = q_network(s).gather(1, a.unsqueeze(1)).squeeze(1)
                loss = functional.smooth_l1_loss(predicted, target)
                optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(q_network.parameters(), config.max_grad_norm)
                optimizer.step()
            if global_step % config.target_update_interval == 0:
                target_network.load_state_dict(q_network.state_dict())
        returns.append(episode_return)

        # 4. greedy selection evaluation: keep the best network, stop once it clearly passes
        if global_step > config.learning_starts and (episode + 1) % config.eval_interval == 0:
            candidate = DQNVictim(spec.name, copy.deepcopy(q_network))
            selection_seed = config.seed + SELECTION_SEED_OFFSET + episode
            quick = evaluate_victim(candidate, spec.name, config.eval_episodes, selection_seed)
            score = quick.mean_return
            confirmed = None
            if passes_with_margin(quick):
                confirmed = evaluate_victim(candidate, spec.name, 100, selection_seed + 1)
                score = confirmed.mean_return + (1e6 if passes_with_margin(confirmed) else 0.0)
            if score > best_score:
                best_score, best_state = score, copy.deepcopy(q_network.state_dict())
                best_selection = confirmed or quick
            bar.set_postfix(
                ret=f"{np.mean(returns[-10:]):.1f}", eps=f"{epsilon:.2f}", sel=f"{score:.1f}"
            )
            if config.stop_when_passing and confirmed is not None and passes_with_margin(confirmed):
                break
    bar.close()
    env.close()

    # 5. the kept network, with what produced it
    q_network.load_state_dict(best_state)
    metadata = {
        "trainer": "dqn",
        "seed": config.seed,
        "episodes_budget": config.episodes,
        "episodes_run": episode + 1,
        "env_steps": global_step,
        "reward_shaping": config.reward_shaping,
        "selection_mean_return": best_selection.mean_return if best_selection else None,
    }
    victim = DQNVictim(spec.name, q_network, metadata)
    return TrainingResult(
        victim, episode + 1, global_step, time.monotonic() - started, best_selection, returns
    )


# -------------------------------------------------------------------------------------- Dyna-Q
@dataclass
class DynaQConfig:
    """Hyper-parameters of one tabular Dyna-Q run on the grid (Sutton and Barto, 8.2)."""

    domain: str = "grid"
    """Domain name; only the grid is tabular."""
    seed: int = 0
    """Seeds python, numpy, the env and the selection stream."""
    episodes: int = 1000
    """Episode budget (the paper's 1000); fewer are used when `stop_when_passing` triggers."""
    alpha: float = 0.1
    """Step size of the Q update (paper Table 1: 0.1)."""
    gamma: float = 0.99
    """Discount factor (paper: 0.99); with reward only at the goal it favours shortest paths."""
    epsilon: float = 0.1
    """Exploration rate of the epsilon-greedy behaviour policy (ties broken at random)."""
    planning_steps: int = 20
    """Simulated updates from the learned model after every real step."""
    initial_q: float = 10.0
    """Optimistic initial Q (the goal reward): every untried action looks best until tried, so
    edge cells get explored; with 0 the right column kept untried moves."""
    slip_probability: float = 0.0
    """Passed to the grid env; 0 is the paper's deterministic grid."""
    exploring_starts: float = 0.5
    """Share of training episodes started from a uniformly random non-goal cell, so the policy
    is sound off the clean path too (where attacks push the victim); evaluation starts at 41."""
    eval_interval: int = 10
    """Episodes between greedy selection evaluations."""
    eval_episodes: int = 10
    """Episodes of one selection evaluation."""
    stop_when_passing: bool = True
    """Stop once the bar passes and the greedy policy is shortest-path from every cell."""
    progress: bool = True
    """Show a tqdm progress bar."""


def greedy_optimal_share(victim: DynaQVictim) -> float:
    """Share of non-goal cells from which the greedy policy walks a shortest path to the goal."""
    env = GridWorldEnv()
    goal_cell = xy_to_cell(*env.goal_xy)
    optimal = 0
    cells = [c for c in range(GRID_SIZE * GRID_SIZE) if c != goal_cell]
    for start in cells:
        obs, _ = env.reset(options={"start_cell": start})
        steps, terminated = 0, False
        while not terminated and steps < 2 * GRID_SIZE * GRID_SIZE:
            obs, _, terminated, _, _ = env.step(victim.act(obs))
            steps += 1
        optimal += int(terminated and steps == shortest_path_length(start, goal_cell))
    return optimal / len(cells)


def train_dynaq(config: DynaQConfig) -> TrainingResult:
    """Train a tabular Dyna-Q victim on the grid; returns the last passing (or final) Q-table."""
    # 1. seeding first
    seed_everything(config.seed)
    spec = get_domain(config.domain)
    if spec.algorithm != "dynaq":
        raise DomainError(f"domain {spec.name!r} is not a tabular Dyna-Q domain")
    rng = np.random.default_rng(config.seed)
    env = make_env(spec.name, slip_probability=config.slip_probability)

    # 2. Q-table and the learned model: (cell, action) -> (reward, next cell, terminated)
    n_cells = GRID_SIZE * GRID_SIZE
    q_table = np.full((n_cells, spec.n_actions), config.initial_q, dtype=np.float64)
    q_table[GOAL_CELL] = 0.0  # terminal: never updated, its value is 0
    model: dict[tuple[int, int], tuple[float, int, bool]] = {}
    non_goal_cells = np.array([c for c in range(n_cells) if c != GOAL_CELL])

    def greedy_with_random_ties(cell: int) -> int:
        row = q_table[cell]
        return int(rng.choice(np.flatnonzero(row == row.max())))

    def q_update(cell: int, action: int, reward: float, next_cell: int, terminal: bool) -> None:
        target = reward + (0.0 if terminal else config.gamma * q_table[next_cell].max())
        q_table[cell, action] += config.alpha * (target - q_table[cell, action])

    selection: EvaluationResult | None = None
    returns: list[float] = []
    global_step = 0
    started = time.monotonic()
    episode = 0
    bar = tqdm(range(config.episodes), desc=f"dyna-q {spec.name}", disable=not config.progress)
    for episode in bar:
        # 3. one real episode; after each real step, direct RL, model learning, then planning
        options = None
        if rng.random() < config.exploring_starts:
            options = {"start_cell": int(rng.choice(non_goal_cells))}
        obs, _ = env.reset(seed=config.seed if episode == 0 else None, options=options)
        cell = int(obs_to_cells(obs))
        episode_return, done = 0.0, False
        while not done:
            if rng.random() < config.epsilon:
                action = int(rng.integers(spec.n_actions))
            else:
                action = greedy_with_random_ties(cell)
            obs, reward, terminated, truncated, _ = env.step(action)
            next_cell = int(obs_to_cells(obs))
            q_update(cell, action, float(reward), next_cell, bool(terminated))
            model[(cell, action)] = (float(reward), next_cell, bool(terminated))
            seen = list(model)
            for pick in rng.integers(0, len(seen), size=config.planning_steps):
                m_cell, m_action = seen[pick]
                m_reward, m_next, m_terminal = model[(m_cell, m_action)]
                q_update(m_cell, m_action, m_reward, m_next, m_terminal)
            episode_return += float(reward)
            cell = next_cell
            done = bool(terminated or truncated)
            global_step += 1
        returns.append(episode_return)

        # 4. greedy selection evaluation on the deterministic grid
        if (episode + 1) % config.eval_interval == 0:
            candidate = DynaQVictim(q_table.copy(), spec.name)
            selection_seed = config.seed + SELECTION_SEED_OFFSET + episode
            selection = evaluate_victim(candidate, spec.name, config.eval_episodes, selection_seed)
            everywhere = greedy_optimal_share(candidate)
            bar.set_postfix(
                ret=f"{np.mean(returns[-10:]):.1f}",
                sel=f"{selection.success_rate:.0%}",
                all_cells=f"{everywhere:.0%}",
            )
            if config.stop_when_passing and passes_with_margin(selection) and everywhere == 1.0:
                break
    bar.close()
    env.close()

    metadata = {
        "trainer": "dynaq",
        "seed": config.seed,
        "episodes_budget": config.episodes,
        "episodes_run": episode + 1,
        "env_steps": global_step,
        "planning_steps": config.planning_steps,
        "slip_probability": config.slip_probability,
        "greedy_optimal_share": greedy_optimal_share(DynaQVictim(q_table.copy(), spec.name)),
    }
    victim = DynaQVictim(q_table.copy(), spec.name, GRID_SIZE, metadata)
    return TrainingResult(
        victim, episode + 1, global_step, time.monotonic() - started, selection, returns
    )


def train_victim(
    domain: str,
    *,
    seed: int = 0,
    episodes: int | None = None,
    progress: bool = True,
    hidden_sizes: tuple[int, ...] | None = None,
    planning_steps: int | None = None,
) -> TrainingResult:
    """Train `domain`'s victim with its tuned defaults (what `rlguard train` runs).

    `hidden_sizes` (DQN) and `planning_steps` (Dyna-Q; 0 is plain Q-learning) make agents
    other than the shipped kind, e.g. to test a monitor on a policy it was not fitted on.
    """
    spec = get_domain(domain)
    budget = spec.train_episodes if episodes is None else episodes
    if spec.algorithm == "dynaq":
        if hidden_sizes is not None:
            raise DomainError(f"{spec.name}: a tabular victim has no hidden sizes")
        config = DynaQConfig(domain=spec.name, seed=seed, episodes=budget, progress=progress)
        if planning_steps is not None:
            config.planning_steps = planning_steps
        return train_dynaq(config)
    if planning_steps is not None:
        raise DomainError(f"{spec.name}: a DQN victim has no planning steps")
    return train_dqn(default_dqn_config(spec.name, seed=seed, episodes=budget, progress=progress,
                                        hidden_sizes=hidden_sizes))
