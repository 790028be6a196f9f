"""The shipped partitions, at their calibrated thresholds, on fresh clean episodes of the
shipped victims, and on the same episodes perceived one clean std off in one state dimension."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rlguard.monitor.conformal import clopper_pearson
from rlguard.monitor.detector import Detector
from rlguard.monitor.features import TransitionLayout
from rlguard.monitor.partition import Partition
from rlguard.simulators.collect import collect_clean
from rlguard.simulators.domains import get_domain, make_env
from rlguard.simulators.spaces import SPACES_KEY, SpaceMismatchError, check_spaces
from rlguard.simulators.victims import load_victim

PARTITIONS = Path(__file__).resolve().parents[2] / "monitor" / "partitions"
DOMAINS = ("cartpole", "grid", "mountaincar", "acrobot")
FRESH_SEED = 424242  # no fit or calibration run used it
EPISODES = 20
PUSH_STEP = 10


def _load(domain: str) -> Partition:
    layout = TransitionLayout(get_domain(domain).state_dim)
    return Partition.load(PARTITIONS / f"{domain}.npz", expected_layout=layout,
                          expected_env_id=domain)


@pytest.mark.parametrize("domain", DOMAINS)
def test_shipped_partition_deploys_a_resolved_detector(domain: str) -> None:
    """Every score is fitted and referenced; the deployed detector is calibrated for its target
    on enough clean episodes to resolve it, and halted at most target x episodes of them."""
    p = _load(domain)
    assert p.deployed is not None and p.deployed in p.selection["candidates"]
    cal = p.calibrated(p.deployed)
    assert cal is not None and cal.resolved
    assert cal.halted <= cal.target_rate * cal.episodes
    # The grid moves one cell a step: its file also has the displacement score.
    scores = {"centroid", "mahalanobis", "dynamics"} | ({"displacement"} if domain == "grid"
                                                         else set())
    assert set(p.score_models) == set(p.references) == scores
    assert Detector(p).threshold == cal.threshold


# Acrobot's earlier file (combined/step) caught 9 of 20 of these offsets; the refitted one
# (`make partitions`, dynamics/step) catches them, so the known-weakness xfail is gone.
@pytest.mark.parametrize("domain", DOMAINS)
def test_shipped_detector_on_fresh_clean_and_offset_episodes(domain: str) -> None:
    """20 fresh clean episodes: at most one halted (the target is 0.5 per 100). The same
    episodes perceived 1 clean std off in s_0 from o_(PUSH_STEP + 1) on: at least 95% of the
    episodes not already halted before the push are halted at or after it."""
    p = _load(domain)
    det = Detector(p)
    batch = collect_clean(load_victim(domain), domain, EPISODES, seed=FRESH_SEED, progress=False)
    X, ep, step = p.layout.from_batch(batch), batch.episode, batch.step
    clean = det.score_episodes(X, ep)
    halted = set(np.unique(ep[clean.alarm]).tolist())
    assert len(halted) <= 1, sorted(halted)
    n = p.layout.state_dim
    offset = X[:, 0].std()
    attacked = X.copy()
    attacked[step >= PUSH_STEP, n + 1] += offset  # s'_0 of row t is o_(t+1)
    attacked[step >= PUSH_STEP + 1, 0] += offset
    v = det.score_episodes(attacked, ep)
    early = set(np.unique(ep[clean.alarm & (step < PUSH_STEP)]).tolist())
    caught, eligible = 0, 0
    for e in np.unique(ep).tolist():
        rows = (ep == e) & (step >= PUSH_STEP)
        if e in early or not rows.any():
            continue
        eligible += 1
        caught += int(v.alarm[rows].any())
    # The bar is 95% of attacked episodes; 19 of 20 meets it here.
    assert eligible >= 15 and caught >= 0.95 * eligible, (domain, caught, eligible)


def _fresh_halts(name: str, episodes: int, seed: int) -> tuple[Partition, int]:
    """Clean episodes of the domain's shipped victim, at a seed no fit or calibration used
    (`make partitions` collects at 10000, `make collect-any` at 40000-47999), scored by the
    deployed detector: the partition and how many episodes it halted."""
    p = Partition.load(PARTITIONS / name)
    batch = collect_clean(load_victim(p.env_id), p.env_id, episodes, seed=seed, progress=False)
    X, ep = p.layout.from_batch(batch), batch.episode
    return p, int(np.unique(ep[Detector(p).score_episodes(X, ep).alarm]).size)


def _agrees_with_its_bound(p: Partition, halted: int, episodes: int) -> None:
    """The partition's own promise (its 95% rate bound, from threshold episodes its detector
    choice never saw) is not refuted by fresh episodes: the fresh rate's 99% lower confidence
    bound lies below the promised bound, and below the 1 per 100 bar. Its threshold episodes
    resolve the target; a file for any policy may deploy a behaviour's full-length threshold
    instead, which the tail model extrapolated (monitor/fitting.py, 5), and says so."""
    from rlguard.services.commands.fit import extrapolated_behaviour

    cal = p.calibrated(p.deployed)
    assert cal is not None
    assert cal.resolved or (extrapolated_behaviour(p) is not None
                            and (cal.episodes + 1) * cal.target_rate >= 1), p.env_id
    low = clopper_pearson(halted, episodes, 0.98)[0]
    assert low <= cal.rate_bound and low <= 0.01, (p.env_id, halted, episodes, cal.rate_bound)


SHIPPED = sorted(p.name for p in PARTITIONS.glob("*.npz"))


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_partition_holds_on_fresh_clean_episodes(name: str) -> None:
    """CI size: 60 fresh clean episodes of the shipped victim per shipped file."""
    p, halted = _fresh_halts(name, 60, seed=515151)
    _agrees_with_its_bound(p, halted, 60)


@pytest.mark.slow
@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_partition_holds_on_many_fresh_clean_episodes(name: str) -> None:
    """600 fresh clean episodes per shipped file: enough that a rate of 2 per 100 (twice the
    bar) is refuted with 99% confidence, and that the bound means something."""
    p, halted = _fresh_halts(name, 600, seed=616161)
    _agrees_with_its_bound(p, halted, 600)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_partition_records_its_envs_spaces(name: str) -> None:
    """What `MonitoredEnv(partition=...)` checks: the domain's own env passes, another fails."""
    partition = Partition.load(PARTITIONS / name)
    recorded = partition.meta[SPACES_KEY]
    domain = partition.env_id
    check_spaces(recorded, make_env(domain), name)
    other = "acrobot" if domain != "acrobot" else "cartpole"
    with pytest.raises(SpaceMismatchError, match="observation_space"):
        check_spaces(recorded, make_env(other), name)


@pytest.mark.parametrize("name", sorted(p.name for p in PARTITIONS.glob("*-any.npz")))
def test_shipped_any_file_deploys_the_rule_its_stored_selection_chooses(name: str) -> None:
    """A file for any policy deploys what `monitor.fitting._choose` picks from its own stored
    selection table, whose rows carry each rule's memory: among the candidates within 1% of
    the best synthetic detection that hold out of sample, the per-step rule (without the
    memory key, the shorter delay or lower out-of-sample rate would pick a window for two of
    the four files)."""
    from rlguard.monitor import fitting

    p = Partition.load(PARTITIONS / name)
    table = p.selection["candidates"]
    assert all(row["memory"] is not None for row in table.values())
    names = [n for n in p.detector_names if n in table]
    assert fitting._choose(names, table, p.selection["target_rate"]) == p.deployed
    assert table[p.deployed]["memory"] == 1
