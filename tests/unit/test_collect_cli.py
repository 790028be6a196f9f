"""`rlguard collect`: sensor noise (--obs-noise) and a policy whose actions are of another kind."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rlguard.protocol.batch import TransitionBatch
from rlguard.services.cli import main as rlguard


def _collect(tmp_path: Path, name: str, *args: str) -> TransitionBatch:
    out = tmp_path / f"{name}.npz"
    assert rlguard(["collect", "--episodes", "3", "--seed", "5", "--no-progress",
                    "--out", str(out), *args]) == 0
    return TransitionBatch.load(out)


def test_obs_noise_is_on_every_reading_the_policy_sees(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    clean = _collect(tmp_path, "clean", "--env", "cartpole")
    noisy = _collect(tmp_path, "noisy", "--env", "cartpole", "--obs-noise", "0.01")
    assert "under sensor noise 0.01 ->" in capsys.readouterr().out
    starts = np.flatnonzero(np.diff(clean.episode, prepend=-1))
    noisy_starts = np.flatnonzero(np.diff(noisy.episode, prepend=-1))
    # The same true starts (one env seed), read through the noise: differences of its size.
    d = noisy.s[noisy_starts] - clean.s[starts]
    assert np.all(d != 0.0) and 0.002 < d.std() < 0.03
    # One reading per step: a step's s' is the next step's s, noise and all.
    same_episode = noisy.episode[1:] == noisy.episode[:-1]
    assert np.array_equal(noisy.s[1:][same_episode], noisy.s_next[:-1][same_episode])
    # Without noise the deterministic victim replays each start exactly.
    assert np.array_equal(clean.s, _collect(tmp_path, "again", "--env", "cartpole").s)
    assert rlguard(["collect", "--env", "cartpole", "--obs-noise", "-1",
                    "--out", str(tmp_path / "x.npz")]) == 2
    assert "--obs-noise must be finite and >= 0" in capsys.readouterr().err


@pytest.mark.parametrize(("env", "policy", "expected"), [
    ("Pendulum-v1", "numpy:zeros_like", "the env takes an array of shape (1,) for Box("),
    ("CartPole-v1", "numpy:mean", "the env takes an integer index of Discrete(2)"),
])
def test_a_policy_of_the_wrong_action_type_gets_a_clear_error(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], env: str, policy: str,
        expected: str) -> None:
    assert rlguard(["collect", "--env", env, "--policy", policy, "--episodes", "1",
                    "--no-progress", "--out", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"collect: the policy on {env} returned ") and expected in err, err
    assert not (tmp_path / "x.npz").exists()
