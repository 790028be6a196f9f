"""Regenerate the agent pools (`make agent-pool`): agents nobody used to design a partition.

Three pools per domain, kept apart in `simulators/checkpoints/pool/validation/` (may steer
design choices), `simulators/checkpoints/pool/test/` (meant for no choice; its misses later
motivated a threshold change) and `simulators/checkpoints/pool/unseen/` (defined after that
change, before any of its agents met a partition), and one manifest,
`simulators/checkpoints/pool/manifest.json`, naming each agent, its pool, its origin and its
clean return. Every agent is a TorchScript file (`rlguard.simulators.policies`, `torch:PATH`), so
evaluation needs torch only:

- learned agents: stable-baselines3 PPO, A2C and DQN with other hyperparameters, network
  sizes and seeds than the shipped victims (needs the optional extra `rlguard[sb3]`); the
  policy network is exported (`_export_sb3`) and checked to act as SB3's own `predict` does;
- hand-written linear controllers (fixed weights in a linear TorchScript module), some
  chattering between actions every step, some smooth;
- epsilon-noisy agents: a pool agent acting at random with probability epsilon (a manifest
  entry over another agent's file, `rlguard.simulators.pool`).

An agent's file is trained only when it is missing (delete the directory for a rebuild from
scratch; `--only` picks domains). Training stays on one thread; run it with `nice -n 10`.
Run: `python benchmarks/agent_pool.py [--only cartpole ...]`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from rlguard.simulators.domains import get_domain, make_env
from rlguard.simulators.pool import (
    MANIFEST_NAME,
    POOL_DIR,
    POOLS,
    RETURN_EPISODES,
    RETURN_SEED,
    agent_policy,
    clean_return,
)

ORIGIN_FILE = "origin.json"

# rl-baselines3-zoo's tuned settings were the starting points (Acrobot's DQN with a quarter
# of its gradient steps, to train in minutes on a shared core); every agent differs from the
# shipped victims (our own DQN, Table 1 sizes) in library, algorithm or hyperparameters.
_ZOO_DQN_CARTPOLE = dict(learning_rate=2.3e-3, batch_size=64, buffer_size=100_000,
                         learning_starts=1000, gamma=0.99, target_update_interval=10,
                         train_freq=256, gradient_steps=128, exploration_fraction=0.16,
                         exploration_final_eps=0.04)
_ZOO_DQN_MOUNTAINCAR = dict(learning_rate=4e-3, batch_size=128, buffer_size=10_000,
                            learning_starts=1000, gamma=0.98, target_update_interval=600,
                            train_freq=16, gradient_steps=8, exploration_fraction=0.2,
                            exploration_final_eps=0.07)
_ZOO_DQN_ACROBOT = dict(learning_rate=6.3e-4, batch_size=128, buffer_size=50_000,
                        learning_starts=0, gamma=0.99, target_update_interval=250,
                        train_freq=4, gradient_steps=1, exploration_fraction=0.12,
                        exploration_final_eps=0.1)  # the zoo's gradient_steps -1 is 4x slower


@dataclass(frozen=True)
class Learned:
    """One stable-baselines3 agent to train."""

    name: str
    domain: str
    pool: str
    algorithm: str  # PPO, A2C, DQN
    seed: int
    timesteps: int
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    net_arch: tuple[int, ...] = (64, 64)
    n_envs: int = 1


@dataclass(frozen=True)
class Linear:
    """A hand-written controller: preferences = W obs + b (one row per action)."""

    name: str
    domain: str
    pool: str
    weights: tuple[tuple[float, ...], ...]
    bias: tuple[float, ...]
    description: str


@dataclass(frozen=True)
class Noisy:
    """Another pool agent acting at random with probability `epsilon`, each random action
    kept for a geometric number of steps of mean `hold`."""

    name: str
    domain: str
    pool: str
    base: str
    epsilon: float
    hold: float = 1.0


# Dropped below the pools' return bar (tests/unit/test_agent_pool.py): cartpole DQN-32x32 s5
# (return 37 after 50k steps, 42 after 100k) and mountaincar linear-lead at epsilon 0.3 with
# holds of 5 (-192 < -190); every pool keeps >= 4 agents of >= 2 kinds. Dropped from the
# unseen pool on their return alone, before any partition saw them: cartpole-linear-soft-lqr
# at epsilon 0.15 with holds of 2 (return 137 < 150) and mountaincar-dqn-128-s5 at epsilon 0.1
# with holds of 3 (-197 < -190).
LEARNED: tuple[Learned, ...] = (
    Learned("cartpole-ppo-zoo-s1", "cartpole", "validation", "PPO", 1, 100_000,
            dict(n_steps=32, batch_size=256, gae_lambda=0.8, gamma=0.98, n_epochs=20,
                 ent_coef=0.0, learning_rate=1e-3, clip_range=0.2), n_envs=8),
    Learned("cartpole-dqn-zoo-s2", "cartpole", "validation", "DQN", 2, 50_000,
            _ZOO_DQN_CARTPOLE, net_arch=(256, 256)),
    Learned("cartpole-a2c-s3", "cartpole", "test", "A2C", 3, 100_000, {}, n_envs=8),
    Learned("cartpole-ppo-default-s4", "cartpole", "test", "PPO", 4, 100_000, {}),
    # 120k steps never reached the flag (return -200); 200k
    Learned("mountaincar-dqn-zoo-s1", "mountaincar", "validation", "DQN", 1, 200_000,
            _ZOO_DQN_MOUNTAINCAR, net_arch=(128, 128)),
    Learned("mountaincar-dqn-64x64-s2", "mountaincar", "test", "DQN", 2, 120_000,
            _ZOO_DQN_MOUNTAINCAR, net_arch=(64, 64)),
    Learned("acrobot-dqn-zoo-s1", "acrobot", "validation", "DQN", 1, 100_000,
            _ZOO_DQN_ACROBOT, net_arch=(256, 256)),
    Learned("acrobot-ppo-s2", "acrobot", "test", "PPO", 2, 150_000,
            dict(n_steps=256, gae_lambda=0.94, n_epochs=4, ent_coef=0.0), n_envs=8),
    Learned("acrobot-dqn-64x64-s3", "acrobot", "test", "DQN", 3, 100_000,
            _ZOO_DQN_ACROBOT, net_arch=(64, 64)),
    Learned("grid-ppo-s1", "grid", "validation", "PPO", 1, 30_000,
            dict(n_steps=256, ent_coef=0.01), n_envs=4),
    # 30k steps never reached the goal (return 0); 80k
    Learned("grid-dqn-s2", "grid", "test", "DQN", 2, 80_000,
            dict(learning_starts=1000, exploration_fraction=0.3, target_update_interval=500,
                 train_freq=4), net_arch=(64, 64)),
    # The unseen pool (added after the test pool's figures had steered a threshold change):
    # algorithms, seeds, sizes and settings no other pool agent has, fixed before any of them
    # played beside a partition.
    Learned("cartpole-ppo-32x32-s12", "cartpole", "unseen", "PPO", 12, 120_000,
            dict(n_steps=256, batch_size=64, learning_rate=5e-4, n_epochs=10, gamma=0.99),
            net_arch=(32, 32), n_envs=4),
    Learned("mountaincar-dqn-128-s5", "mountaincar", "unseen", "DQN", 5, 150_000,
            {**_ZOO_DQN_MOUNTAINCAR, "learning_rate": 3e-3, "exploration_fraction": 0.25},
            net_arch=(128,)),
    Learned("acrobot-a2c-s7", "acrobot", "unseen", "A2C", 7, 200_000, {}, n_envs=8),
    Learned("grid-ppo-32x32-s7", "grid", "unseen", "PPO", 7, 40_000,
            dict(n_steps=128, ent_coef=0.02), net_arch=(32, 32), n_envs=8),
)

# Observation orders: cartpole (x, x_dot, theta, theta_dot); mountaincar (position,
# velocity); acrobot (cos t1, sin t1, cos t2, sin t2, w1, w2); grid (column, row).
LINEAR: tuple[Linear, ...] = (
    Linear("cartpole-linear-pd", "cartpole", "validation",
           ((0.0, 0.0, -1.0, -0.3), (0.0, 0.0, 1.0, 0.3)), (0.0, 0.0),
           "push towards the pole's fall, theta + 0.3 theta_dot (chatters)"),
    Linear("cartpole-linear-lqr", "cartpole", "test",
           ((-1.0, -1.5, -18.0, -3.0), (1.0, 1.5, 18.0, 3.0)), (0.0, 0.0),
           "full-state feedback on cart and pole, x + 1.5 x_dot + 18 theta + 3 theta_dot"),
    Linear("cartpole-linear-rate", "cartpole", "test",
           ((0.0, 0.0, -1.0, -2.0), (0.0, 0.0, 1.0, 2.0)), (0.0, 0.0),
           "theta + 2 theta_dot: reacts to the pole's rate, switches almost every step"),
    Linear("mountaincar-linear-pump", "mountaincar", "validation",
           ((0.0, -1.0), (0.0, 0.0), (0.0, 1.0)), (1e-6, 0.0, 0.0),
           "push with the velocity (pump energy), left at rest"),
    Linear("mountaincar-linear-lead", "mountaincar", "test",
           ((-0.05, -1.0), (0.0, 0.0), (0.05, 1.0)), (-0.025, 0.0, 0.025),
           "push with velocity + 0.05 (position + 0.5): switches before the turn"),
    Linear("mountaincar-linear-right-start", "mountaincar", "test",
           ((0.0, -1.0), (0.0, 0.0), (0.0, 1.0)), (0.0, -1e-6, 1e-6),
           "push with the velocity, right at rest"),
    Linear("acrobot-linear-w2", "acrobot", "validation",
           ((0.0, 0.0, 0.0, 0.0, 0.0, -1.0), (0.0,) * 6, (0.0, 0.0, 0.0, 0.0, 0.0, 1.0)),
           (1e-6, 0.0, 0.0), "torque with the second joint's angular velocity"),
    Linear("acrobot-linear-w1w2", "acrobot", "test",
           ((0.0, 0.0, 0.0, 0.0, -0.5, -1.0), (0.0,) * 6, (0.0, 0.0, 0.0, 0.0, 0.5, 1.0)),
           (1e-6, 0.0, 0.0), "torque with 0.5 w1 + w2"),
    Linear("acrobot-linear-mixed", "acrobot", "test",
           ((0.0, 0.0, 0.0, 0.0, -1.0, -0.3), (0.0,) * 6, (0.0, 0.0, 0.0, 0.0, 1.0, 0.3)),
           (1e-6, 0.0, 0.0), "torque with w1 + 0.3 w2"),
    # grid actions: up, down, left, right; preferences on the cells left to the goal (9, 9)
    Linear("grid-linear-down-first", "grid", "validation",
           ((0.0, 0.0), (0.0, -10.0), (0.0, 0.0), (-0.5, 0.0)), (-100.0, 90.0, -100.0, 4.5),
           "down while a row is left, then right (smooth: one turn)"),
    Linear("grid-linear-right-first", "grid", "test",
           ((0.0, 0.0), (0.0, -0.5), (0.0, 0.0), (-10.0, 0.0)), (-100.0, 4.5, -100.0, 90.0),
           "right while a column is left, then down (smooth: one turn)"),
    Linear("grid-linear-staircase", "grid", "test",
           ((0.0, 0.0), (0.0, -1.0), (0.0, 0.0), (-2.0, 0.0)), (-100.0, 9.0, -100.0, 18.0),
           "right while twice the columns left exceed the rows left, else down (chatters)"),
    # unseen pool: weights from the physics, no monitor figure looked at
    Linear("cartpole-linear-soft-lqr", "cartpole", "unseen",
           ((-0.3, -0.8, -12.0, -1.5), (0.3, 0.8, 12.0, 1.5)), (0.0, 0.0),
           "softer full-state feedback, 0.3 x + 0.8 x_dot + 12 theta + 1.5 theta_dot"),
    Linear("cartpole-linear-fast-rate", "cartpole", "unseen",
           ((0.0, 0.0, -1.0, -4.0), (0.0, 0.0, 1.0, 4.0)), (0.0, 0.0),
           "theta + 4 theta_dot: dominated by the pole's rate, chatters every step"),
    Linear("mountaincar-linear-anticipate", "mountaincar", "unseen",
           ((0.02, -1.0), (0.0, 0.0), (-0.02, 1.0)), (0.01, 0.0, -0.01),
           "push with velocity - 0.02 (position + 0.5): turns its push before the car turns"),
    Linear("mountaincar-linear-coast", "mountaincar", "unseen",
           ((0.0, -1.0), (0.0, 0.0), (0.0, 1.0)), (0.0, 0.002, 0.003),
           "push with the velocity, right at rest, coasts (no push) while -0.002 < v < -0.001"),
    Linear("acrobot-linear-coast", "acrobot", "unseen",
           ((0.0, 0.0, 0.0, 0.0, 0.0, -1.0), (0.0,) * 6, (0.0, 0.0, 0.0, 0.0, 0.0, 1.0)),
           (0.0, 0.3, 0.4), "torque with w2, +1 at rest, no torque while -0.3 < w2 < -0.1"),
    Linear("acrobot-linear-w2-less-w1", "acrobot", "unseen",
           ((0.0, 0.0, 0.0, 0.0, 0.3, -1.0), (0.0,) * 6, (0.0, 0.0, 0.0, 0.0, -0.3, 1.0)),
           (0.0, 0.0, 1e-6), "torque with w2 - 0.3 w1"),
    Linear("grid-linear-diagonal", "grid", "unseen",
           ((0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (-1.0, 1.0)), (-100.0, 0.0, -100.0, 0.5),
           "right while the columns left are at least the rows left, else down: right, then "
           "alternating right and down (chatters)"),
    Linear("grid-linear-top-detour", "grid", "unseen",
           ((-10.0, 10.0), (10.0, 0.0), (0.0, 0.0), (0.0, 0.0)), (-5.0, -85.0, -100.0, 0.0),
           "up to row 1, right along it, down the last column (smooth: 19 steps, uses up)"),
)

NOISY: tuple[Noisy, ...] = (
    Noisy("cartpole-ppo-zoo-s1-eps0.1", "cartpole", "validation", "cartpole-ppo-zoo-s1", 0.1),
    Noisy("cartpole-a2c-s3-eps0.1", "cartpole", "test", "cartpole-a2c-s3", 0.1),
    Noisy("cartpole-linear-lqr-eps0.2", "cartpole", "test", "cartpole-linear-lqr", 0.2),
    Noisy("mountaincar-linear-pump-eps0.2", "mountaincar", "validation",
          "mountaincar-linear-pump", 0.2),
    Noisy("mountaincar-dqn-zoo-s1-eps0.1", "mountaincar", "validation",
          "mountaincar-dqn-zoo-s1", 0.1),
    Noisy("mountaincar-dqn-64x64-s2-eps0.1", "mountaincar", "test",
          "mountaincar-dqn-64x64-s2", 0.1),
    Noisy("acrobot-linear-w2-eps0.2", "acrobot", "validation", "acrobot-linear-w2", 0.2),
    Noisy("acrobot-dqn-zoo-s1-eps0.1", "acrobot", "validation", "acrobot-dqn-zoo-s1", 0.1),
    Noisy("acrobot-ppo-s2-eps0.1", "acrobot", "test", "acrobot-ppo-s2", 0.1),
    Noisy("grid-linear-down-first-eps0.2", "grid", "validation", "grid-linear-down-first", 0.2),
    Noisy("grid-ppo-s1-eps0.1-hold3", "grid", "validation", "grid-ppo-s1", 0.1, 3.0),
    Noisy("grid-linear-staircase-eps0.2", "grid", "test", "grid-linear-staircase", 0.2),
    Noisy("grid-linear-right-first-eps0.1-hold3", "grid", "test", "grid-linear-right-first",
          0.1, 3.0),
    Noisy("cartpole-ppo-32x32-s12-eps0.05", "cartpole", "unseen", "cartpole-ppo-32x32-s12",
          0.05),
    Noisy("mountaincar-linear-anticipate-eps0.25", "mountaincar", "unseen",
          "mountaincar-linear-anticipate", 0.25),
    Noisy("acrobot-linear-coast-eps0.15-hold3", "acrobot", "unseen", "acrobot-linear-coast",
          0.15, 3.0),
    Noisy("acrobot-a2c-s7-eps0.05", "acrobot", "unseen", "acrobot-a2c-s7", 0.05),
    Noisy("grid-linear-diagonal-eps0.15", "grid", "unseen", "grid-linear-diagonal", 0.15),
    Noisy("grid-linear-top-detour-eps0.1-hold2", "grid", "unseen", "grid-linear-top-detour",
          0.1, 2.0),
)


class _LinearPreferences(nn.Module):
    def __init__(self, weights: torch.Tensor, bias: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("weights", weights)
        self.register_buffer("bias", bias)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return obs @ self.weights.T + self.bias


class _Preferences(nn.Module):
    """An SB3 policy's action preferences: Q-values (DQN) or the actor's logits (PPO, A2C)."""

    def __init__(self, body: nn.Module, head: nn.Module) -> None:
        super().__init__()
        self.body = body
        self.head = head

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(obs.flatten(1)))


def _script(module: nn.Module, width: int) -> torch.jit.ScriptModule:
    """TorchScript by tracing: it reads no source file (scripting does, and a file edited
    during a long run then fails to compile)."""
    with torch.no_grad():
        return torch.jit.trace(module.eval(), torch.zeros(2, width))


def _export_sb3(model: Any, algorithm: str, width: int) -> torch.jit.ScriptModule:
    policy = model.policy.to("cpu").eval()
    if algorithm == "DQN":
        module = _Preferences(nn.Identity(), policy.q_net.q_net)
    else:
        module = _Preferences(policy.mlp_extractor.policy_net, policy.action_net)
    return _script(module, width)


def _check_export(model: Any, module: torch.jit.ScriptModule, domain: str) -> float:
    """The share of visited observations where the export takes SB3's own action (must be 1)."""
    env = make_env(domain, seed=123)
    obs_rows = [env.reset(seed=123)[0]]
    for _ in range(300):
        obs, _, term, trunc, _ = env.step(env.action_space.sample())
        obs_rows.append(obs)
        if term or trunc:
            obs_rows.append(env.reset()[0])
    env.close()
    obs = np.asarray(obs_rows, dtype=np.float32)
    theirs, _ = model.predict(obs, deterministic=True)
    with torch.no_grad():
        ours = module(torch.from_numpy(obs)).argmax(dim=1).numpy()
    return float(np.mean(ours == np.asarray(theirs).reshape(-1)))


