"""The hand-written controllers: they solve their domains, and behave as victims everywhere."""

from __future__ import annotations

import numpy as np
import pytest

from rlguard.simulators.domains import make_env
from rlguard.simulators.errors import DomainError
from rlguard.simulators.heuristics import heuristic_victim
from rlguard.simulators.victims import load_victim, policy_identity

# Mean return over these 10 episodes must reach this: about 10% under what the controllers
# get (mountaincar -129.4, acrobot -87.5; the shipped DQNs: -119 and -85), and the maxima of
# the grid (its goal pays 10) and CartPole (300 steps).
SOLVED = {"grid": 10.0, "cartpole": 300.0, "mountaincar": -142.0, "acrobot": -96.0}


@pytest.mark.parametrize("domain", sorted(SOLVED))
def test_controller_solves_its_domain(domain: str) -> None:
    victim = load_victim(domain, "heuristic")
    env = make_env(domain, seed=123)
    returns, lengths = [], []
    for _ in range(10):
        obs, _ = env.reset()
        total, steps, done = 0.0, 0, False
        while not done and steps < 1000:
            obs, reward, terminated, truncated, _ = env.step(victim.act(obs))
            total, steps, done = total + float(reward), steps + 1, terminated or truncated
        returns.append(total)
        lengths.append(steps)
    assert np.mean(returns) >= SOLVED[domain]
    if domain == "grid":
        assert set(lengths) == {13}  # a shortest path from cell 41: 5 down and 8 right


def test_q_values_are_the_preferences_and_act_is_their_argmax() -> None:
    mc = heuristic_victim("mountaincar")
    batch = np.array([[-0.5, 0.01], [-0.5, -0.01], [-0.5, 0.0]])
    q = mc.q_values(batch)
    assert q.shape == (3, 3)
    assert [mc.act(o) for o in batch] == [2, 0, 0]  # with the velocity; at rest, left
    np.testing.assert_array_equal(mc.q_values(batch[0]), q[0])
    grid = heuristic_victim("grid")
    assert grid.act(np.array([1.0, 4.0])) == 3  # 8 columns left, 5 rows: right
    assert grid.act(np.array([9.0, 4.0])) == 1  # last column: down
    assert policy_identity("acrobot", "heuristic") == "heuristic:acrobot"


def test_unknown_domain_is_a_clear_error() -> None:
    with pytest.raises(DomainError, match="unknown domain 'pong'"):
        heuristic_victim("pong")
