"""`rlguard.monitor.recovery`: the reconstruction with a shipped partition's forward model, on real
episodes of the shipped victims under real attacks."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from rlguard.monitor.partition import Partition
from rlguard.monitor.recovery import PerturbationBudget, Reconstructor, RecoveryError
from rlguard.monitor.scores import DynamicsScore
from rlguard.simulators.attacks import make_attack
from rlguard.simulators.attacks.factory import threat_budget
from rlguard.simulators.attacks.wrappers import AttackedEnv
from rlguard.simulators.domains import make_env
from rlguard.simulators.victims import load_victim

SHIPPED = Path(__file__).resolve().parents[2] / "monitor" / "partitions"
SEED = 20_000


def _reconstructor(domain: str) -> Reconstructor:
    partition = Partition.load(SHIPPED / f"{domain}.npz")
    return Reconstructor.from_partition(partition, PerturbationBudget(**threat_budget(domain)))


@pytest.mark.parametrize("domain", ["cartpole", "mountaincar"])
def test_uniform_attack_is_undone(domain: str) -> None:
    """Every step perturbed by a vector of the set: the estimate is the true state (up to the
    model's residual), while the observation is off by the vector."""
    est_err, obs_err, *_ = _run_episode(domain, "uniform", _reconstructor(domain), None)
    vectors = np.abs(PerturbationBudget(**threat_budget(domain)).vectors).max(axis=1)
    assert min(obs_err) >= vectors.min() - 1e-6  # the attack did perturb every step
    assert np.mean(est_err) < 0.05 * np.mean(obs_err)
    assert max(est_err) < 0.5 * np.median(obs_err)


def test_unflagged_steps_are_the_observation_itself() -> None:
    rec = _reconstructor("cartpole")
    rec.reset([0.01, 0.0, 0.02, 0.0])
    obs = np.array([0.3, -0.2, 0.1, 0.4], dtype=np.float32)
    step = rec.step(1, obs, False)
    assert step.source == "observed" and step.safe and step.open_loop == 0
    assert np.array_equal(step.estimate, obs.astype(np.float64))


def test_estimate_stays_within_the_budget_of_the_observation() -> None:
    """However far the prediction, the estimate is a point the true state may be at: the
    observation less a vector of the set, or within the L-inf radius of it."""
    rec = _reconstructor("cartpole")
    budget = rec.budget
    rec.reset([0.0, 0.0, 0.0, 0.0])
    rec.step(0, [0.0, -0.2, 0.0, 0.3], False)
    for far in ([2.0, 1.5, -0.2, 1.0], [-1.0, 0.5, 0.2, -2.0], [0.2, 0.0, 0.0, 0.0]):
        step = rec.step(0, far, True)
        in_ball = (np.abs(step.estimate - far) <= budget.radius + 1e-12).all()
        on_set = any(np.allclose(step.estimate, c) for c in budget.candidates(np.array(far)))
        assert in_ball or on_set
        assert step.source == ("projected" if in_ball and not on_set else "candidate")


def test_members_disagreeing_past_the_bound_is_not_safe() -> None:
    """Two members that part: the spread is reported and past `max_spread` the step is not
    safe (the caller halts); with one member there is no spread."""
    partition = Partition.load(SHIPPED / "mountaincar.npz")
    model = partition.score_models["dynamics"]
    assert isinstance(model, DynamicsScore)
    weights = [np.stack([w[0], w[0]]) for w in model.weights]
    biases = [np.stack([b[0, 0], b[0, 0]]) for b in model.biases]
    biases[-1][1] += 50.0  # the second member predicts far off
    two = replace(model, weights=weights, biases=biases)
    budget = PerturbationBudget(**threat_budget("mountaincar"))
    rec = Reconstructor(two, budget, max_spread=10.0)
    rec.reset([-0.5, 0.0])
    step = rec.step(1, [-0.5, 0.001], True)
    assert step.spread > 10.0 and not step.safe
    # the shipped model is an ensemble now: its first member alone
    one = Reconstructor(replace(model, weights=[np.stack([w[0]]) for w in model.weights],
                                biases=[np.stack([b[0, 0]]) for b in model.biases]),
                        budget, max_spread=10.0)
    one.reset([-0.5, 0.0])
    step = one.step(1, [-0.5, 0.001], True)
    assert step.spread == 0.0 and step.safe


def test_bad_input_is_refused_with_a_reason() -> None:
    rec = _reconstructor("cartpole")
    with pytest.raises(RecoveryError, match="reset"):
        rec.step(0, [0.0] * 4, True)
    rec.reset([0.0] * 4)
    with pytest.raises(RecoveryError, match="4 finite"):
        rec.step(0, [0.0, np.nan, 0.0, 0.0], True)
    with pytest.raises(RecoveryError, match="action"):
        rec.step([0.0, 1.0], [0.0] * 4, True)
    with pytest.raises(RecoveryError, match="state components"):
        Reconstructor(rec.model, PerturbationBudget(np.zeros((1, 2)), np.zeros(2)))
    with pytest.raises(RecoveryError, match="radii"):
        PerturbationBudget(np.zeros((0, 2)), [-1.0, 0.0])
    shipped = Partition.load(SHIPPED / "cartpole.npz")
    models = {k: v for k, v in shipped.score_models.items() if k != "dynamics"}
    centroid_only = replace(shipped, score_models=models)
    with pytest.raises(RecoveryError, match="no forward model"):
        Reconstructor.from_partition(centroid_only, rec.budget)


def test_attack_table_recover_cli(tmp_path: Path) -> None:
    """`rlguard attack-table --recover` on the shipped MountainCar victim and partition: halting
    stops every attacked episode short of the goal, recovering reaches it as clean does, and
    the clean episodes under recover are the unguarded ones."""
    import json

    from rlguard.services.cli import main as rlguard

    out, png = tmp_path / "rec.json", tmp_path / "rec.png"
    assert rlguard(["attack-table", "--recover", "--domains", "mountaincar", "--attacks",
                    "uniform", "--episodes", "3", "--json", str(out), "--plot", str(png)]) == 0
    (rec,) = json.loads(out.read_text())
    for key in ("domain", "attack", "clean_return", "unguarded_return", "halted_return",
                "recovered_return", "episodes"):
        assert key in rec
    assert rec["episodes"] == 3 and rec["clean_identical"] is True
    assert rec["halted_terminated"] == 0.0 and rec["halts_per_episode"] == 1.0
    assert rec["recovered_terminated"] == 1.0 and rec["recover_halts_per_episode"] == 0.0
    assert rec["unguarded_return"] < rec["clean_return"] - 20  # the attack does hurt
    assert rec["recovered_return"] >= rec["clean_return"] - 0.1 * abs(rec["clean_return"])
    assert rec["reconstructed_steps"] > 0.9 * rec["attacked_steps"]
    assert png.stat().st_size > 0
    assert rlguard(["attack-table", "--plot", str(png), "--json", str(out)]) == 2


def test_attack_table_recover_takes_the_adaptive_attacks(tmp_path: Path) -> None:
    """The adaptive attacks are in the recovery table by default (the registry's), at the
    adaptive table's judged budget, against the partition the monitor runs. On the grid an
    `evasive-offset` is caught at once and undone; `evasive-learned` stays under the threshold,
    so nothing is flagged and nothing is reconstructed: recovery is the unguarded run."""
    import json

    from rlguard.evaluation.recovery import ADAPTIVE_EPSILON, table_attacks
    from rlguard.services.cli import main as rlguard
    from rlguard.simulators.attacks.factory import ATTACK_NAMES, is_adaptive

    assert {a for a in ATTACK_NAMES if is_adaptive(a)} <= set(table_attacks())
    out = tmp_path / "rec.json"
    assert rlguard(["attack-table", "--recover", "--domains", "grid", "--attacks",
                    "evasive-offset", "evasive-learned", "--episodes", "3",
                    "--json", str(out)]) == 0
    caught, hidden = json.loads(out.read_text())
    for rec in (caught, hidden):
        assert rec["adaptive"] is True and rec["epsilon"] == ADAPTIVE_EPSILON == 0.5
        assert rec["clean_identical"] is True and rec["episodes"] == 3
    assert caught["attack"] == "evasive-offset"
    assert caught["unguarded_return"] == caught["halted_return"] == 0.0  # hurts; halting too
    assert caught["halts_per_episode"] == 1.0 and caught["recover_halts_per_episode"] == 0.0
    assert caught["recovered_return"] == caught["clean_return"] == 10.0
    assert hidden["attack"] == "evasive-learned" and hidden["alarms_per_episode"] == 0.0
    assert hidden["reconstructed_steps"] == 0.0
    assert hidden["recovered_return"] == hidden["unguarded_return"] == hidden["halted_return"]


def test_an_adaptive_cell_attacks_the_served_partition_and_meets_its_own_box() -> None:
    """`attack_setup`, the wiring of one recovery cell: an adaptive attack is built against
    the partition the monitor serves (here the grid's -any file, not the attack's default),
    at the adaptive budget, and faces the wide reconstruction; a paper attack faces the narrow
    one. Fails if the adaptive options or the wide box are dropped."""
    from rlguard.evaluation.recovery import ADAPTIVE_EPSILON, attack_setup
    from rlguard.simulators.victims import load_victim

    served = Partition.load(SHIPPED / "grid-any.npz")
    narrow = Reconstructor.from_partition(served, PerturbationBudget(**threat_budget("grid")))
    wide = Reconstructor.from_partition(
        served, PerturbationBudget(**threat_budget("grid", ADAPTIVE_EPSILON)))
    assert not np.allclose(narrow.budget.radius, wide.budget.radius)
    victim = load_victim("grid")
    strategy, rec = attack_setup("evasive-offset", "grid", 0, victim, served, narrow, wide)
    assert rec is wide and strategy.partition is served
    assert strategy.epsilon == ADAPTIVE_EPSILON == 0.5
    strategy, rec = attack_setup("uniform", "grid", 0, victim, served, narrow, wide)
    assert rec is narrow and not hasattr(strategy, "partition")


def _run_episode(domain: str, attack: str, rec: Reconstructor, flag_at: set[int] | None,
                 seed: int = SEED) -> tuple[list[float], list[float], list[str], bool, int]:
    """One episode acting on the estimates; steps in `flag_at` flagged (None: every step).
    The L-inf errors of the estimates and of the observations, each step's source, whether
    every step was safe, and the actions that differ from the victim's on the observation."""
    victim = load_victim(domain)
    env = AttackedEnv(make_env(domain, seed=seed),
                      make_attack(attack, domain, seed=seed, victim=victim), victim)
    obs, info = env.reset()
    rec.reset(obs)
    acted = np.asarray(obs, dtype=np.float64)
    est_err, obs_err, sources, safe, differ = [], [], [], True, 0
    done, t = False, 0
    while not done:
        action = victim.act(acted)
        differ += int(action != victim.act(np.asarray(obs, dtype=np.float64)))
        obs, _, terminated, truncated, info = env.step(action)
        step = rec.step(action, obs, flag_at is None or t in flag_at)
        est_err.append(float(np.abs(step.estimate - info["obs_true"]).max()))
        obs_err.append(float(np.abs(np.asarray(obs) - info["obs_true"]).max()))
        sources.append(step.source)
        safe = safe and step.safe
        acted = step.estimate
        done = terminated or truncated
        t += 1
    return est_err, obs_err, sources, safe, differ


@pytest.mark.parametrize("domain", ["cartpole", "mountaincar", "acrobot"])
def test_box_attack_offset_is_undone(domain: str) -> None:
    """FGSM puts every observation on a vertex of the L-inf box around the true state (an
    offset the dynamics reveal only over steps): flagged throughout, the reconstruction runs
    the whole episode safely and tracks the true state far better than the observation does
    (one step's MAP on the observation's own box only followed the observation; on CartPole it
    halted at the first step, preferring a start whose wide prediction explained anything)."""
    est_err, obs_err, _, safe, _ = _run_episode(domain, "fgsm", _reconstructor(domain), None)
    radius = PerturbationBudget(**threat_budget(domain)).radius
    assert safe and len(est_err) > 50
    assert np.median(obs_err) >= 0.99 * radius.max()  # the attack sat on the box's faces
    assert np.mean(est_err) < 0.15 * np.mean(obs_err)


def test_clean_episode_with_a_false_alarm_acts_on_the_observations() -> None:
    """A clean CartPole episode flagged at one step (a false alarm): the reconstruction
    re-judges, finds the observation right, and the next unflagged step is the observation
    again, so every action is the one taken on the observation."""
    est_err, obs_err, sources, safe, differ = _run_episode(
        "cartpole", "none", _reconstructor("cartpole"), {20})
    assert safe and max(obs_err) == 0.0 and len(sources) > 100
    assert sources[21:] == ["observed"] * (len(sources) - 21)
    assert max(est_err) < 1e-9 and differ == 0


def test_unflagged_steps_while_tracking_stay_on_the_reconstruction() -> None:
    """Uniform vectors on every Grid step, the detector flags the first only: after it the
    reconstruction keeps tracking (the observation, off by a vector, does not explain itself)
    and the estimates are the true cells where the observations are not."""
    est_err, obs_err, sources, safe, _ = _run_episode("grid", "uniform",
                                                      _reconstructor("grid"), {0})
    assert safe and "observed" not in sources[:8]
    assert np.mean(est_err[:8]) < 0.25 * np.mean(obs_err[:8])
