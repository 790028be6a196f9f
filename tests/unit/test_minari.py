"""Minari datasets: `rlguard fit --minari` on a dataset built with Minari's own `DataCollector`,
and `rlguard export-minari` of a batch's clean episodes, read back through Minari's API.

The forward model is the least-squares one of `tests.hand_models` (no network is trained in a
default test); Minari, its storage and the rest of `rlguard fit` are the real ones.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import pytest

from rlguard.monitor import fitting
from rlguard.monitor.detector import Detector
from rlguard.monitor.partition import Partition
from rlguard.protocol.batch import TransitionBatch
from rlguard.services.commands import export_minari, fit
from rlguard.services.integrations.minari import MinariError, load_minari
from rlguard.services.integrations.minari import export_minari as export
from tests.hand_models import linear_dynamics

# Minari's DataCollector nags about each metadata field a test leaves out.
pytestmark = pytest.mark.filterwarnings("ignore:.* is set to None:UserWarning")

ENV = "Pendulum-v1"
DATASET = "rlguard/pendulum/clean-v0"


@pytest.fixture(autouse=True)
def _local_datasets(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setattr(fitting, "fit_dynamics", linear_dynamics)


def _act(obs: np.ndarray) -> np.ndarray:
    """A fixed damping controller: deterministic, so the starts alone make the data vary."""
    _cos, sin, vel = obs
    return np.clip([-1.5 * sin - 0.6 * vel], -2.0, 2.0).astype(np.float32)


def _collect_dataset(episodes: int, seed: int) -> minari.MinariDataset:
    env = minari.DataCollector(gym.make(ENV))
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        done = False
        while not done:
            obs, _, terminated, truncated, _ = env.step(_act(obs))
            done = terminated or truncated
    dataset = env.create_dataset(DATASET, algorithm_name="damping", author="tests")
    env.close()
    return dataset


def _rollouts(episodes: int, seed: int, offset: float = 0.0) -> tuple[np.ndarray, ...]:
    """Fresh episodes as (s, a, s', r, episode); `offset` is added to every observed angular
    velocity (the agent acts on what it perceives, as under a sensor attack)."""
    shift = np.array([0.0, 0.0, offset])
    env = gym.make(ENV)
    rows: list[list[np.ndarray]] = [[], [], [], [], []]
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        seen = obs + shift
        done = False
        while not done:
            a = _act(seen)
            obs, r, terminated, truncated, _ = env.step(a)
            nxt = obs + shift
            for column, value in zip(rows, (seen, a, nxt, r, e), strict=True):
                column.append(np.asarray(value, dtype=np.float64))
            seen, done = nxt, terminated or truncated
    env.close()
    return tuple(np.array(c) for c in rows)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rlguard")
    sub = parser.add_subparsers(dest="command", required=True)
    fit.register(sub)
    export_minari.register(sub)
    return parser


def test_fit_on_a_minari_dataset_flags_an_offset_and_passes_clean_rows(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A dataset of 60 Pendulum episodes (12,000 steps) made with Minari's DataCollector is
    read as transitions o_t, a_t, o_{t+1}, r_t: fit records the dataset's env and spaces, its
    deployed detector lets fresh clean episodes run and halts every episode whose angular
    velocity reading is offset by 0.5 rad/s (1/32 of its range; 0.1 is caught too)."""
    dataset = _collect_dataset(60, seed=0)
    batch = load_minari(DATASET)
    assert len(batch) == dataset.total_steps == 60 * 200 and batch.n_episodes == 60
    first = next(dataset.iterate_episodes([0]))
    np.testing.assert_array_equal(batch.s[:200], first.observations[:-1])
    np.testing.assert_array_equal(batch.s_next[:200], first.observations[1:])
    np.testing.assert_array_equal(batch.a[:200, 0], first.actions[:, 0])
    assert batch.truncated[199] and not batch.truncated[:199].any()

    out = tmp_path / "p.npz"
    args = _parser().parse_args(["fit", "--minari", DATASET, "--k", "32", "--out", str(out),
                                 "--catch-episodes", "0"])
    assert args.func(args) == 0
    p = Partition.load(out)
    assert p.env_id == ENV and p.meta["data"] == f"minari:{DATASET}"
    assert p.meta["spaces"]["action_space"] == {"type": "Box", "shape": [1], "low": [-2.0],
                                                "high": [2.0]}
    assert p.partition_id in capsys.readouterr().out

    detector = Detector(p)
    s, a, s_next, r, ep = _rollouts(20, seed=1_000)
    clean = detector.score_episodes(p.layout.vectorize(s, a, s_next, r), ep)
    halted_clean = {int(e) for e in ep[clean.alarm]}
    assert len(halted_clean) <= 2, halted_clean
    s, a, s_next, r, ep = _rollouts(20, seed=2_000, offset=0.5)
    attacked = detector.score_episodes(p.layout.vectorize(s, a, s_next, r), ep)
    assert {int(e) for e in ep[attacked.alarm]} == set(range(20))


def test_fit_on_a_missing_dataset_says_which_exist(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = _parser().parse_args(["fit", "--minari", "rlguard/none-v0", "--out",
                                 str(tmp_path / "p.npz")])
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert "no local Minari dataset 'rlguard/none-v0'" in err and "MINARI_DATASETS_PATH" in err
    args = _parser().parse_args(["fit", "--out", str(tmp_path / "p.npz")])
    assert args.func(args) == 2
    assert "give --data PATH or --minari DATASET_ID" in capsys.readouterr().err


def _batch(episodes: int = 4, length: int = 5) -> TransitionBatch:
    """Chained episodes of a Discrete-action env with its spaces recorded."""
    rng = np.random.default_rng(3)
    s, s_next = [], []
    for _ in range(episodes):
        chain = rng.normal(size=(length + 1, 4))
        s.append(chain[:-1])
        s_next.append(chain[1:])
    n = episodes * length
    low = [-4.8, -np.inf, -0.42, -np.inf]
    return TransitionBatch(
        domain="cartpole", s=np.vstack(s), s_next=np.vstack(s_next), a=rng.integers(0, 2, n),
        r=np.ones(n), episode=np.repeat(np.arange(episodes), length),
        step=np.tile(np.arange(length), episodes),
        terminated=np.tile(np.arange(length) == length - 1, episodes),
        truncated=np.zeros(n, dtype=bool), label=np.zeros(n, dtype=np.int64),
        meta={"spaces": {
            "observation_space": {"type": "Box", "shape": [4], "low": low,
                                  "high": [-v for v in low]},
            "action_space": {"type": "Discrete", "n": 2, "start": 0}}},
        policies=("victim-abc",))


def test_export_writes_clean_chained_episodes_only(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Of four episodes, one with a perturbed row and one with a lost row are left out; the
    two written read back (through Minari) as the same transitions, with the env's spec."""
    batch = _batch()
    label = batch.label.copy()
    label[7] = 1  # episode 1 attacked
    keep = np.ones(len(batch), dtype=bool)
    keep[12] = False  # episode 2 lost its third row
    dirty = TransitionBatch(**{**batch.__dict__, "label": label}).subset(keep)
    path = dirty.save(tmp_path / "b.npz")
    args = _parser().parse_args(["export-minari", "--data", str(path), "--dataset-id",
                                 "rlguard/cartpole/clean-v0", "--author", "tests"])
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "2 clean episodes, 10 steps" in printed and "1 with perturbed rows" in printed
    assert "1 not chained from a reset" in printed

    dataset = minari.load_dataset("rlguard/cartpole/clean-v0")
    assert dataset.total_episodes == 2 and dataset.spec.env_spec.id == "CartPole-v1"
    assert isinstance(dataset.action_space, gym.spaces.Discrete)
    back = load_minari("rlguard/cartpole/clean-v0")
    written = np.isin(batch.episode, [0, 3])
    np.testing.assert_allclose(back.s, batch.s[written], rtol=1e-6)  # float32 on disk
    np.testing.assert_array_equal(back.a, batch.a[written])
    np.testing.assert_array_equal(back.terminated, batch.terminated[written])
    assert back.domain == "CartPole-v1"

    # Minari never overwrites a dataset; a batch without one clean episode writes nothing.
    assert args.func(args) == 2
    assert "already exists" in capsys.readouterr().err
    with pytest.raises(MinariError, match="no clean episode"):
        export(TransitionBatch(**{**batch.__dict__, "label": np.ones(len(batch), np.int64)}),
               "rlguard/cartpole/none-v0")
