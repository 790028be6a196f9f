"""Clean collection (Algorithm 1), the train/collect/evaluate commands, training helpers.

The default suite trains nothing: the training smoke tests are marked slow.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from rlguard.protocol.batch import TransitionBatch
from rlguard.services.cli import main
from rlguard.simulators.collect import collect_clean
from rlguard.simulators.domains import get_domain
from rlguard.simulators.errors import DomainError
from rlguard.simulators.evaluation import EvaluationResult, meets_bar
from rlguard.simulators.training import (
    DQNConfig,
    DynaQConfig,
    ReplayBuffer,
    default_dqn_config,
    greedy_optimal_share,
    passes_with_margin,
    shaping_potential,
    train_dqn,
    train_dynaq,
)
from rlguard.simulators.victims import DynaQVictim, load_victim


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread() -> None:
    torch.set_num_threads(1)


def _check_batch_is_consistent(batch: TransitionBatch, name: str, episodes: int) -> None:
    spec = get_domain(name)
    assert batch.domain == name
    assert batch.state_dim == spec.state_dim
    assert batch.n_episodes == episodes
    assert np.all(batch.label == 0)
    for episode in range(episodes):
        rows = np.flatnonzero(batch.episode == episode)
        assert len(rows) <= spec.max_steps
        np.testing.assert_array_equal(batch.step[rows], np.arange(len(rows)))
        # each row's s is the previous row's s' inside an episode
        np.testing.assert_array_equal(batch.s[rows[1:]], batch.s_next[rows[:-1]])
        last = rows[-1]
        assert batch.terminated[last] or batch.truncated[last]
        assert not (batch.terminated[rows[:-1]].any() or batch.truncated[rows[:-1]].any())
        assert batch.truncated[last] == (len(rows) == spec.max_steps and not batch.terminated[last])


@pytest.mark.parametrize(("name", "episodes"), [("grid", 3), ("cartpole", 2), ("acrobot", 2)])
def test_collect_clean_records_algorithm_1(name: str, episodes: int) -> None:
    victim = load_victim(name)
    batch = collect_clean(victim, name, episodes, seed=5, progress=False)
    _check_batch_is_consistent(batch, name, episodes)
    # the greedy victim's own actions are recorded
    np.testing.assert_array_equal(batch.a[:, 0], [victim.act(s) for s in batch.s])


def test_collect_is_seeded() -> None:
    victim = load_victim("cartpole")
    first = collect_clean(victim, "cartpole", 2, seed=11, progress=False)
    again = collect_clean(victim, "cartpole", 2, seed=11, progress=False)
    other = collect_clean(victim, "cartpole", 2, seed=12, progress=False)
    np.testing.assert_array_equal(first.s, again.s)
    np.testing.assert_array_equal(first.a, again.a)
    assert not np.array_equal(first.s[0], other.s[0])


def test_grid_collection_matches_the_authors_shape() -> None:
    batch = collect_clean(load_victim("grid"), "grid", 200, seed=0, progress=False)
    # the authors' grid file: 200 identical 13-step episodes, 2600 rows, reward 10 at the end
    assert len(batch) == 2600
    assert batch.r.sum() == 2000.0
    assert set(np.unique(batch.r)) == {0.0, 10.0}


def test_collect_refuses_a_victim_of_another_domain() -> None:
    with pytest.raises(DomainError, match="cartpole"):
        collect_clean(load_victim("cartpole"), "acrobot", 1, seed=0, progress=False)


def test_collect_command_writes_a_batch_file(tmp_path: Path) -> None:
    out = tmp_path / "clean.npz"
    args = ["collect", "--env", "grid", "--episodes", "4", "--out", str(out), "--no-progress"]
    assert main(args) == 0
    batch = TransitionBatch.load(out)
    _check_batch_is_consistent(batch, "grid", 4)


def test_evaluate_command_prints_the_figure(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", "--env", "grid", "--episodes", "3"]) == 0
    out = capsys.readouterr().out
    assert "return 10.00 +- 0.00" in out and "shortest path 100%" in out and "PASS" in out


def test_evaluate_command_fails_on_a_bad_victim(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = DynaQVictim(np.zeros((100, 4))).save(tmp_path / "lazy.npz")  # always "up"
    assert main(["evaluate", "--env", "grid", "--checkpoint", str(path), "--episodes", "2"]) == 1
    assert "FAIL" in capsys.readouterr().out


def test_commands_report_bad_input_without_a_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"nonsense")
    assert main(["evaluate", "--env", "cartpole", "--checkpoint", str(corrupt)]) == 2
    assert "evaluate:" in capsys.readouterr().err
    out = tmp_path / "x.npz"
    assert (
        main(["collect", "--env", "acrobot", "--checkpoint", str(corrupt), "--out", str(out)]) == 2
    )
    assert "collect:" in capsys.readouterr().err and not out.exists()
    with pytest.raises(SystemExit):
        main(["evaluate", "--env", "pong"])


def test_bars() -> None:
    def result(name: str, returns: list[float], successes: list[bool]) -> EvaluationResult:
        lengths = np.ones(len(returns), dtype=np.int64)
        return EvaluationResult(name, np.array(returns), lengths, np.array(successes))

    assert meets_bar(result("cartpole", [195.0, 195.0], [False, False]))
    assert not meets_bar(result("cartpole", [194.0, 195.0], [True, True]))
    assert meets_bar(result("mountaincar", [-150.0] * 10, [True] * 9 + [False]))
    assert not meets_bar(result("mountaincar", [-150.0] * 10, [True] * 8 + [False] * 2))
    assert meets_bar(result("acrobot", [-100.0], [True]))
    assert not meets_bar(result("acrobot", [-101.0], [True]))
    assert not meets_bar(result("grid", [10.0, 10.0], [True, False]))
    assert not passes_with_margin(result("cartpole", [200.0], [False]))


def test_shaping_potentials() -> None:
    assert shaping_potential("none", np.zeros(2), 30.0) == 0.0
    # mountain car: higher or faster is more energy
    low = shaping_potential("energy", np.array([-0.52, 0.0]), 30.0)
    high = shaping_potential("energy", np.array([0.5, 0.0]), 30.0)
    fast = shaping_potential("energy", np.array([-0.52, 0.05]), 30.0)
    assert 0.0 <= low < high and low < fast
    # acrobot hanging down (t1 = t2 = 0) is height -2, straight up is +2
    down = np.array([1.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    up = np.array([-1.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    assert shaping_potential("height", down, 1.0) == pytest.approx(-2.0)
    assert shaping_potential("height", up, 1.0) == pytest.approx(2.0)


def test_default_configs_are_the_papers() -> None:
    for name in ("cartpole", "mountaincar", "acrobot"):
        config = default_dqn_config(name, seed=3)
        assert (config.learning_rate, config.gamma, config.episodes) == (1e-3, 0.99, 1000)
        assert config.seed == 3
    assert default_dqn_config("cartpole").reward_shaping == "none"
    grid = DynaQConfig()
    assert (grid.alpha, grid.gamma, grid.episodes) == (0.1, 0.99, 1000)


def test_replay_buffer_wraps_around() -> None:
    buffer = ReplayBuffer(3, 2, np.random.default_rng(0))
    for i in range(5):
        buffer.add(np.full(2, i), i % 2, float(i), np.full(2, i + 1), i == 4)
    assert buffer.size == 3
    assert sorted(buffer.r.tolist()) == [2.0, 3.0, 4.0]
    s, a, _, s_next, term = buffer.sample(8)
    assert s.shape == (8, 2) and a.dtype == torch.int64
    assert torch.all(s_next == s + 1) and set(term.tolist()) <= {0.0, 1.0}


def test_shipped_grid_victim_is_optimal_from_every_cell() -> None:
    victim = load_victim("grid")
    assert isinstance(victim, DynaQVictim)
    assert greedy_optimal_share(victim) == 1.0


@pytest.mark.slow
def test_dqn_training_smoke() -> None:
    config = DQNConfig(
        domain="cartpole", episodes=12, learning_starts=100, eval_interval=6, eval_episodes=2,
        progress=False,
    )  # fmt: skip
    first, again = train_dqn(config), train_dqn(config)
    assert first.episodes_run == 12 and first.env_steps > 100
    obs = np.zeros((3, 4), dtype=np.float32)
    np.testing.assert_array_equal(first.victim.q_values(obs), again.victim.q_values(obs))


@pytest.mark.slow
def test_dynaq_training_reaches_the_goal() -> None:
    result = train_dynaq(DynaQConfig(episodes=400, progress=False))
    assert result.victim.metadata["greedy_optimal_share"] == 1.0
    assert result.episodes_run < 400
