"""The shipped agent pools: three disjoint pools of real agents that no partition was fitted on."""

from __future__ import annotations

import json
from collections import Counter

import pytest

from rlguard.evaluation.transfer import PARTITION_DIR
from rlguard.monitor.partition import Partition
from rlguard.simulators.policies import TorchPolicy, load_domain_policy
from rlguard.simulators.pool import (
    MANIFEST_NAME,
    POOL_DIR,
    POOLS,
    RETURN_SEED,
    PoolAgent,
    agent_policy,
    clean_return,
    load_pool,
)
from rlguard.simulators.victims import policy_identity

DOMAINS = ("grid", "cartpole", "mountaincar", "acrobot")
# a real agent of the domain reaches its goal (MountainCar, Acrobot, grid) or keeps the pole
# up for most of the 300 steps (CartPole): the mean clean return of the manifest passes this
BAR = {"grid": 5.0, "cartpole": 150.0, "mountaincar": -190.0, "acrobot": -300.0}


def test_the_pools_are_disjoint() -> None:
    agents = load_pool()
    names = Counter(a.name for a in agents)
    assert max(names.values()) == 1
    for pool in POOLS:
        other = {a.path for a in agents if a.pool != pool}
        mine = [a for a in agents if a.pool == pool]
        # no file serves both pools, and each pool's files lie in its own directory
        assert not other & {a.path for a in mine}
        assert all(a.path.parent == POOL_DIR / pool for a in mine)
    identities = {pool: {policy_identity("cartpole", a.path) for a in agents if a.pool == pool}
                  for pool in POOLS}
    for i, pool in enumerate(POOLS):  # not even the same weights in two pools
        for other in POOLS[i + 1:]:
            assert not identities[pool] & identities[other], (pool, other)


def test_the_unseen_pool_is_its_own_and_new() -> None:
    """`unseen` was added after the test pool's misses had steered a threshold change: its
    agents must be none of the older ones under another name (same controller weights, same
    training recipe, or the same noise over the same base)."""
    assert POOLS == ("validation", "test", "unseen")
    agents = load_pool()
    unseen = [a for a in agents if a.pool == "unseen"]
    older = [a for a in agents if a.pool != "unseen"]
    assert {a.domain for a in unseen} == set(DOMAINS)

    def recipe(a: PoolAgent) -> tuple:
        o = a.origin
        if o["algorithm"] == "linear controller":
            return ("linear", a.domain, json.dumps([o["weights"], o["bias"]]))
        return (o["algorithm"], a.domain, o.get("seed"), json.dumps(o.get("net_arch")),
                json.dumps(o.get("hyperparameters"), sort_keys=True), o.get("n_envs"))

    old_recipes = {recipe(a) for a in older}
    for a in unseen:
        if a.epsilon == 0:
            assert recipe(a) not in old_recipes, a.name
    # a noisy agent is new when its base is (a base lies in its own pool: checked above)
    assert all(a.path.parent == POOL_DIR / "unseen" for a in unseen)


@pytest.mark.parametrize("domain", DOMAINS)
def test_each_pool_holds_several_kinds_of_real_agents(domain: str) -> None:
    for pool in POOLS:
        agents = load_pool(domain, pool)
        assert len(agents) >= 4, (domain, pool)
        assert all(a.clean_return >= BAR[domain] for a in agents), [
            (a.name, a.clean_return) for a in agents]
        kinds = {a.origin["algorithm"] for a in agents}
        assert "linear controller" in kinds and len(kinds) >= 2, (domain, pool, kinds)
        assert any(a.epsilon > 0 for a in agents)
    for pool in ("test", "unseen"):
        learned = [a for a in load_pool(domain, pool)
                   if "stable-baselines3" in a.origin["library"]]
        assert learned and all({"algorithm", "seed", "hyperparameters"} <= set(a.origin)
                               for a in learned), (domain, pool)


def test_no_shipped_partition_was_fitted_on_a_pool_agent() -> None:
    pool = {policy_identity("cartpole", a.path) for a in load_pool()}
    for path in PARTITION_DIR.glob("*.npz"):
        fitted = set(Partition.load(path).meta.get("policies") or ())
        assert not fitted & pool, path.name


@pytest.mark.parametrize("domain", DOMAINS)
def test_the_manifest_return_is_what_the_agent_plays(domain: str) -> None:
    """The first agent of each pool, replayed from its file on the manifest's seed."""
    manifest = json.loads((POOL_DIR / MANIFEST_NAME).read_text())
    assert manifest["return_seed"] == RETURN_SEED
    for pool in POOLS:
        agent = load_pool(domain, pool)[0]
        entry = next(e for e in manifest["agents"] if e["name"] == agent.name)
        policy = agent_policy(agent)
        assert isinstance(load_domain_policy(agent.spec, domain), TorchPolicy)
        replayed = clean_return(policy, domain, manifest["return_episodes"], RETURN_SEED)
        assert replayed["clean_return"] == pytest.approx(entry["clean_return"])
        assert replayed["switch_rate"] == pytest.approx(entry["switch_rate"])
