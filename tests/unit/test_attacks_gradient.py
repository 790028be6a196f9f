"""FGSM and PGD stay inside the L-inf ball and lower the Q-value of the victim's chosen action."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from rlguard.simulators.attacks import INDEX_GRADIENT, AttackConfigError, make_attack, perceive
from tests.hand_victims import FunctionVictim, TorchVictim, tiny_mlp

STD = np.array([0.5, 0.8, 0.1, 0.6])


def linear_victim() -> TorchVictim:
    torch.manual_seed(3)
    return TorchVictim("cartpole", nn.Linear(4, 2))


def chosen_q(victim: TorchVictim, obs: np.ndarray, action: int) -> float:
    return float(victim.q_values(obs)[action])


@pytest.mark.parametrize("name", ["fgsm", "pgd"])
@pytest.mark.parametrize(
    "make_victim", [linear_victim, lambda: TorchVictim("cartpole", tiny_mlp(4, 2, seed=1))]
)
def test_inside_ball_and_lowers_chosen_q(name: str, make_victim: object) -> None:
    victim = make_victim()  # type: ignore[operator]
    eps = 0.3
    attack = make_attack(name, "cartpole", seed=0, victim=victim, epsilon=eps, state_std=STD)
    rng = np.random.default_rng(0)
    lowered = 0
    for _ in range(40):
        obs = rng.normal(0, 0.3, size=4)
        a = victim.act(obs)
        d = attack.decide(obs, victim)
        assert d.attacked and d.index == INDEX_GRADIENT
        assert np.all(np.abs(d.delta) <= eps * STD + 1e-12)
        before, after = chosen_q(victim, obs, a), chosen_q(victim, perceive(obs, d), a)
        if name == "pgd" or make_victim is linear_victim:
            assert after <= before + 1e-6  # PGD keeps the best iterate; FGSM exact on linear Q
        lowered += after < before - 1e-6
    assert lowered >= 35


def test_fgsm_on_linear_q_is_the_signed_gradient_corner() -> None:
    victim = linear_victim()
    obs = np.array([0.1, -0.2, 0.05, 0.3])
    a = victim.act(obs)
    weight = victim.network.weight.detach().numpy()[a]
    d = make_attack("fgsm", "cartpole", victim=victim, epsilon=0.5, state_std=STD).decide(
        obs, victim
    )
    np.testing.assert_allclose(d.delta, -0.5 * STD * np.sign(weight), rtol=1e-6)


def test_pgd_at_least_as_strong_as_fgsm_on_linear_q() -> None:
    victim = linear_victim()
    obs = np.array([0.1, -0.2, 0.05, 0.3])
    a = victim.act(obs)
    f = make_attack("fgsm", "cartpole", victim=victim, epsilon=0.2, state_std=STD)
    p = make_attack("pgd", "cartpole", victim=victim, epsilon=0.2, state_std=STD, steps=20)
    qf = chosen_q(victim, perceive(obs, f.decide(obs, victim)), a)
    qp = chosen_q(victim, perceive(obs, p.decide(obs, victim)), a)
    assert qp <= qf + 1e-5


def test_victim_without_network_is_refused() -> None:
    no_gradient = FunctionVictim("cartpole", 2, lambda obs: [0.0, 1.0])
    with pytest.raises(AttackConfigError, match="network"):
        make_attack("pgd", "cartpole", victim=no_gradient, epsilon=0.1, state_std=STD)


def test_mismatched_differentiable_path_is_refused() -> None:
    victim = linear_victim()

    class Liar(TorchVictim):
        def q_values(self, obs: object) -> np.ndarray:
            return super().q_values(obs) + 1.0

    liar = Liar("cartpole", victim.network)
    attack = make_attack("fgsm", "cartpole", victim=liar, epsilon=0.1, state_std=STD)
    with pytest.raises(AttackConfigError, match="reproduce"):
        attack.decide(np.zeros(4), liar)


def test_bad_epsilon_or_std_is_refused() -> None:
    with pytest.raises(AttackConfigError):
        make_attack("fgsm", "cartpole", epsilon=-1.0, state_std=STD)
    with pytest.raises(AttackConfigError):
        make_attack("fgsm", "cartpole", epsilon=0.1, state_std=[1.0, 2.0])