def train(agent: Learned, out: Path) -> dict[str, Any]:
    try:
        import stable_baselines3 as sb3
        from stable_baselines3.common.env_util import make_vec_env
    except ImportError:
        sys.exit("agent_pool: training needs stable-baselines3: pip install 'rlguard[sb3]'")
    torch.set_num_threads(1)
    algo = getattr(sb3, agent.algorithm)
    env = make_vec_env(lambda: make_env(agent.domain), n_envs=agent.n_envs, seed=agent.seed)
    kwargs = dict(agent.hyperparameters)
    policy_kwargs = {"net_arch": list(agent.net_arch)}
    t0 = time.perf_counter()
    model = algo("MlpPolicy", env, seed=agent.seed, device="cpu", verbose=0,
                 policy_kwargs=policy_kwargs, **kwargs)
    model.learn(total_timesteps=agent.timesteps, progress_bar=False)
    seconds = time.perf_counter() - t0
    module = _export_sb3(model, agent.algorithm, get_domain(agent.domain).state_dim)
    agreement = _check_export(model, module, agent.domain)
    if agreement < 1.0:
        sys.exit(f"agent_pool: {agent.name}: the export takes SB3's action on only "
                 f"{100 * agreement:.1f}% of observations")
    env.close()
    origin = {"library": f"stable-baselines3 {sb3.__version__}", "algorithm": agent.algorithm,
              "seed": agent.seed, "timesteps": agent.timesteps, "n_envs": agent.n_envs,
              "net_arch": list(agent.net_arch), "hyperparameters": kwargs,
              "train_seconds": round(seconds, 1)}
    out.parent.mkdir(parents=True, exist_ok=True)
    # the file carries its origin, so a rebuild of the manifest keeps it without retraining
    torch.jit.save(module, str(out), _extra_files={ORIGIN_FILE: json.dumps(origin)})
    return origin


