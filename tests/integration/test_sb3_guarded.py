"""An SB3 agent's checkpoint collected, fitted and guarded with the documented commands:
`rlguard collect --policy sb3:...`, `rlguard fit`, a monitor, and `VecMonitoredEnv` under
SB3's own `model.predict` loop and `evaluate_policy`."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from rlguard.services.cli import main as rlguard

from .conftest import Hub, wildcard_monitor

pytestmark = pytest.mark.integration
sb3 = pytest.importorskip("stable_baselines3")
CHECKPOINT = Path(__file__).resolve().parents[1] / "fixtures" / "sb3" / "ppo-cartpole.zip"


class _Shaken(gym.ObservationWrapper):  # type: ignore[type-arg]
    """An observation attack on one sub-env: large noise on what the agent perceives."""

    def __init__(self, env: gym.Env) -> None:  # type: ignore[type-arg]
        super().__init__(env)
        self.rng = np.random.default_rng(0)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return (observation + self.rng.normal(0, 0.5, observation.shape)).astype(np.float32)


@pytest.fixture(scope="module")
def sb3_partition(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sb3")
    clean, partition = out / "clean.npz", out / "ppo.npz"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert rlguard(["collect", "--env", "CartPole-v1", "--policy", f"sb3:{CHECKPOINT}",
                        "--episodes", "200", "--seed", "1", "--no-progress",
                        "--out", str(clean)]) == 0
        # No dynamics score: a default test trains no network.
        assert rlguard(["fit", "--data", str(clean), "--k", "64", "--holdout-fraction", "0.5",
                        "--target-rate", "0.02", "--scores", "centroid,mahalanobis",
                        "--out", str(partition)]) == 0
    return partition


def test_predict_loop_and_evaluate_policy_run_guarded(hub: Hub, sb3_partition: Path) -> None:
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from rlguard.services.integrations.sb3 import VecMonitoredEnv

    model = sb3.PPO.load(CHECKPOINT, device="cpu")
    with wildcard_monitor(hub, sb3_partition):
        # evaluate_policy on two clean sub-envs: every step scored, episodes counted by SB3.
        env = VecMonitoredEnv(DummyVecEnv([lambda: Monitor(gym.make("CartPole-v1"))] * 2),
                              run_id="sb3-eval", connect=[hub.endpoint],
                              partition=sb3_partition)
        try:
            env.seed(7)
            rewards, lengths = evaluate_policy(model, env, n_eval_episodes=6,
                                               return_episode_rewards=True)
            assert len(rewards) == 6 and all(length >= 8 for length in lengths)
            assert not any(r["monitor_lost"] for r in env.reports)
            assert all(r["rule"] is not None for r in env.reports)
        finally:
            env.close()
        # The predict loop, sub-env 1 attacked: its alarm ends its episode at once (SB3's
        # time-limit form), sub-env 0 goes on.
        env = VecMonitoredEnv(DummyVecEnv([lambda: gym.make("CartPole-v1"),
                                           lambda: _Shaken(gym.make("CartPole-v1"))]),
                              run_id="sb3-attack", connect=[hub.endpoint])
        try:
            env.seed(3)
            obs = env.reset()
            alarms = np.zeros(2, dtype=int)
            halted = 0
            for _ in range(30):
                action, _ = model.predict(obs, deterministic=True)
                obs, _, dones, infos = env.step(action)
                alarms += [int(info["rlguard"]["alarm"]) for info in infos]
                if infos[1]["rlguard"]["alarm"]:
                    assert dones[1] and infos[1]["TimeLimit.truncated"]
                    assert infos[1]["terminal_observation"].shape == (4,)
                    halted += 1
                assert all(info["rlguard"]["statistic"] is not None for info in infos)
            assert alarms[1] >= 10 and halted == alarms[1]
            assert alarms[0] <= 1
        finally:
            env.close()
