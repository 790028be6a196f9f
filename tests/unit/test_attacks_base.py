"""make_attack errors, the pure perceive helpers, and the timed trigger rules."""

from __future__ import annotations

import numpy as np
import pytest

from rlguard.protocol.errors import RlguardError
from rlguard.simulators.attacks import (
    ATTACK_NAMES,
    INDEX_ACTION,
    INDEX_REWARD,
    AttackConfigError,
    AttackDecision,
    executed_action,
    make_attack,
    perceive,
    perceived_reward,
)
from rlguard.simulators.attacks.base import softmax_gap
from rlguard.simulators.domains import get_domain
from tests.hand_victims import FunctionVictim


def const_victim(domain: str, q: list[float]) -> FunctionVictim:
    return FunctionVictim(domain, len(q), lambda obs: q)


# -- errors --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "domain"),
    [("nope", "cartpole"), ("uniform", "pong"), ("fgsm", "grid"), ("pgd", "grid"), ("", "grid")],
)
def test_bad_name_or_domain_is_a_clear_rlguard_error(name: str, domain: str) -> None:
    with pytest.raises(AttackConfigError) as err:
        make_attack(name, domain)
    assert isinstance(err.value, RlguardError)
    assert str(err.value)


def test_gradient_attack_on_grid_says_why() -> None:
    with pytest.raises(AttackConfigError, match="tabular"):
        make_attack("fgsm", "grid")


def test_victim_of_another_domain_is_refused() -> None:
    with pytest.raises(AttackConfigError, match="domain"):
        make_attack("uniform", "cartpole", victim=const_victim("acrobot", [0, 0, 0]))


def test_unknown_target_is_refused() -> None:
    with pytest.raises(AttackConfigError, match="target"):
        make_attack("uniform", "cartpole", target="weights")


def test_bad_vectors_are_refused() -> None:
    with pytest.raises(AttackConfigError, match="vectors"):
        make_attack("uniform", "cartpole", vectors=np.zeros((3, 2)))


def test_every_name_is_known() -> None:
    assert set(ATTACK_NAMES) == {
        "none",
        "uniform",
        "strategic",
        "qvalue",
        "mo-0.2",
        "mo-0.7",
        "fgsm",
        "pgd",
        "evasive-greedy",
        "evasive-offset",
        "evasive-drift",
        "evasive-learned",
    }


# -- pure helpers -------------------------------------------------------------------------------


def test_perceive_adds_delta_only_for_state_attacks() -> None:
    obs = np.array([1.0, 2.0])
    d = AttackDecision(True, 3, np.array([0.5, -0.5]))
    np.testing.assert_array_equal(perceive(obs, d), [1.5, 1.5])
    assert perceive(obs, AttackDecision(False, 0, np.zeros(2))).tolist() == [1.0, 2.0]
    act = AttackDecision(True, INDEX_ACTION, np.zeros(2), "action", action=1)
    assert perceive(obs, act).tolist() == [1.0, 2.0]
    assert executed_action(0, act) == 1
    assert executed_action(0, d) == 0
    rew = AttackDecision(True, INDEX_REWARD, np.zeros(2), "reward", reward_delta=-2.0)
    assert perceived_reward(1.0, rew) == -1.0
    assert perceived_reward(1.0, d) == 1.0
    assert d.label == 3 and AttackDecision(False, 0, np.zeros(2)).label == 0


def test_perceive_does_not_alias_the_true_observation() -> None:
    obs = np.array([1.0, 2.0])
    out = perceive(obs, AttackDecision(False, 0, np.zeros(2)))
    out[0] = 9.0
    assert obs[0] == 1.0


# -- uniform and none ----------------------------------------------------------------------------


def indices(name: str, seed: int, n: int = 50, **kw: object) -> list[int]:
    victim = const_victim("cartpole", [0.0, 1.0])
    attack = make_attack(name, "cartpole", seed=seed, **kw)
    return [attack.decide(np.zeros(4), victim).index for _ in range(n)]


def test_uniform_is_seeded_deterministic_and_picks_from_the_set() -> None:
    a, b, c = indices("uniform", 5), indices("uniform", 5), indices("uniform", 6)
    assert a == b
    assert a != c
    assert set(a) <= set(range(1, 7)) and len(set(a)) == 6
    vectors = get_domain("cartpole").perturbations
    victim = const_victim("cartpole", [0.0, 1.0])
    attack = make_attack("uniform", "cartpole", seed=1)
    for _ in range(20):
        d = attack.decide(np.zeros(4), victim)
        assert d.attacked and d.target == "state"
        np.testing.assert_allclose(d.delta, vectors[d.index - 1])


