"""AttackedEnv and a manual proxy-style loop built on `perceive` agree step for step."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from rlguard.simulators.attacks import executed_action, make_attack, perceive, perceived_reward
from rlguard.simulators.attacks.wrappers import AttackedEnv
from rlguard.simulators.domains import make_env
from tests.hand_victims import FunctionVictim, TorchVictim, tiny_mlp

Trace = list[tuple[Any, ...]]


def pole_victim() -> FunctionVictim:
    # A hand-set Q that balances the pole fairly well: prefer pushing the way the pole falls.
    def q(o: np.ndarray) -> list[float]:
        lean = 5.0 * (o[2] + 0.5 * o[3])
        return [-lean, lean]

    return FunctionVictim("cartpole", 2, q)


def wrapper_trace(
    domain: str, victim: Any, name: str, seed: int, episodes: int, **kw: Any
) -> Trace:
    env = AttackedEnv(
        make_env(domain, seed=seed), make_attack(name, domain, seed=seed, **kw), victim
    )
    trace: Trace = []
    for _ in range(episodes):
        seen, info = env.reset()
        done = False
        while not done:
            a = victim.act(seen)
            d = info["attack"]
            seen, r, term, trunc, info = env.step(a)
            trace.append(
                (
                    d.index,
                    tuple(d.delta),
                    info["executed_action"],
                    tuple(seen),
                    r,
                    info["reward_true"],
                    tuple(info["obs_true"]),
                )
            )
            done = term or trunc
    return trace


def manual_trace(domain: str, victim: Any, name: str, seed: int, episodes: int, **kw: Any) -> Trace:
    # What the attacker-proxy does, one message at a time.
    env = make_env(domain, seed=seed)
    strategy = make_attack(name, domain, seed=seed, **kw)
    trace: Trace = []
    for _ in range(episodes):
        obs, _ = env.reset()
        strategy.reset(None)
        d = strategy.decide(np.asarray(obs, dtype=np.float64), victim)
        seen = perceive(obs, d)
        done = False
        while not done:
            a = executed_action(victim.act(seen), d)
            obs, r, term, trunc, _ = env.step(a)
            prev, d = d, strategy.decide(np.asarray(obs, dtype=np.float64), victim)
            seen = perceive(obs, d)
            trace.append(
                (
                    prev.index,
                    tuple(prev.delta),
                    a,
                    tuple(seen),
                    perceived_reward(float(r), d),
                    float(r),
                    tuple(np.asarray(obs, float)),
                )
            )
            done = term or trunc
    return trace


@pytest.mark.parametrize("target", ["state", "action", "reward"])
@pytest.mark.parametrize(
    ("name", "options"),
    [
        ("uniform", {}),
        ("strategic", {}),
        ("qvalue", {}),
        ("strategic", {"trigger": "threshold", "threshold": 0.3}),
    ],
)
def test_wrapper_matches_manual_loop_cartpole(
    name: str, options: dict[str, Any], target: str
) -> None:
    victim = pole_victim()
    kw = {"target": target, **options}
    a = wrapper_trace("cartpole", victim, name, 11, 4, **kw)
    b = manual_trace("cartpole", victim, name, 11, 4, **kw)
    assert len(a) > 20
    assert a == b
    attacked = sum(row[0] != 0 for row in a)
    if name != "uniform":  # the trigger fired and, on the state target, also held back
        assert 0 < attacked <= len(a)
        assert target != "state" or attacked < len(a)


def test_wrapper_matches_manual_loop_grid() -> None:
    victim = FunctionVictim("grid", 4, lambda obs: [0.0, obs[1] * 0.1, 0.0, obs[0] * 0.1 + 0.05])
    a = wrapper_trace("grid", victim, "uniform", 3, 3)
    b = manual_trace("grid", victim, "uniform", 3, 3)
    assert len(a) > 10 and a == b


def test_different_seed_changes_the_run() -> None:
    victim = TorchVictim("cartpole", tiny_mlp(4, 2, seed=2))
    assert wrapper_trace("cartpole", victim, "uniform", 11, 2) != wrapper_trace(
        "cartpole", victim, "uniform", 12, 2
    )


def test_info_carries_ground_truth_and_true_observation() -> None:
    victim = TorchVictim("cartpole", tiny_mlp(4, 2, seed=2))
    env = AttackedEnv(
        make_env("cartpole", seed=1), make_attack("uniform", "cartpole", seed=1), victim
    )
    seen, info = env.reset()
    d = info["attack"]
    assert d.attacked and 1 <= d.index <= 6
    np.testing.assert_allclose(seen, info["obs_true"] + d.delta)


def test_wrapper_matches_manual_loop_for_an_mo_attacker(tmp_path: Any) -> None:
    # A random attacker net: its choices depend on the state and on the episode step it counts.
    import torch

    from rlguard.simulators.attacks.factory import domain_context
    from rlguard.simulators.attacks.multiobjective import AttackerNetwork, save_attacker

    torch.manual_seed(4)
    net = AttackerNetwork(4, 7, np.zeros(4), np.full(4, 0.1))
    path = save_attacker(
        tmp_path / "mo.pt",
        net,
        domain="cartpole",
        w=0.2,
        vectors=domain_context("cartpole").vectors,
        metadata={},
    )
    victim = pole_victim()
    a = wrapper_trace("cartpole", victim, "mo-0.2", 5, 3, path=path)
    b = manual_trace("cartpole", victim, "mo-0.2", 5, 3, path=path)
    assert len(a) > 20 and a == b
    assert len({row[0] for row in a}) > 1
