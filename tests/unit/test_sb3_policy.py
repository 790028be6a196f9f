"""`rlguard collect --policy sb3:PATH.zip`: any SB3 algorithm, deterministic actions, and clear
errors for a missing checkpoint, another env's spaces, a zip no algorithm loads."""

from __future__ import annotations

import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from rlguard.protocol.batch import TransitionBatch
from rlguard.services.cli import main as rlguard

pytest.importorskip("stable_baselines3")
FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "sb3"
PPO_CARTPOLE, TD3_PENDULUM = FIXTURES / "ppo-cartpole.zip", FIXTURES / "td3-pendulum.zip"


@pytest.mark.parametrize(("env", "checkpoint", "algorithm"), [
    ("CartPole-v1", PPO_CARTPOLE, "PPO"), ("Pendulum-v1", TD3_PENDULUM, "TD3")])
def test_collect_acts_as_the_checkpoint_deterministically(
        tmp_path: Path, env: str, checkpoint: Path, algorithm: str) -> None:
    import hashlib

    import stable_baselines3

    from rlguard.simulators.sb3 import load_sb3_policy

    out = tmp_path / "clean.npz"
    assert rlguard(["collect", "--env", env, "--policy", f"sb3:{checkpoint}", "--episodes",
                    "2", "--seed", "3", "--no-progress", "--out", str(out)]) == 0
    batch = TransitionBatch.load(out)
    model = getattr(stable_baselines3, algorithm).load(checkpoint, device="cpu")
    expected = np.array([np.atleast_1d(model.predict(s.astype(np.float32),
                                                     deterministic=True)[0])
                         for s in batch.s], dtype=np.float64)
    assert np.allclose(batch.a, expected, atol=1e-6)
    assert batch.policies == (f"sha256:{hashlib.sha256(checkpoint.read_bytes()).hexdigest()}",)
    made = gym.make(env)
    assert load_sb3_policy(checkpoint, env, made.observation_space,
                           made.action_space).algorithm == algorithm


def _collect_error(tmp_path: Path, capsys: pytest.CaptureFixture[str], env: str,
                   checkpoint: Path) -> str:
    assert rlguard(["collect", "--env", env, "--policy", f"sb3:{checkpoint}", "--episodes", "1",
                    "--no-progress", "--out", str(tmp_path / "x.npz")]) == 2
    assert not (tmp_path / "x.npz").exists()
    return capsys.readouterr().err


def test_bad_checkpoints_get_errors_naming_what_was_expected(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    err = _collect_error(tmp_path, capsys, "CartPole-v1", tmp_path / "missing.zip")
    assert "missing.zip not found: expected the .zip that an SB3 model's save() wrote" in err
    err = _collect_error(tmp_path, capsys, "Pendulum-v1", PPO_CARTPOLE)
    assert "ppo-cartpole.zip (PPO) was trained on observation_space Box(" in err
    assert "but env 'Pendulum-v1' has Box([-1. -1. -8.]" in err
    err = _collect_error(tmp_path, capsys, "MountainCarContinuous-v0", TD3_PENDULUM)
    assert "(TD3) was trained on observation_space" in err
    text = tmp_path / "notes.zip"
    text.write_text("not a zip")
    assert "is not an SB3 checkpoint: expected a zip holding 'data' and 'policy.pth'" in (
        _collect_error(tmp_path, capsys, "CartPole-v1", text))
    # A zip of SB3's layout that no algorithm loads (an unknown algorithm's, a broken one).
    broken = tmp_path / "broken.zip"
    with zipfile.ZipFile(PPO_CARTPOLE) as source, zipfile.ZipFile(broken, "w") as target:
        for name in source.namelist():
            target.writestr(name, b"{}" if name == "data" else source.read(name))
    err = _collect_error(tmp_path, capsys, "CartPole-v1", broken)
    assert "no algorithm the sb3 extra has loads this checkpoint (tried PPO, A2C, DQN, SAC, TD3,"\
        " DDPG" in err