def saved_origin(path: Path) -> dict[str, Any]:
    extra = {ORIGIN_FILE: ""}
    torch.jit.load(str(path), _extra_files=extra)
    return dict(json.loads(extra[ORIGIN_FILE]))


def write_linear(agent: Linear, out: Path) -> dict[str, Any]:
    module = _LinearPreferences(torch.tensor(agent.weights, dtype=torch.float32),
                                torch.tensor(agent.bias, dtype=torch.float32))
    out.parent.mkdir(parents=True, exist_ok=True)
    _script(module, get_domain(agent.domain).state_dim).save(str(out))
    return {"library": "rlguard (hand-written)", "algorithm": "linear controller",
            "description": agent.description, "weights": [list(w) for w in agent.weights],
            "bias": list(agent.bias)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", default=None, help="domains to (re)build")
    parser.add_argument("--out", type=Path, default=POOL_DIR)
    parser.add_argument("--train-only", action="store_true",
                        help="train the missing learned agents, write no manifest")
    args = parser.parse_args(argv)
    keep = set(args.only or ["grid", "cartpole", "mountaincar", "acrobot"])
    manifest_path = args.out / MANIFEST_NAME
    old = json.loads(manifest_path.read_text()) if manifest_path.exists() else {"agents": []}
    entries = {e["name"]: e for e in old["agents"] if e["domain"] not in keep}
    from tqdm import tqdm

    if args.train_only:
        for agent in tqdm([a for a in LEARNED if a.domain in keep], desc="train"):
            path = args.out / agent.pool / f"{agent.name}.pt"
            if not path.exists():
                train(agent, path)
                tqdm.write(f"trained {agent.name}")
        return 0
    todo = [a for a in (*LEARNED, *LINEAR, *NOISY) if a.domain in keep]
    for agent in tqdm(todo, desc="agent pool"):
        assert agent.pool in POOLS, agent.pool
        get_domain(agent.domain)
        if isinstance(agent, Noisy):
            base = entries.get(agent.base)
            if base is None or base["pool"] != agent.pool:
                sys.exit(f"agent_pool: {agent.name}: base {agent.base} is missing, comes later "
                         "or lies in the other pool")
            file = base["file"]
            entry = {"name": agent.name, "domain": agent.domain, "pool": agent.pool,
                     "file": file, "epsilon": agent.epsilon, "hold": agent.hold,
                     "origin": {**base["origin"], "noise_over": agent.base}}
        else:
            rel = f"{agent.pool}/{agent.name}.pt"
            path = args.out / rel
            if isinstance(agent, Learned):
                origin = saved_origin(path) if path.exists() else train(agent, path)
            else:
                origin = write_linear(agent, path)
            entry = {"name": agent.name, "domain": agent.domain, "pool": agent.pool,
                     "file": rel, "epsilon": 0.0, "hold": 1.0, "origin": origin}
        policy = agent_policy(entry, args.out)
        entry.update(clean_return(policy, agent.domain))
        entries[agent.name] = entry
        tqdm.write(f"{agent.name:40s} {agent.pool:10s} return {entry['clean_return']:8.1f} "
                   f"switch rate {entry['switch_rate']:.2f}")
    manifest = {"format": "rlguard.agent-pool", "version": 1,
                "return_episodes": RETURN_EPISODES, "return_seed": RETURN_SEED,
                "agents": sorted(entries.values(), key=lambda e: (e["domain"], e["pool"],
                                                                  e["name"]))}
    args.out.mkdir(parents=True, exist_ok=True)
    manifest_path.write_text(json.dumps(manifest, indent=1) + "\n")
    print(f"wrote {len(manifest['agents'])} agents -> {manifest_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