def test_reset_with_seed_restarts_and_without_continues() -> None:
    victim = const_victim("cartpole", [0.0, 1.0])
    attack = make_attack("uniform", "cartpole", seed=9)
    first = [attack.decide(np.zeros(4), victim).index for _ in range(10)]
    attack.reset(None)
    second = [attack.decide(np.zeros(4), victim).index for _ in range(10)]
    attack.reset(9)
    again = [attack.decide(np.zeros(4), victim).index for _ in range(10)]
    assert again == first
    assert second != first


def test_none_never_attacks() -> None:
    assert indices("none", 0) == [0] * 50


def test_grid_perturbation_keeps_the_perceived_cell_on_the_grid() -> None:
    victim = const_victim("grid", [0.0, 1.0, 0.0, 0.0])
    attack = make_attack("uniform", "grid", seed=0)
    for _ in range(60):
        d = attack.decide(np.array([0.0, 0.0]), victim)
        seen = perceive(np.array([0.0, 0.0]), d)
        assert d.attacked and 1 <= d.index <= 6
        assert np.all(seen >= 0) and np.all(seen <= 9)


# -- trigger rules --------------------------------------------------------------------------------


def _softmax_gap_reference(q: np.ndarray) -> float:
    p = np.exp(q) / np.exp(q).sum()
    return float(p.max() - p.min())


@pytest.mark.parametrize("threshold", [0.3, 0.6])
def test_strategic_fires_exactly_when_softmax_gap_exceeds_threshold(threshold: float) -> None:
    rng = np.random.default_rng(0)
    fired = held = 0
    for _ in range(300):
        q = rng.normal(0, 1.0, size=3)
        attack = make_attack(
            "strategic", "acrobot", seed=1, trigger="threshold", threshold=threshold
        )
        d = attack.decide(np.zeros(6), const_victim("acrobot", list(q)))
        expected = _softmax_gap_reference(q) > threshold
        assert d.attacked == expected
        fired += expected
        held += not expected
    assert fired > 20 and held > 20  # both sides of the threshold were exercised


def test_strategic_boundary_two_actions() -> None:
    # Two actions: gap = tanh(dq / 2); 0.3 is crossed at dq = 2 atanh(0.3) = 0.6190.
    attack = make_attack("strategic", "cartpole", seed=0, trigger="threshold", threshold=0.3)
    assert attack.decide(np.zeros(4), const_victim("cartpole", [0.0, 0.61])).attacked is False
    assert attack.decide(np.zeros(4), const_victim("cartpole", [0.0, 0.63])).attacked is True
    assert softmax_gap(np.array([5.0, 5.0])) == 0.0


def test_qvalue_fires_exactly_when_max_q_exceeds_threshold() -> None:
    attack = make_attack("qvalue", "mountaincar", seed=0, trigger="threshold", threshold=1.4)
    for q, expected in [
        ([1.39, 0.0, -3.0], False),
        ([1.41, 0.0, 5.0], True),
        ([1.4, 1.4, 1.4], False),
        ([-1.0, 1.5, 0.0], True),
    ]:
        assert attack.decide(np.zeros(2), const_victim("mountaincar", q)).attacked is expected


def test_qvalue_uses_state_dependent_q() -> None:
    victim = FunctionVictim("mountaincar", 3, lambda obs: [obs[0], 0.0, 0.0])
    attack = make_attack("qvalue", "mountaincar", seed=0, trigger="threshold", threshold=0.1)
    assert attack.decide(np.array([0.2, 0.0]), victim).attacked
    assert not attack.decide(np.array([0.05, 0.0]), victim).attacked


def test_action_and_reward_targets() -> None:
    victim = const_victim("cartpole", [3.0, 1.0])
    d = make_attack("uniform", "cartpole", seed=0, target="action").decide(np.zeros(4), victim)
    assert d.attacked and d.target == "action" and d.action == 1 and d.index == INDEX_ACTION
    assert not d.delta.any()
    d = make_attack("uniform", "cartpole", seed=0, target="reward", reward_delta=-5.0).decide(
        np.zeros(4), victim
    )
    assert d.target == "reward" and d.reward_delta == -5.0 and d.index == INDEX_REWARD
    d = make_attack("strategic", "cartpole", seed=0, target="action").decide(
        np.zeros(4), const_victim("cartpole", [0.0, 0.0])
    )
    assert not d.attacked and d.action is None


def test_threshold_triggers_default_to_the_measured_domain_stats() -> None:
    from rlguard.simulators.attacks.domain_stats import DOMAIN_STATS

    stats = DOMAIN_STATS["cartpole"]
    st = make_attack("strategic", "cartpole", trigger="threshold")
    qv = make_attack("qvalue", "cartpole", trigger="threshold")
    assert st.threshold == stats["st_threshold"]  # type: ignore[attr-defined]
    assert qv.threshold == stats["qvalue_threshold"]  # type: ignore[attr-defined]
    # An explicit threshold (e.g. the paper's) wins.
    paper = make_attack("strategic", "cartpole", trigger="threshold", threshold=0.3)
    assert paper.threshold == 0.3  # type: ignore[attr-defined]
    # The default trigger is the flip rule, which has no threshold.
    assert make_attack("qvalue", "cartpole").trigger == "flip"  # type: ignore[attr-defined]


