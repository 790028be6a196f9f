"""Domains (paper Tables 1-2) and the grid env: specs, K, seeding, the authors' grid dynamics."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from rlguard.protocol.errors import RlguardError
from rlguard.simulators.domains import DOMAINS, get_domain, make_env, reset_at
from rlguard.simulators.errors import DomainError
from rlguard.simulators.grid import (
    GOAL_CELL,
    GRID_ENV_ID,
    START_CELL,
    GridWorldEnv,
    cell_to_xy,
    obs_to_cells,
    shortest_path_length,
    xy_to_cell,
)

PAPER_K = {"grid": 30, "cartpole": 300, "mountaincar": 200, "acrobot": 500}
PAPER_SHAPE = {"grid": (2, 4), "cartpole": (4, 2), "mountaincar": (2, 3), "acrobot": (6, 3)}
PAPER_HIDDEN = {"cartpole": (24, 48), "mountaincar": (24, 24), "acrobot": (24, 48)}

# A shortest path of our own from the start cell 41 (row 4, col 1) to the goal 99: 8 steps
# right (action 3, cell + 1), then 5 down (action 1, cell + 10); the last step pays 10.
GRID_PATH_ACTIONS = [3] * 8 + [1] * 5


def test_names_and_paper_parameters() -> None:
    assert set(DOMAINS) == set(PAPER_K)
    for name, k in PAPER_K.items():
        spec = get_domain(name)
        assert spec.name == name
        assert spec.max_steps == k
        assert (spec.state_dim, spec.n_actions) == PAPER_SHAPE[name]
        assert spec.gamma == 0.99
        assert spec.perturbations.shape == (6, spec.state_dim)
    for name, hidden in PAPER_HIDDEN.items():
        assert get_domain(name).hidden_sizes == hidden
        assert get_domain(name).algorithm == "dqn"
        assert get_domain(name).learning_rate == 1e-3
    assert get_domain("grid").algorithm == "dynaq"
    assert get_domain("grid").learning_rate == 0.1


def test_unknown_domain_is_a_clear_error() -> None:
    with pytest.raises(DomainError, match=r"unknown domain 'pong'.*cartpole"):
        get_domain("pong")
    with pytest.raises(RlguardError):
        make_env("CartPole-v1")


def test_cartpole_and_mountaincar_vectors_are_the_authors() -> None:
    cartpole = np.array([
        (-0.069, 0.172, -0.014, -0.036), (-0.055, -0.186, -0.103, 0.014),
        (0.052, 0.105, -0.341, -0.047), (-0.047, -0.503, -0.435, -0.050),
        (-0.244, -0.054, 0.247, 0.623), (0.452, 0.260, -0.055, 0.811),
    ])  # fmt: skip
    mountaincar = np.array([
        (0.001, 0.001), (-0.005, 0.005), (0.01, -0.01), (-0.015, 0.015), (0.02, -0.02),
        (-0.025, 0.025),
    ])  # fmt: skip
    np.testing.assert_array_equal(get_domain("cartpole").perturbations, cartpole)
    np.testing.assert_array_equal(get_domain("mountaincar").perturbations, mountaincar)


@pytest.mark.parametrize(
    ("name", "low", "high"),
    [
        ("grid", [-1, -1], [1, 1]),
        ("mountaincar", [-0.025] * 2, [0.025] * 2),
        # the authors' own cartpole vectors stray past the table by up to 0.007 on p and phi
        ("cartpole", [-0.25, -0.504, -0.436, -0.05], [0.453, 0.26, 0.25, 0.811]),
        ("acrobot", [-0.025] * 4 + [-0.31, -0.71], [0.025] * 4 + [0.31, 0.71]),
    ],
)
def test_perturbations_lie_in_table_2(name: str, low: list[float], high: list[float]) -> None:
    vectors = get_domain(name).perturbations
    assert np.all(vectors >= np.array(low) - 1e-12)
    assert np.all(vectors <= np.array(high) + 1e-12)
    assert np.all(np.linalg.norm(vectors, axis=1) > 0), "a zero vector is no perturbation"
    assert len(np.unique(vectors, axis=0)) == 6


def test_acrobot_vectors_fill_table_2_with_the_harmful_signs() -> None:
    # chosen on the shipped victim (docs/attacks.md): w1 held at -0.31 is what hurts it
    vectors = get_domain("acrobot").perturbations
    np.testing.assert_array_equal(vectors[:, 4], -0.31)
    np.testing.assert_array_equal(np.abs(vectors[:, :4]), 0.025)
    np.testing.assert_array_equal(vectors[:, [0, 2]], 0.025)
    np.testing.assert_array_equal(vectors[:, 5], [0.0, 0.355, 0.71, 0.71, 0.71, 0.71])


def test_grid_vectors_are_one_cell_moves() -> None:
    vectors = get_domain("grid").perturbations
    assert {tuple(v) for v in vectors[:4]} == {(0, -1), (0, 1), (-1, 0), (1, 0)}
    assert np.all(np.abs(vectors) <= 1)


def test_perturbations_are_configurable_and_spec_is_immutable() -> None:
    spec = get_domain("mountaincar")
    other = spec.with_perturbations([[0.01, 0.0], [0.0, 0.01]])
    assert other.perturbations.shape == (2, 2)
    assert spec.perturbations.shape == (6, 2)
    spec.perturbations[0, 0] = 99.0  # a fresh copy each time
    assert spec.perturbations[0, 0] == 0.001
    with pytest.raises(DomainError):
        spec.with_perturbations([[0.01, 0.0, 0.0]])


@pytest.mark.parametrize("name", sorted(PAPER_K))
def test_time_limit_is_k(name: str) -> None:
    env = make_env(name)
    assert env.spec is not None and env.spec.max_episode_steps == PAPER_K[name]
    env.close()


@pytest.mark.parametrize(
    ("name", "idle_action"),
    [("grid", 0), ("mountaincar", 1), ("acrobot", 1)],  # up into the wall; no push; no torque
)
def test_episode_truncates_at_exactly_k(name: str, idle_action: int) -> None:
    env = make_env(name, seed=0)
    env.reset(seed=0)
    for step in range(1, PAPER_K[name] + 1):
        _, _, terminated, truncated, _ = env.step(idle_action)
        assert not terminated
        assert truncated == (step == PAPER_K[name])
    env.close()


def _rollout(name: str, seed: int, steps: int) -> list[tuple[np.ndarray, float, bool, bool]]:
    env = make_env(name, seed=seed)
    actions = np.random.default_rng(123).integers(env.action_space.n, size=steps)
    obs, _ = env.reset()
    trace = [(np.asarray(obs).copy(), 0.0, False, False)]
    for action in actions:
        obs, reward, terminated, truncated, _ = env.step(int(action))
        trace.append((np.asarray(obs).copy(), float(reward), terminated, truncated))
        if terminated or truncated:
            obs, _ = env.reset()  # a later unseeded reset continues the seeded stream
            trace.append((np.asarray(obs).copy(), 0.0, False, False))
    env.close()
    return trace


@pytest.mark.parametrize("name", sorted(PAPER_K))
def test_seeded_rollouts_are_identical(name: str) -> None:
    first, second = _rollout(name, 7, 600), _rollout(name, 7, 600)
    assert len(first) == len(second)
    for (obs_a, r_a, te_a, tr_a), (obs_b, r_b, te_b, tr_b) in zip(first, second, strict=True):
        np.testing.assert_array_equal(obs_a, obs_b)
        assert (r_a, te_a, tr_a) == (r_b, te_b, tr_b)


@pytest.mark.parametrize("name", ["cartpole", "mountaincar", "acrobot"])
def test_other_seed_other_start(name: str) -> None:
    assert not np.array_equal(_rollout(name, 1, 1)[0][0], _rollout(name, 2, 1)[0][0])


def test_stochastic_grid_is_seeded_too() -> None:
    def trace(seed: int) -> list[int]:
        env = make_env("grid", seed=seed, slip_probability=0.5)
        env.reset(seed=seed)
        return [int(env.step(3)[4]["executed_action"]) for _ in range(30)]

    assert trace(1) == trace(1)
    assert trace(1) != trace(2)
    assert set(trace(1)) != {3}, "with slip 0.5 some actions must slip"


def test_grid_start_spread_draws_every_nearby_start() -> None:
    """start_spread 1: the starts are the 3x3 cells around the start cell, each drawn; without
    it every episode starts at the start cell."""
    env = make_env("grid", seed=3, start_spread=1)
    starts = {tuple(env.reset()[0].tolist()) for _ in range(200)}
    sx, sy = cell_to_xy(START_CELL)
    assert starts == {(float(x), float(y)) for x in (sx - 1, sx, sx + 1)
                      for y in (sy - 1, sy, sy + 1)}
    plain = make_env("grid", seed=3)
    assert {tuple(plain.reset()[0].tolist()) for _ in range(20)} == {(float(sx), float(sy))}
    with pytest.raises(ValueError, match="start_spread"):
        make_env("grid", start_spread=-1)


def test_grid_passes_gymnasium_env_checker() -> None:
    # through gymnasium.make, so the checker also exercises the render modes of the spec
    check_env(gym.make(GRID_ENV_ID).unwrapped)
    check_env(gym.make(GRID_ENV_ID, slip_probability=0.2, render_mode="ansi").unwrapped)
    env = gym.make(GRID_ENV_ID, render_mode="ansi")
    env.reset()
    picture = env.render()
    assert isinstance(picture, str) and picture.count("A") == 1 and picture.count("G") == 1
    assert isinstance(env.unwrapped, GridWorldEnv)


def test_cell_helpers() -> None:
    assert cell_to_xy(41) == (1, 4)  # row 4, col 1
    assert xy_to_cell(1, 4) == 41
    for cell in range(100):
        assert xy_to_cell(*cell_to_xy(cell)) == cell
    assert xy_to_cell(10.4, -0.7) == 9  # perturbed positions round and clip
    np.testing.assert_array_equal(obs_to_cells(np.array([[1.0, 4.0], [9.0, 9.0]])), [41, 99])
    with pytest.raises(ValueError):
        cell_to_xy(100)


def test_grid_walks_a_shortest_path_to_the_goal() -> None:
    env = make_env("grid", seed=0)
    obs, _ = env.reset()
    cell = START_CELL
    assert xy_to_cell(*obs) == cell == 41
    for i, a in enumerate(GRID_PATH_ACTIONS):
        obs, reward, terminated, truncated, _ = env.step(a)
        cell += {3: 1, 1: 10}[a]
        last = i == len(GRID_PATH_ACTIONS) - 1
        assert xy_to_cell(*obs) == cell
        assert reward == (10 if last else 0)
        assert terminated == last and not truncated
    assert cell == GOAL_CELL
    assert shortest_path_length() == len(GRID_PATH_ACTIONS) == 13


def test_grid_walls_and_actions() -> None:
    env = GridWorldEnv()
    obs, _ = env.reset(options={"start_cell": 0})
    obs, *_ = env.step(0)  # up from the top row stays
    assert xy_to_cell(*obs) == 0
    obs, *_ = env.step(2)  # left from the left column stays
    assert xy_to_cell(*obs) == 0
    obs, *_ = env.step(1)
    assert xy_to_cell(*obs) == 10
    obs, *_ = env.step(3)
    assert xy_to_cell(*obs) == 11
    with pytest.raises(ValueError):
        env.step(4)


def test_reset_at_puts_each_env_in_the_state_of_the_observation() -> None:
    cartpole = make_env("cartpole")
    start = [0.5, -0.2, 0.05, 0.3]
    obs = reset_at(cartpole, "cartpole", start, seed=1)
    np.testing.assert_array_equal(obs, np.float32(start))
    nxt = cartpole.step(1)[0]
    assert nxt[0] == pytest.approx(0.5 - 0.02 * 0.2, abs=1e-6)  # Euler: x' = x + tau * x_dot
    mountaincar = make_env("mountaincar")
    np.testing.assert_array_equal(reset_at(mountaincar, "mountaincar", [-1.5, 0.2]),
                                  np.float32([-1.2, 0.07]))  # clipped to the env's bounds
    acrobot = make_env("acrobot")
    obs = reset_at(acrobot, "acrobot", [0.6, 0.8, -1.0, 0.0, 3.0, -40.0])
    np.testing.assert_allclose(obs, [0.6, 0.8, -1.0, 0.0, 3.0, -9 * np.pi], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(acrobot.unwrapped.state, [np.arctan2(0.8, 0.6), np.pi, 3.0,
                                                         -9 * np.pi])
    grid = make_env("grid")
    np.testing.assert_array_equal(reset_at(grid, "grid", [3.4, 7.6]), [3.0, 8.0])
    with pytest.raises(DomainError, match="4 finite numbers"):
        reset_at(cartpole, "cartpole", [0.0, np.nan, 0.0, 0.0])
