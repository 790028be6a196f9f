"""The displacement score: a slipping grid's move set, fitted and deployed for real."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import rlguard.simulators  # noqa: F401  (registers the grid env)
from rlguard.monitor.detector import Detector, step_scores
from rlguard.monitor.features import TransitionLayout
from rlguard.monitor.fitting import FitConfig, fit_monitor
from rlguard.monitor.partition import Partition
from rlguard.monitor.scores import (
    SCORE_NAMES,
    DisplacementScore,
    ScoringBatch,
    fit_displacement,
)
from rlguard.simulators.collect import collect_episodes
from rlguard.simulators.grid import GRID_ENV_ID
from rlguard.simulators.heuristics import heuristic_victim

LAYOUT = TransitionLayout(state_dim=2, include_reward=False)


def _grid_rows(episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Clean episodes of the hand-written grid controller on the slipping grid with spread
    starts (the default evaluation's grid): every episode differs."""
    env = gym.make(GRID_ENV_ID, slip_probability=0.1, start_spread=1)
    victim = heuristic_victim("grid")
    batch = collect_episodes(env, victim.act, episodes, seed, "grid", progress=False)
    return LAYOUT.from_batch(batch), batch.episode + 1000 * seed


def _shift_observations(X: np.ndarray, ep: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Each episode perceives its observations one cell off along x from a random step on, as
    an attacker-proxy would publish them (s and s' both perturbed, the action the victim's)."""
    out = X.copy()
    for e in np.unique(ep):
        rows = np.flatnonzero(ep == e)
        t0 = int(rng.integers(len(rows)))
        out[rows[t0], 3] += 1.0  # s' of row t0 (columns: x, y, a, x', y')
        out[rows[t0 + 1 :], 0] += 1.0
        out[rows[t0 + 1 :], 3] += 1.0
    return out


def test_the_slipping_grid_has_five_moves_per_action_and_fresh_clean_rows_score_zero() -> None:
    X, ep = _grid_rows(200, seed=1)
    model = fit_displacement(X, LAYOUT)
    assert isinstance(model, DisplacementScore)
    # stay (a wall), and the four neighbours (the chosen move or a slip)
    assert sorted(map(tuple, model.moves.tolist())) == [(-1.0, 0.0), (0.0, -1.0), (0.0, 0.0),
                                                        (0.0, 1.0), (1.0, 0.0)]
    fresh, fresh_ep = _grid_rows(300, seed=2)
    assert np.unique(fresh_ep).size == 300 and len({tuple(r) for r in fresh}) > 50
    p = fit_monitor(X, ep, *_grid_rows(60, seed=3), layout=LAYOUT, env_id=GRID_ENV_ID,
                    config=FitConfig(k=16, scores=SCORE_NAMES, deploy="displacement/step"))
    steps = step_scores(p, fresh, ("displacement",))["displacement"]
    assert (steps.score == 0.0).all()


def test_continuous_moves_get_no_displacement_score() -> None:
    rng = np.random.default_rng(0)
    s = rng.normal(size=(500, 2))
    X = np.column_stack([s, rng.integers(0, 2, 500), s + 0.1 * rng.normal(size=(500, 2))])
    assert fit_displacement(X, LAYOUT) is None


def test_a_lattice_off_the_integers_scores_zero_despite_rounding() -> None:
    """s' - s of a 0.1-step lattice differs in its last bits from row to row: one move."""
    rng = np.random.default_rng(0)
    s = rng.integers(0, 50, size=(400, 2)) * 0.1
    a = rng.integers(0, 2, 400)
    X = np.column_stack([s, a, s + np.where(a[:, None] == 0, [0.1, 0.0], [0.0, 0.1])])
    model = fit_displacement(X[:200], LAYOUT)
    assert model is not None and len(model.moves) == 2
    assert np.allclose(model.lattice[1], 0.1)  # 0.1 apart, whatever the rounding
    s2 = rng.integers(0, 49, size=(200, 2)) * 0.1
    X2 = np.column_stack([s2, np.zeros(200), s2 + np.array([0.1, 0.0])])
    assert len(np.unique(X2[:, 3] - X2[:, 0])) > 1  # the rounding variants are there
    batch = ScoringBatch(X2, X2, np.zeros(200), np.zeros(200, dtype=np.int64), X2[:1], LAYOUT)
    assert (model.score(batch) == 0.0).all()
    X2[:, 4] += 0.1  # a diagonal move: not one the lattice makes
    assert (model.score(batch) > 1.0).all()


def test_a_constant_offset_between_cells_is_off_the_lattice() -> None:
    """Shifting every observation by half a column keeps each move one the grid makes (the
    moves alone cannot see it); s and s' leave the lattice of columns."""
    X, _ = _grid_rows(200, seed=1)
    model = fit_displacement(X, LAYOUT)
    assert model is not None and model.lattice[1].tolist() == [1.0, 1.0]  # one cell apart
    fresh, _ = _grid_rows(50, seed=2)
    shifted = fresh.copy()
    shifted[:, [0, 3]] += 0.5
    batch = ScoringBatch(shifted, shifted, np.zeros(len(fresh)),
                         np.zeros(len(fresh), dtype=np.int64), fresh[:1], LAYOUT)
    assert (model.score(batch) > 0.2).all()
    whole = fresh.copy()
    whole[:, [0, 3]] -= 1.0  # a whole column: every move and every cell one the grid has
    batch = ScoringBatch(whole, whole, np.zeros(len(fresh)),
                         np.zeros(len(fresh), dtype=np.int64), fresh[:1], LAYOUT)
    assert (model.score(batch) == 0.0).all()


def test_the_fitted_grid_monitor_deploys_physics_and_catches_one_cell_shifts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A real fit (k-means, forward model, references, the synthetic choice) on the slipping
    grid: it deploys a physics detector (dynamics and displacement pooled), halts none of 300
    fresh clean episodes and catches one-cell shifts of the observation, which a slip-sized
    dynamics residual hides; the live path (`step_one`, the compiled kernels) agrees with the
    batch path bit for bit, through save and load."""
    X, ep = _grid_rows(150, seed=4)
    X_cal, ep_cal = _grid_rows(300, seed=5)
    p = fit_monitor(X, ep, X_cal, ep_cal, layout=LAYOUT, env_id=GRID_ENV_ID,
                    config=FitConfig(k=64, rules=("step", "window-4")))
    assert p.deployed is not None and p.deployed.startswith("physics/")
    p.save(tmp_path / "grid.npz")
    det = Detector(Partition.load(tmp_path / "grid.npz"))
    fresh, fresh_ep = _grid_rows(300, seed=6)
    assert not det.score_episodes(fresh, fresh_ep).alarm.any()
    attacked = _shift_observations(fresh, fresh_ep, np.random.default_rng(7))
    verdicts = det.score_episodes(attacked, fresh_ep)
    caught = {int(e) for e in np.unique(fresh_ep[verdicts.alarm])}
    assert len(caught) >= 0.95 * 300
    dynamics = Detector(p, "dynamics/step").score_episodes(attacked, fresh_ep)
    assert np.unique(fresh_ep[dynamics.alarm]).size < len(caught)
    row = det._row
    assert row is not None and row.flags[5]  # the row kernel scores the displacement

    def no_array_path(_x: np.ndarray) -> None:
        raise AssertionError("step_one left the compiled path")

    monkeypatch.setattr(det, "_step_one_array", no_array_path)
    for x in attacked[:40]:
        one = det.step_one(np.ascontiguousarray(x))
        batch = det.step_scores(x[None, :])
        assert one[3] == batch.score[0] and one[4] == batch.p_value[0]


def test_physics_sees_a_frozen_observation_the_move_set_cannot() -> None:
    """On the authors' grid (no slip) with varied play, a frozen observation is a stay, a move
    the grid makes at a wall: the move set alone cannot see it in mid-grid, the forward model
    of the pooled physics score does."""
    env = gym.make(GRID_ENV_ID, start_spread=2)
    victim = heuristic_victim("grid")
    rng = np.random.default_rng(0)

    def play(obs: np.ndarray) -> int:
        return int(rng.integers(4)) if rng.random() < 0.3 else victim.act(obs)

    def rows(episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        batch = collect_episodes(env, play, episodes, seed, "grid", progress=False)
        return LAYOUT.from_batch(batch), batch.episode + 1000 * seed

    p = fit_monitor(*rows(300, 1), *rows(300, 2), layout=LAYOUT, env_id=GRID_ENV_ID,
                    config=FitConfig(k=64, rules=("step",), deploy="physics/step"))
    fresh, fresh_ep = rows(100, 3)
    det = Detector(p)
    assert not det.score_episodes(fresh, fresh_ep).alarm.any()
    frozen = fresh.copy()  # from each episode's third step on, that step's s is shown again
    for e in np.unique(fresh_ep):
        idx = np.flatnonzero(fresh_ep == e)[2:]
        if len(idx):
            frozen[idx[1:], 0:2] = frozen[idx[0], 0:2]
            frozen[idx, 3:5] = frozen[idx[0], 0:2]
    moving = [e for e in np.unique(fresh_ep) if (fresh_ep == e).sum() > 6]
    alone = step_scores(p, frozen, ("displacement",))["displacement"].score > 0
    pooled = det.score_episodes(frozen, fresh_ep)
    assert np.isin(moving, fresh_ep[pooled.alarm]).mean() >= 0.95
    assert np.isin(moving, fresh_ep[alone]).mean() < 0.5


def test_float32_observations_off_the_integers_score_zero() -> None:
    """Observations arrive as float32: a lattice of 1/63 has rounding variants of each move and
    cell far above float64's precision; fresh cells the fit never visited score 0 too."""
    k = np.arange(1, 21, dtype=np.float64)
    rng = np.random.default_rng(0)
    s = np.float32(rng.choice(k, size=(400, 1)) / 63).astype(np.float64)
    a = rng.integers(0, 2, 400).astype(np.float64)
    s_next = np.float32(s + np.where(a[:, None] == 0, 1.0, -1.0) / 63).astype(np.float64)
    layout = TransitionLayout(state_dim=1, include_reward=False)
    model = fit_displacement(np.column_stack([s, a, s_next]), layout)
    assert model is not None and len(model.moves) == 2
    s2 = np.float32(rng.integers(30, 41, size=(200, 1)) / 63).astype(np.float64)
    s2_next = np.float32(s2 + 1.0 / 63).astype(np.float64)
    X2 = np.column_stack([s2, np.zeros(200), s2_next])
    batch = ScoringBatch(X2, X2, np.zeros(200), np.zeros(200, dtype=np.int64), X2[:1], layout)
    assert (model.score(batch) == 0.0).all()
    X2[:, 2] += 0.5 / 63  # half a cell: off the lattice, and a move the lattice never makes
    assert (model.score(batch) > 0.5).all()


def test_a_replayed_continuous_episode_gets_no_displacement_score() -> None:
    """Five copies of one continuous episode repeat every move exactly: not a lattice's moves
    (each is made from one state only)."""
    env = gym.make("CartPole-v1")
    one = collect_episodes(env, lambda _o: 0, 1, 3, "cartpole", progress=False)
    layout = TransitionLayout(state_dim=4)
    X = np.vstack([layout.from_batch(one)] * 5)
    assert fit_displacement(X, layout) is None


@pytest.mark.parametrize("bad", ["moves", "scale", "tolerance", "lattice"])
def test_a_corrupt_displacement_model_is_refused(bad: str) -> None:
    from rlguard.monitor.errors import PartitionError
    from rlguard.monitor.scores import score_model_from_file

    arrays = {"moves": np.zeros((3, 2)), "scale": np.ones(4), "tolerance": np.zeros(4),
              "lattice": np.zeros((2, 2))}
    arrays[bad] = np.full_like(arrays[bad], np.nan)
    with pytest.raises(PartitionError):
        score_model_from_file("displacement", {"state_dim": 2, "action_width": 1}, arrays)


def test_a_displacement_model_for_another_layout_is_refused() -> None:
    from dataclasses import replace

    from rlguard.monitor.errors import PartitionError

    X, ep = _grid_rows(60, seed=1)
    p = fit_monitor(X, ep, *_grid_rows(30, seed=3), layout=LAYOUT, env_id=GRID_ENV_ID,
                    config=FitConfig(k=8, scores=SCORE_NAMES, deploy="displacement/step"))
    wide = DisplacementScore(moves=np.zeros((2, 3)), scale=np.ones(6), tolerance=np.zeros(6),
                             state_dim=3, action_width=1, lattice=np.zeros((2, 3)))
    with pytest.raises(PartitionError, match="displacement model is for 3 state"):
        replace(p, score_models={**p.score_models, "displacement": wide})