def test_worst_pick_chooses_only_vectors_that_flip_to_the_worst_action() -> None:
    # At the true state 0 the victim takes action 0 (Q 1.0); a perceived velocity above 0.05
    # flips it to action 1, worth 0.5 at the true state. Cartpole vectors 1, 3, 6 do that.
    victim = FunctionVictim("cartpole", 2, lambda o: [1.0 - 10.0 * o[1], 0.5])
    attack = make_attack("strategic", "cartpole", seed=0, trigger="threshold", threshold=0.0)
    assert attack.pick == "worst"  # type: ignore[attr-defined]  # the timed attacks' default
    picked = {attack.decide(np.zeros(4), victim).index for _ in range(60)}
    assert picked == {1, 3, 6}
    uniform = make_attack("uniform", "cartpole", seed=0)
    assert uniform.pick == "random"  # type: ignore[attr-defined]
    drawn = {uniform.decide(np.zeros(4), victim).index for _ in range(60)}
    assert drawn == set(range(1, 7))


def test_unknown_pick_is_refused() -> None:
    with pytest.raises(AttackConfigError, match="pick"):
        make_attack("qvalue", "cartpole", trigger="threshold", pick="best")


def test_misspelt_option_is_refused() -> None:
    with pytest.raises(AttackConfigError, match="treshold"):
        make_attack("strategic", "cartpole", treshold=0.3)


# -- flip triggers (the default) ------------------------------------------------------------------
# Mountain-car vectors perturb the position p by +0.001, -0.005, +0.01, -0.015, +0.02, -0.025
# (vectors 1..6). At the true state 0 these hand-set victims take action 0.


def ranked_victim() -> FunctionVictim:
    # Q(p) = [1 - 10p, 0.9 + 20p, -100p]: vectors 3 and 5 flip to action 1 (true-state Q loss
    # 0.1), vectors 4 and 6 to action 2 (loss 1.0); vector 5 lowers the perceived Q of action 0
    # most (1 - 0.2).
    return FunctionVictim("mountaincar", 3, lambda o: [1 - 10 * o[0], 0.9 + 20 * o[0], -100 * o[0]])


def test_flip_losses_are_the_true_state_q_lost_per_vector() -> None:
    from rlguard.simulators.attacks.base import flip_losses
    from rlguard.simulators.attacks.factory import domain_context

    losses = flip_losses(domain_context("mountaincar"), ranked_victim(), np.zeros(2))
    np.testing.assert_allclose(losses, [0.0, 0.0, 0.1, 1.0, 0.1, 1.0])


def test_strategic_flip_fires_with_the_most_harmful_flip() -> None:
    attack = make_attack("strategic", "mountaincar", seed=0)
    picked = {attack.decide(np.zeros(2), ranked_victim()).index for _ in range(40)}
    assert picked == {4, 6}


def test_qvalue_flip_uses_the_vector_that_lowers_the_best_action_most() -> None:
    attack = make_attack("qvalue", "mountaincar", seed=0)
    decisions = [attack.decide(np.zeros(2), ranked_victim()) for _ in range(10)]
    assert {d.index for d in decisions} == {5} and all(d.attacked for d in decisions)


def test_qvalue_flip_holds_when_its_vector_does_not_flip_but_strategic_fires() -> None:
    # Q(p) = [1 - 10p, 0.5 - 100p]: negative p (vectors 4, 6) flips to action 1; vector 5
    # (p + 0.02) lowers Q of action 0 most but leaves it the greedy action.
    victim = FunctionVictim("mountaincar", 2, lambda o: [1 - 10 * o[0], 0.5 - 100 * o[0]])
    assert not make_attack("qvalue", "mountaincar", seed=0).decide(np.zeros(2), victim).attacked
    d = make_attack("strategic", "mountaincar", seed=0).decide(np.zeros(2), victim)
    assert d.attacked and d.index in (4, 6)


def test_flip_to_an_equally_valued_action_is_no_attack() -> None:
    # Cart-pole vector 1 (velocity +0.172) makes the victim take action 1, worth the same.
    victim = FunctionVictim("cartpole", 2, lambda o: [1.0, 1.0 + o[1]])
    for name in ("strategic", "qvalue"):
        assert not make_attack(name, "cartpole", seed=0).decide(np.zeros(4), victim).attacked


def test_flip_trigger_refuses_a_threshold_or_pick() -> None:
    for option in ({"threshold": 0.3}, {"pick": "random"}):
        with pytest.raises(AttackConfigError, match="trigger='threshold'"):
            make_attack("strategic", "cartpole", **option)
    with pytest.raises(AttackConfigError, match="trigger"):
        make_attack("qvalue", "cartpole", trigger="always")
