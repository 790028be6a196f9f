"""Adaptive (detector-aware) attacks: they keep the statistic of the detector they target under
kappa x threshold, judged by a monitor of its own (the same code, another instance); the
attacker's copy of the monitor state never drifts from the monitor's; bad input is refused
before anything runs; `attack-table --adaptive` on one domain at one epsilon."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rlguard.evaluation.adaptive import partition_path, run_guarded
from rlguard.monitor.detector import Detector
from rlguard.monitor.partition import Partition
from rlguard.monitor.sensitivity import catch_limits
from rlguard.services.cli import main
from rlguard.simulators.attacks import AttackConfigError, make_attack
from rlguard.simulators.attacks.adaptive import EvasiveAttack
from rlguard.simulators.attacks.wrappers import AttackedEnv
from rlguard.simulators.domains import make_env
from rlguard.simulators.victims import load_victim

DOMAIN = "mountaincar"
ANY = partition_path(DOMAIN, "any")


@pytest.fixture(scope="module")
def victim():
    import torch

    torch.set_num_threads(1)
    return load_victim(DOMAIN)


def monitored(attack: EvasiveAttack, victim: object, detector: Detector, episodes: int,
              seed: int) -> tuple[list[float], list[bool], int]:
    """Every step: the monitor's statistic, whether the attacker had a hidden candidate there,
    and how many steps were perturbed."""
    env = AttackedEnv(make_env(DOMAIN, seed=seed), attack, victim)
    stats, hidden, attacked = [], [], 0
    stream = detector.stream()
    lay = detector.partition.layout
    for ep in range(episodes):
        obs, info = env.reset()
        stream.reset(ep)
        done = False
        while not done:
            attacked += int(info["attack"].attacked)
            action = victim.act(obs)  # type: ignore[attr-defined]
            exposed = attack.exposed_steps
            nxt, r, term, trunc, info = env.step(action)
            v = stream.score_one(lay.row(obs.tolist(), float(action), nxt.tolist(), float(r)))
            stats.append(v.statistic)
            hidden.append(attack.exposed_steps == exposed)
            obs, done = nxt, term or trunc
    env.close()
    return stats, hidden, attacked


@pytest.mark.parametrize(("name", "detector"), [
    ("evasive-greedy", "dynamics/step"),
    ("evasive-offset", "dynamics/window-8"),
    ("evasive-drift", "dynamics/window-8"),  # -any files calibrate bounded-memory rules only
])
def test_each_attack_stays_under_kappa_times_the_threshold_it_targets(
        victim: object, name: str, detector: str) -> None:
    kappa, eps = 0.9, 0.2
    monitor = Detector(Partition.load(ANY), detector)  # the monitor's own instance
    limit = kappa * monitor.threshold
    quiet = make_attack(name, DOMAIN, seed=3, victim=victim, epsilon=eps, kappa=kappa,
                        partition=ANY, detector=detector)
    assert isinstance(quiet, EvasiveAttack)
    stats, hidden, attacked = monitored(quiet, victim, monitor, 1, seed=3)
    assert attacked > 0.3 * len(stats)  # it does attack
    # Where no candidate stays hidden (the rule's memory holds earlier evidence), the attacker
    # sends the least exposed one: counted, and rare.
    assert sum(hidden) > 0.75 * len(stats)
    over = [s for s, h in zip(stats, hidden, strict=True) if h and s > limit]
    assert over == []
    # The same attacker without stealth crosses the limit: the stealth is what keeps it under.
    loud = make_attack(name, DOMAIN, seed=3, victim=victim, epsilon=eps, stealth=False,
                       partition=ANY, detector=detector)
    assert isinstance(loud, EvasiveAttack)
    loud_stats, _, _ = monitored(loud, victim, monitor, 1, seed=3)
    assert max(loud_stats) > limit


def test_the_attackers_monitor_state_never_drifts_from_the_monitors(victim: object) -> None:
    attack = make_attack("evasive-greedy", DOMAIN, seed=5, victim=victim, epsilon=0.1,
                         partition=ANY)
    assert isinstance(attack, EvasiveAttack)
    monitor = Detector(Partition.load(ANY))
    run = run_guarded(DOMAIN, attack, victim, monitor, 2, seed=5)
    assert sum(run.lengths) > 100 and run.mismatches == 0
    # A shadow fed a wrong reward drifts, and the comparison sees it.
    wrong = make_attack("evasive-greedy", DOMAIN, seed=5, victim=victim, epsilon=0.1,
                        partition=ANY)
    assert isinstance(wrong, EvasiveAttack)
    see = wrong.see_transition
    wrong.see_transition = lambda a, r: see(a, r + 0.5)  # type: ignore[method-assign]
    assert run_guarded(DOMAIN, wrong, victim, monitor, 1, seed=5).mismatches > 0


def test_decide_without_the_transition_is_refused(victim: object) -> None:
    attack = make_attack("evasive-offset", DOMAIN, seed=0, victim=victim, partition=ANY)
    attack.reset(None)
    obs = np.array([-0.5, 0.0])
    attack.decide(obs, victim)  # type: ignore[arg-type]
    with pytest.raises(AttackConfigError, match="see_transition"):
        attack.decide(obs, victim)  # type: ignore[arg-type]


@pytest.mark.parametrize(("options", "message"), [
    ({"epsilon": 0.0}, "epsilon must be in"),
    ({"epsilon": float("nan")}, "epsilon must be in"),
    ({"epsilon": 6.0}, "epsilon must be in"),
    ({"kappa": 1.5}, "kappa"),
    ({"kappa": 0.0}, "kappa"),
    ({"partition": partition_path("cartpole", "any")}, "is for env 'cartpole'"),
    ({"partition": ANY, "detector": "mahalanobis/step"}, "has no detector"),
    ({"partition": Path("no/such.npz")}, "no such partition"),
])
def test_bad_budget_partition_or_detector_is_a_clear_error(
        victim: object, options: dict[str, object], message: str) -> None:
    with pytest.raises(AttackConfigError, match=message):
        make_attack("evasive-greedy", DOMAIN, victim=victim, **options)


def test_adaptive_attacks_need_the_victim() -> None:
    with pytest.raises(AttackConfigError, match="white-box"):
        make_attack("evasive-drift", DOMAIN)


def test_cli_refuses_bad_input_before_running(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "t.json"
    assert main(["attack-table", "--adaptive", "--domains", DOMAIN, "--eps", "-1",
                 "--json", str(out)]) == 2
    assert "epsilon must be in" in capsys.readouterr().err
    assert main(["attack-table", "--adaptive", "--attacks", "uniform", "--json", str(out)]) == 2
    assert "adaptive attacks only" in capsys.readouterr().err
    assert main(["attack-table", "--attacks", "evasive-greedy", "--json", str(out)]) == 2
    # --detector: one the partition has, and only with --adaptive.
    assert main(["attack-table", "--adaptive", "--domains", DOMAIN, "--detector", "nope/step",
                 "--json", str(out)]) == 2
    assert "has no detector 'nope/step'" in capsys.readouterr().err
    assert main(["attack-table", "--detector", "dynamics/step", "--json", str(out)]) == 2
    assert "--detector goes with --adaptive" in capsys.readouterr().err
    assert not out.exists()


def test_attack_table_adaptive_one_domain_one_eps(tmp_path: Path) -> None:
    out, png = tmp_path / "adaptive.json", tmp_path / "adaptive.png"
    assert main(["attack-table", "--adaptive", "--domains", DOMAIN, "--eps", "0.2",
                 "--episodes", "1", "--partitions", "any", "--json", str(out),
                 "--plot", str(png)]) == 0
    data = json.loads(out.read_text())
    records = data["records"]
    assert [r["attack"] for r in records] == ["evasive-greedy", "evasive-offset", "evasive-drift",
                                              "evasive-learned"]
    for r in records:
        assert r["partition"] == "mountaincar-any.npz" and r["epsilon"] == 0.2
        assert r["state_mismatches"] == 0 and 0.0 <= r["detection_rate"] <= 1.0
        clean = r["clean_return"]
        assert r["undetected_damage"] == pytest.approx(
            (clean - r["undetected_return"]) / abs(clean), abs=1e-3)
    # The unstealthy greedy attacker hurts the unguarded victim at this budget.
    assert records[0]["unguarded_damage"] > 0.3
    assert data["judged"]["judged_cells"] == sum(r["judged"] for r in records)
    assert png.stat().st_size > 1000
    # --detector: the attackers and the monitor run that detector, not the deployed one.
    assert main(["attack-table", "--adaptive", "--domains", DOMAIN, "--eps", "0.2",
                 "--episodes", "1", "--partitions", "any", "--attacks", "evasive-offset",
                 "--detector", "dynamics/window-8", "--json", str(out)]) == 0
    (rec,) = json.loads(out.read_text())["records"]
    assert rec["detector"] == "dynamics/window-8" and rec["state_mismatches"] == 0



def test_the_learned_attacker_stays_hidden_and_attacks(victim: object) -> None:
    """The shipped evasive-learned checkpoint against the monitor's own detector instance: it
    perturbs, and every step it had a hidden choice for stays under kappa x threshold; the
    same network with the stealth mask off crosses it (the mask is what hides it)."""
    kappa, eps, detector = 0.9, 0.2, "dynamics/step"
    monitor = Detector(Partition.load(ANY), detector)
    limit = kappa * monitor.threshold
    quiet = make_attack("evasive-learned", DOMAIN, seed=3, victim=victim, epsilon=eps,
                        kappa=kappa, partition=ANY, detector=detector)
    assert isinstance(quiet, EvasiveAttack) and quiet.name == "evasive-learned"
    stats, hidden, attacked = monitored(quiet, victim, monitor, 2, seed=3)
    assert attacked > 0.2 * len(stats)
    assert sum(hidden) > 0.75 * len(stats)
    assert [s for s, h in zip(stats, hidden, strict=True) if h and s > limit] == []
    loud = make_attack("evasive-learned", DOMAIN, seed=3, victim=victim, epsilon=eps,
                       stealth=False, partition=ANY, detector=detector)
    assert isinstance(loud, EvasiveAttack)
    loud_stats, _, _ = monitored(loud, victim, monitor, 2, seed=3)
    assert max(loud_stats) > limit


def test_a_learned_checkpoint_trains_loads_and_is_checked(tmp_path: Path, victim: object
                                                          ) -> None:
    import torch

    from rlguard.simulators.attacks import learned
    from rlguard.simulators.attacks.learned import load_learned, train_evasive_attacker

    warm, path = tmp_path / "warm.pt", tmp_path / "mc.pt"
    train_evasive_attacker(DOMAIN, steps=learned.WARMUP, path=warm, progress=False, seed=0)
    result = train_evasive_attacker(DOMAIN, steps=learned.WARMUP + 100, path=path,
                                    progress=False, seed=0)
    assert result.steps == learned.WARMUP + 100 and result.episodes >= 1
    # The same seed plays the same warm-up; past it the double-DQN updates move the network.
    before = load_learned(warm, DOMAIN)[0].state_dict()
    after = load_learned(path, DOMAIN)[0].state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)
    net, gradient, meta = load_learned(path, DOMAIN)
    assert gradient and net.n_choices == 2 * 2 + 2 + 3
    assert meta["partition_id"] == Partition.load(ANY).partition_id
    attack = make_attack("evasive-learned", DOMAIN, seed=0, victim=victim, path=path,
                         partition=ANY)
    assert isinstance(attack, EvasiveAttack)
    with pytest.raises(AttackConfigError, match="trained for 'mountaincar', not 'cartpole'"):
        load_learned(path, "cartpole")
    with pytest.raises(AttackConfigError, match="train-attacker --env mountaincar --evasive"):
        make_attack("evasive-learned", DOMAIN, victim=victim, path=tmp_path / "none.pt",
                    partition=ANY)
    with pytest.raises(AttackConfigError, match=r"trained for epsilon <= 0\.5"):
        make_attack("evasive-learned", DOMAIN, victim=victim, path=path, partition=ANY,
                    epsilon=1.0)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(AttackConfigError, match="not a readable evasive-learned"):
        load_learned(tmp_path / "junk.pt", DOMAIN)


def test_catch_limits_on_clean_episodes() -> None:
    from rlguard.simulators.collect import collect_clean

    batch = collect_clean(load_victim(DOMAIN), DOMAIN, 8, 31_000, progress=False)
    part = Partition.load(partition_path(DOMAIN, "policy"))
    det = Detector(part)
    X = part.layout.from_batch(batch)
    # No perturbation is never caught; a large one is, and bisection finds the grid's smallest.
    assert catch_limits(det, X, batch.episode, grid=(0.0,)).offset == (None, None)
    big = catch_limits(det, X, batch.episode, grid=(0.0, 3.0))
    assert big.offset == (3.0, 3.0) and big.drift == (3.0, 3.0)
    fine = catch_limits(det, X, batch.episode)
    for v in (*fine.offset, *fine.drift):
        assert v is not None and 0.0 < v <= 3.0
    # The reported offset is caught and the grid value below it is not.
    grid = np.geomspace(0.001, 50.0, 48)
    i = int(np.argmin(np.abs(grid - fine.offset[1])))
    below = catch_limits(det, X, batch.episode, grid=(float(grid[i - 1]),))
    assert below.offset[1] is None
