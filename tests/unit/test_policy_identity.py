"""What a batch and a partition know about the policies they were recorded and fitted on."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rlguard.monitor.partition import Partition
from rlguard.protocol.batch import TransitionBatch
from rlguard.protocol.errors import RecordFileError
from rlguard.simulators.collect import (
    Behaviour,
    EpsilonGreedy,
    HoldTime,
    PerturbedStarts,
    collect_clean,
    collect_mixture,
)
from rlguard.simulators.domains import make_env
from rlguard.simulators.errors import DomainError
from rlguard.simulators.victims import default_checkpoint_path, load_victim, policy_identity


def test_policy_identity_is_the_checkpoint_sha256() -> None:
    path = default_checkpoint_path("cartpole")
    assert policy_identity("cartpole") == "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()
    assert policy_identity("cartpole") != policy_identity("mountaincar")


def test_a_retrained_copy_of_other_weights_has_another_identity(tmp_path: Path) -> None:
    victim = load_victim("cartpole")
    once = policy_identity("cartpole", victim.save(tmp_path / "once.pt"))
    assert policy_identity("cartpole", victim.save(tmp_path / "again.pt")) == once
    next(victim.network.parameters()).data[0, 0] += 1.0
    assert policy_identity("cartpole", victim.save(tmp_path / "other.pt")) != once


def test_epsilon_greedy_mixes_random_actions_at_its_rate() -> None:
    victim = load_victim("cartpole")
    obs = np.zeros(4)
    greedy = victim.act(obs)
    policy = EpsilonGreedy(victim, 0.3, seed=0)
    actions = np.array([policy.act(obs) for _ in range(4000)])
    # random half the time picks the greedy action too: 0.3 * 0.5 = 0.15 off-greedy
    assert abs(np.mean(actions != greedy) - 0.15) < 0.03
    assert all(EpsilonGreedy(victim, 0.0, seed=0).act(obs) == greedy for _ in range(50))


def test_collect_records_the_policy_and_the_file_keeps_it(tmp_path: Path) -> None:
    batch = collect_clean(load_victim("grid"), "grid", 2, seed=0, progress=False, policy="mine")
    loaded = TransitionBatch.load(batch.save(tmp_path / "b.npz"))
    assert loaded.policies == ("mine",)
    assert loaded.subset(loaded.step == 0).policies == ("mine",)


def test_a_batch_file_without_policies_loads_with_none(tmp_path: Path) -> None:
    batch = collect_clean(load_victim("grid"), "grid", 1, seed=0, progress=False)
    path = batch.save(tmp_path / "old.npz")
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files if k != "policies"}
    np.savez_compressed(path, **arrays)
    assert TransitionBatch.load(path).policies == ()


def test_mixture_numbers_episodes_on_and_lists_each_policy_once() -> None:
    victim = load_victim("cartpole")
    batch = collect_mixture([Behaviour("a", victim, 2), Behaviour("b", EpsilonGreedy(
        victim, 1.0, seed=1), 3), Behaviour("a", victim, 1)], "cartpole", seed=5, progress=False)
    assert batch.policies == ("a", "b")
    assert np.unique(batch.episode).tolist() == list(range(6))
    starts = np.flatnonzero(batch.step == 0)
    assert batch.episode[starts].tolist() == list(range(6))
    # the random part falls over far sooner than the victim, which balances for 500 steps
    lengths = np.bincount(batch.episode)
    assert lengths[:2].min() > 100 and lengths[2:5].max() < 100


def test_concatenate_refuses_two_domains() -> None:
    a = collect_clean(load_victim("grid"), "grid", 1, seed=0, progress=False)
    b = collect_clean(load_victim("cartpole"), "cartpole", 1, seed=0, progress=False)
    with pytest.raises(RecordFileError, match="several domains"):
        TransitionBatch.concatenate([a, b])


def test_fit_writes_the_policies_and_whether_it_is_specific(tmp_path: Path) -> None:
    """`rlguard collect` + `rlguard fit` on the shipped grid victim, at the shipped settings."""
    data = tmp_path / "grid.npz"
    cli = [sys.executable, "-m", "rlguard"]
    subprocess.run([*cli, "collect", "--env", "grid", "--episodes", "40", "--no-progress",
                    "--epsilon", "0", "--epsilon", "0.3", "--out", str(data)], check=True,
                   capture_output=True)
    assert TransitionBatch.load(data).policies == (
        policy_identity("grid"), f"{policy_identity('grid')}@epsilon=0.3")
    for extra, specific in (([], True), (["--policy-independent"], False)):
        out = tmp_path / f"p{specific}.npz"
        subprocess.run([*cli, "fit", "--data", str(data), "--k", "1024", "--scores",
                        "dynamics", "--out", str(out), *extra], check=True, capture_output=True)
        meta = Partition.load(out).meta
        assert meta["policies"] == list(TransitionBatch.load(data).policies)
        assert meta["policy_specific"] is specific
        assert Partition.load(out).deployed.startswith("dynamics/")


def test_held_random_actions_come_in_runs_of_the_mean_length() -> None:
    victim = load_victim("mountaincar")
    policy = EpsilonGreedy(victim, 1.0, seed=3, hold=20.0)
    actions = np.array([policy.act(np.zeros(2)) for _ in range(20_000)])
    # a run ends where a fresh draw differs; equal fresh draws (1/3) merge runs: mean 20 * 1.5
    changes = np.count_nonzero(np.diff(actions))
    assert 25.0 < len(actions) / changes < 35.0
    plain = EpsilonGreedy(victim, 1.0, seed=3)
    acts = np.array([plain.act(np.zeros(2)) for _ in range(20_000)])
    assert 1.3 < len(acts) / np.count_nonzero(np.diff(acts)) < 1.7


def test_a_hold_range_draws_each_episode_its_own_switching_rate() -> None:
    assert HoldTime.parse("10") == HoldTime(10.0, 10.0)
    assert HoldTime.parse("1:100").label == "1:100"
    for bad in ("0.5", "5:2", "x", "1:inf"):
        with pytest.raises(DomainError):
            HoldTime.parse(bad)
    policy = EpsilonGreedy(load_victim("mountaincar"), 1.0, seed=5, hold=HoldTime(1.0, 100.0))
    run_lengths = []
    for _ in range(200):
        policy.begin_episode()
        acts = np.array([policy.act(np.zeros(2)) for _ in range(200)])
        run_lengths.append(len(acts) / (1 + np.count_nonzero(np.diff(acts))))
    # chattering episodes (runs of about 1.5 steps) and long holds both occur, log-uniformly
    assert min(run_lengths) < 2.0
    assert max(run_lengths) > 40.0
    assert 0.15 < np.mean(np.array(run_lengths) < 3.0) < 0.45


def test_perturbed_starts_spread_around_the_visited_states() -> None:
    pool = collect_clean(load_victim("cartpole"), "cartpole", 3, seed=2, progress=False).s
    exact = PerturbedStarts("cartpole", pool, 0.0, seed=0)
    env = make_env("cartpole")
    firsts = np.array([exact(env, None) for _ in range(50)])
    assert all((row == pool).all(axis=1).any() for row in firsts)  # no noise: a visited state
    moved = PerturbedStarts("cartpole", pool, 0.5, seed=0)
    draws = np.array([moved(env, None) for _ in range(2000)])
    spread = draws.std(axis=0) / pool.std(axis=0)
    # a draw's spread is the pool's plus the noise's: sqrt(1 + 0.5 ** 2) of the pool's
    np.testing.assert_allclose(spread, np.sqrt(1.25), rtol=0.1)
    batch = collect_mixture([Behaviour("v", load_victim("cartpole"), 4, moved)], "cartpole",
                            seed=1, progress=False)
    np.testing.assert_array_equal(batch.s[1:][batch.step[1:] > 0], batch.s_next[:-1][
        batch.step[1:] > 0])  # episodes from a moved start chain as any other
    with pytest.raises(DomainError, match="rows of 4"):
        PerturbedStarts("cartpole", pool[:, :2], 0.5, seed=0)


def test_collect_refuses_starts_of_another_domain(tmp_path: Path) -> None:
    grid = collect_clean(load_victim("grid"), "grid", 1, seed=0, progress=False)
    path = grid.save(tmp_path / "grid.npz")
    cli = [sys.executable, "-m", "rlguard", "collect", "--env", "cartpole", "--episodes",
           "2", "--no-progress", "--out", str(tmp_path / "x.npz")]
    wrong = subprocess.run([*cli, "--start-from", str(path)], capture_output=True, text=True)
    assert wrong.returncode == 2 and "holds 'grid' transitions" in wrong.stderr
    bad = subprocess.run([*cli, "--hold", "3:2"], capture_output=True, text=True)
    assert bad.returncode == 2 and "low <= high" in bad.stderr
