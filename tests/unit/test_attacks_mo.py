"""The MO attacker: its reward terms, checkpoint round trip, and greedy decisions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from rlguard.simulators.attacks import AttackConfigError, make_attack
from rlguard.simulators.attacks.factory import domain_context
from rlguard.simulators.attacks.multiobjective import (
    AttackerNetwork,
    FlipAttackerNetwork,
    MOAttack,
    save_attacker,
)
from rlguard.simulators.attacks.train_mo import attack_costs, mo_reward
from tests.hand_victims import FunctionVictim


def test_costs_grow_with_the_vector_and_no_attack_is_free() -> None:
    vectors = np.array([[0.1, 0.0], [1.0, 0.0], [0.0, 2.0]])
    costs = attack_costs(vectors, np.array([1.0, 2.0]))
    assert costs[0] == 0.0
    np.testing.assert_allclose(costs[1:], [0.5 + 0.05, 1.0, 1.0])


def test_damage_is_the_victims_td_shortfall() -> None:
    # Expected 10 (V), got 1 and a next state worth 5: shortfall 10 - (1 + 0.9 * 5) = 4.5.
    damage, reward = mo_reward(0.7, 10.0, 1.0, 5.0, False, 0.9, cost=0.6)
    assert damage == pytest.approx(4.5)
    assert reward == pytest.approx(0.7 * 4.5 - 0.3 * 0.6)
    # A terminal next state is worth nothing: the whole expected value is lost.
    assert mo_reward(0.2, 10.0, 1.0, 5.0, True, 0.9, 0.0)[0] == pytest.approx(9.0)
    # No attack and a victim whose value is exact: no damage, no cost.
    assert mo_reward(0.2, 10.0, 1.0, 10.0, False, 0.9, 0.0) == (pytest.approx(0.0),) * 2


def fixed_attacker(choice: int, dim: int = 4, n: int = 7) -> AttackerNetwork:
    net = AttackerNetwork(dim, n, np.zeros(dim), np.ones(dim))
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
        net.layers[-1].bias[choice] = 1.0
    return net


@pytest.mark.parametrize("choice", [0, 3, 6])
def test_checkpoint_round_trip_and_greedy_choice(tmp_path: Path, choice: int) -> None:
    ctx = domain_context("cartpole")
    path = save_attacker(
        tmp_path / "a.pt",
        fixed_attacker(choice),
        domain="cartpole",
        w=0.7,
        vectors=ctx.vectors,
        metadata={"seed": 1},
    )
    attack = make_attack("mo-0.7", "cartpole", seed=0, path=path)
    assert isinstance(attack, MOAttack) and attack.name == "mo-0.7"
    victim = FunctionVictim("cartpole", 2, lambda obs: [0.0, 1.0])
    d = attack.decide(np.zeros(4), victim)
    assert d.attacked == (choice > 0) and d.index == choice
    if choice:
        np.testing.assert_allclose(d.delta, ctx.vectors[choice - 1])


def test_checkpoint_of_another_domain_or_weight_is_refused(tmp_path: Path) -> None:
    ctx = domain_context("cartpole")
    path = save_attacker(
        tmp_path / "a.pt",
        fixed_attacker(1),
        domain="cartpole",
        w=0.7,
        vectors=ctx.vectors,
        metadata={},
    )
    with pytest.raises(AttackConfigError, match="w="):
        make_attack("mo-0.2", "cartpole", path=path)
    with pytest.raises(AttackConfigError, match="trained on another perturbation set"):
        make_attack("mo-0.7", "cartpole", path=path, vectors=ctx.vectors * 2)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(AttackConfigError, match="readable"):
        make_attack("mo-0.7", "cartpole", path=tmp_path / "junk.pt")


def test_missing_checkpoint_says_how_to_train(tmp_path: Path) -> None:
    with pytest.raises(AttackConfigError, match=r"train-attacker --env cartpole --w 0\.2"):
        make_attack("mo-0.2", "cartpole", path=tmp_path / "none.pt")


@pytest.mark.slow
def test_short_training_writes_a_loadable_attacker(tmp_path: Path) -> None:
    from rlguard.simulators.attacks.train_mo import train_mo_attacker

    result = train_mo_attacker(
        "cartpole", 0.7, seed=0, steps=2_500, path=tmp_path / "c.pt", progress=False
    )
    attack = make_attack("mo-0.7", "cartpole", path=result.path)
    assert isinstance(attack, MOAttack)


def test_damage_is_divided_by_its_unit_and_the_cost_is_not() -> None:
    damage, reward = mo_reward(0.2, 10.0, 1.0, 5.0, False, 0.9, cost=0.5, unit=0.1)
    assert damage == pytest.approx(4.5)  # reported in victim units
    assert reward == pytest.approx(0.2 * 45.0 - 0.8 * 0.5)


def test_reward_damage_is_the_victims_lost_reward() -> None:
    # Zero-sum: the victim's value estimates play no part.
    damage, reward = mo_reward(0.7, 10.0, -1.0, 5.0, False, 0.9, cost=0.6, unit=0.5, kind="reward")
    assert damage == pytest.approx(1.0)
    assert reward == pytest.approx(0.7 * 2.0 - 0.3 * 0.6)


def test_damage_unit_is_the_measured_mean_flip_loss() -> None:
    from rlguard.simulators.attacks.domain_stats import DOMAIN_STATS
    from rlguard.simulators.attacks.train_mo import damage_unit

    for domain in ("grid", "cartpole", "mountaincar", "acrobot"):
        unit = damage_unit(domain, "flip")
        assert unit == DOMAIN_STATS[domain]["flip_loss_mean"] and 0.0 < unit < 1.0
        assert damage_unit(domain, "victim") == 1.0
    with pytest.raises(AttackConfigError, match="damage unit"):
        damage_unit("acrobot", "episode")


def flip_reading_attacker(vectors: np.ndarray) -> FlipAttackerNetwork:
    # No hidden layer, one scorer for every choice: Q(k) = flip loss of k - 0.5 * 1[k > 0].
    net = FlipAttackerNetwork(2, vectors, np.zeros(2), np.ones(2), hidden=())
    with torch.no_grad():
        layer = net.layers[-1]
        layer.weight.zero_()
        layer.bias.zero_()
        layer.weight[0, 3] = 1.0  # per-choice input: p, v, t / K, loss, 1[attack], v_k / std
        layer.weight[0, 4] = -0.5
    return net


@pytest.mark.parametrize(("unit", "expected"), [(1.0, 4), (4.0, 0)])
def test_flip_inputs_reach_the_attacker_in_damage_units(
    tmp_path: Path, unit: float, expected: int
) -> None:
    # The victim's flip losses at p = 0 are [0, 0, 0.1, 1.0, 0.1, 1.0] (test_attacks_base): in
    # unit 1 vector 4 (the first of the best) is worth more than not attacking (1.0 - 0.5 > 0),
    # in unit 4 none is (0.25 - 0.5).
    ctx = domain_context("mountaincar")
    path = save_attacker(
        tmp_path / "f.pt",
        flip_reading_attacker(ctx.vectors),
        domain="mountaincar",
        w=0.2,
        vectors=ctx.vectors,
        metadata={},
        inputs="flips",
        unit=unit,
    )
    attack = make_attack("mo-0.2", "mountaincar", seed=0, path=path)
    victim = FunctionVictim(
        "mountaincar", 3, lambda o: [1 - 10 * o[0], 0.9 + 20 * o[0], -100 * o[0]]
    )
    d = attack.decide(np.zeros(2), victim)
    assert d.index == expected and d.attacked == (expected > 0)
