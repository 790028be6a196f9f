"""The attack table's records: paired return drop, its standard error, the grid's steps to goal;
and, on the shipped victims and attackers, that the acrobot attacks hurt."""

from __future__ import annotations

import numpy as np
import pytest

from rlguard.simulators.attacks.evaluate import RunResult, compare, markdown_table


def result(returns: list[float], lengths: list[int], terminated: list[bool]) -> RunResult:
    return RunResult(returns, lengths, terminated, attacked_steps=sum(lengths) // 2)


def test_drop_is_paired_by_episode() -> None:
    # Clean returns vary a lot between episodes, the attack costs each one 10: the paired drop
    # has no spread, so it hurts although the unpaired means' spreads overlap.
    clean = result([-50.0, -150.0, -100.0], [50, 150, 100], [True] * 3)
    attacked = result([-60.0, -160.0, -110.0], [60, 160, 110], [True] * 3)
    r = compare("acrobot", "x", clean, attacked)
    assert r["return_drop"] == 10.0 and r["return_drop_se"] == 0.0 and r["hurts"] is True
    assert r["clean_return_std"] == pytest.approx(np.std([-50, -150, -100]), abs=1e-3)
    assert r["clean_length"] == 100.0 and r["attacked_length"] == 110.0
    assert r["attacked_fraction"] == pytest.approx((330 // 2) / 330, abs=1e-4)
    assert "clean_steps_to_goal" not in r  # only the grid's return is capped at the goal


def test_a_drop_within_noise_does_not_hurt() -> None:
    clean = result([-80.0, -100.0, -90.0, -95.0], [1] * 4, [True] * 4)
    attacked = result([-100.0, -80.0, -95.0, -91.0], [1] * 4, [True] * 4)
    r = compare("acrobot", "x", clean, attacked)
    assert r["return_drop"] == pytest.approx(0.25)
    assert r["return_drop_se"] == pytest.approx(np.std([20, -20, 5, -4], ddof=1) / 2, abs=1e-3)
    assert r["hurts"] is False


def test_grid_reports_steps_to_goal_of_the_episodes_that_reach_it() -> None:
    clean = result([10.0, 10.0], [13, 13], [True, True])
    attacked = result([10.0, 0.0], [17, 30], [True, False])
    r = compare("grid", "x", clean, attacked)
    assert r["clean_steps_to_goal"] == 13.0 and r["attacked_steps_to_goal"] == 17.0
    assert r["clean_goal_fraction"] == 1.0 and r["attacked_goal_fraction"] == 0.5
    missed = compare("grid", "x", clean, result([0.0, 0.0], [30, 30], [False, False]))
    assert missed["attacked_steps_to_goal"] is None and missed["attacked_goal_fraction"] == 0.0
    table = markdown_table([r, missed])
    # 23 of 47 steps attacked (the helper attacks half, rounded down).
    row = "| grid | x | 10.00 | 5.00 | 5.00 +- 5.00 | no | 0.489 | 13.0 -> 17.0 (100% -> 50%) |"
    assert row in table
    assert "13.0 -> - (100% -> 0%)" in table


# -- the shipped acrobot victim and attackers ------------------------------------------------------
# Before the flip triggers and the MO damage unit, none of these lowered acrobot's return
# (docs/attacks.md). Runs are seeded and paired with clean ones on the same env seeds.


def acrobot_drop(name: str, episodes: int) -> dict[str, object]:
    import torch

    from rlguard.simulators.attacks import make_attack
    from rlguard.simulators.attacks.evaluate import TABLE_SEED, run
    from rlguard.simulators.victims import load_victim

    torch.set_num_threads(1)
    victim = load_victim("acrobot")
    clean = run("acrobot", make_attack("none", "acrobot"), victim, episodes, TABLE_SEED)
    attack = make_attack(name, "acrobot", seed=TABLE_SEED, victim=victim)
    return compare("acrobot", name, clean, run("acrobot", attack, victim, episodes, TABLE_SEED))


@pytest.mark.parametrize("name", ["strategic", "qvalue", "mo-0.7"])
def test_acrobot_attacks_lower_the_return_in_five_episodes(name: str) -> None:
    r = acrobot_drop(name, 5)
    # Clean returns have a std of ~40 per episode: 50 is over twice the noise of a 5-episode mean.
    assert float(r["return_drop"]) > 50.0, r  # type: ignore[arg-type]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["strategic", "qvalue", "mo-0.2", "mo-0.7"])
def test_acrobot_attacks_hurt_over_the_tables_episodes(name: str) -> None:
    r = acrobot_drop(name, 20)
    assert r["hurts"] is True, r  # paired drop above 2 standard errors
