"""Victims: shipped checkpoints load and perform; the Victim API; checkpoint errors are clear."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from rlguard.protocol.errors import RlguardError
from rlguard.simulators.domains import DOMAINS, get_domain, make_env
from rlguard.simulators.errors import CheckpointError
from rlguard.simulators.evaluation import evaluate_victim
from rlguard.simulators.victims import (
    DQNVictim,
    DynaQVictim,
    QNetwork,
    Victim,
    build_q_network,
    default_checkpoint_path,
    load_victim,
)

DQN_DOMAINS = ["cartpole", "mountaincar", "acrobot"]


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread() -> None:
    torch.set_num_threads(1)


@pytest.mark.parametrize("name", sorted(DOMAINS))
def test_shipped_checkpoint_loads_and_meets_its_bar(name: str) -> None:
    path = default_checkpoint_path(name)
    assert path.is_file(), f"missing shipped checkpoint {path}"
    assert path.stat().st_size < 64 * 1024, "checkpoints should stay small"
    victim = load_victim(name)
    assert isinstance(victim, Victim)
    assert victim.domain == name and victim.n_actions == get_domain(name).n_actions
    result = evaluate_victim(victim, name, episodes=10, seed=424_242)
    assert result.passes_bar, result.summary()


def test_cartpole_victim_lasts_exactly_k_steps() -> None:
    result = evaluate_victim(load_victim("cartpole"), "cartpole", episodes=5, seed=7)
    assert result.lengths.max() == 300


@pytest.mark.parametrize("name", DQN_DOMAINS)
def test_dqn_q_values_single_and_batch(name: str) -> None:
    victim = load_victim(name)
    assert isinstance(victim, DQNVictim)
    assert isinstance(victim.network, torch.nn.Module)
    env = make_env(name, seed=3)
    obs, _ = env.reset()
    batch = np.stack([obs, env.observation_space.sample(), env.observation_space.sample()])
    single = victim.q_values(obs)
    many = victim.q_values(batch)
    assert single.shape == (victim.n_actions,)
    assert many.shape == (3, victim.n_actions)
    np.testing.assert_allclose(many[0], single, rtol=1e-6)
    assert victim.act(obs) == int(np.argmax(single))
    with pytest.raises(ValueError):
        victim.q_values(np.zeros(get_domain(name).state_dim + 1))


@pytest.mark.parametrize("name", DQN_DOMAINS)
def test_dqn_q_values_are_the_modules_forward_bit_for_bit(name: str) -> None:
    """`q_values` runs the network's layers as plain calls (`DQNVictim._plain_layers`): the
    module's values exactly, one observation and a batch, after the weights change too."""
    victim = load_victim(name)
    assert isinstance(victim, DQNVictim) and victim._plain_layers() is not None
    obs = np.random.default_rng(4).normal(size=(500, victim.spec.state_dim)) * 3

    def module(x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return victim.network(torch.from_numpy(x.astype(np.float32))).numpy().astype(
                np.float64)

    one = np.stack([victim.q_values(o) for o in obs])
    assert one.tobytes() == np.stack([module(o) for o in obs]).tobytes()
    assert victim.q_values(obs).tobytes() == module(obs).tobytes()
    with torch.no_grad():  # trained further in place: the plain calls read the same storage
        victim.network.layers[0].weight.mul_(1.5)
    assert victim.q_values(obs[0]).tobytes() == module(obs[0]).tobytes()
    # A network of another shape goes through its module.
    other = DQNVictim(name, torch.nn.Sequential(torch.nn.Linear(victim.spec.state_dim,
                                                                victim.n_actions)))
    assert other._plain_layers() is None and other.q_values(obs[0]).shape == (victim.n_actions,)


def test_dqn_gradients_flow_to_the_observation() -> None:
    victim = load_victim("cartpole")
    assert isinstance(victim, DQNVictim)
    obs = torch.zeros(1, 4, requires_grad=True)
    q = victim.q_values_torch(obs)
    q[0, 0].backward()
    assert obs.grad is not None and torch.any(obs.grad != 0)


def test_grid_victim_q_values_and_perturbed_cells() -> None:
    victim = load_victim("grid")
    assert isinstance(victim, DynaQVictim)
    start = np.array([1.0, 4.0], dtype=np.float32)
    assert victim.q_values(start).shape == (4,)
    assert victim.q_values(np.stack([start, start])).shape == (2, 4)
    assert victim.act(start) in (1, 3)  # down or right: both on a shortest path
    # a perturbed position off the grid is read as the nearest cell
    np.testing.assert_array_equal(victim.q_values([10.3, -0.8]), victim.q_table[9])


@pytest.mark.parametrize("name", DQN_DOMAINS)
def test_dqn_save_load_round_trip(name: str, tmp_path: Path) -> None:
    torch.manual_seed(0)
    victim = DQNVictim(name, build_q_network(get_domain(name)), {"seed": 5})
    path = victim.save(tmp_path / f"{name}.pt")
    loaded = load_victim(name, path)
    obs = np.ones((4, get_domain(name).state_dim), dtype=np.float32) * 0.1
    np.testing.assert_array_equal(loaded.q_values(obs), victim.q_values(obs))
    assert isinstance(loaded, DQNVictim) and loaded.metadata["seed"] == 5


def test_saved_bytes_do_not_depend_on_the_file_name(tmp_path: Path) -> None:
    victim = load_victim("acrobot")
    assert isinstance(victim, DQNVictim)
    first = victim.save(tmp_path / "one.pt").read_bytes()
    assert victim.save(tmp_path / "other" / "two.pt").read_bytes() == first


def test_dynaq_save_load_round_trip(tmp_path: Path) -> None:
    q = np.random.default_rng(0).normal(size=(100, 4))
    path = DynaQVictim(q, metadata={"seed": 1}).save(tmp_path / "grid.npz")
    loaded = load_victim("grid", path)
    assert isinstance(loaded, DynaQVictim)
    np.testing.assert_array_equal(loaded.q_table, q)
    assert loaded.metadata == {"seed": 1}


@pytest.mark.parametrize(
    ("domain", "checkpoint_of"),
    [
        ("acrobot", "cartpole"),
        ("mountaincar", "acrobot"),
        ("cartpole", "mountaincar"),
        ("grid", "cartpole"),
        ("cartpole", "grid"),
    ],
)
def test_checkpoint_of_another_domain_is_refused(domain: str, checkpoint_of: str) -> None:
    with pytest.raises(CheckpointError, match=r"domain|not an rlguard|readable"):
        load_victim(domain, default_checkpoint_path(checkpoint_of))


def test_dqn_checkpoint_says_which_domain_it_is_for(tmp_path: Path) -> None:
    victim = DQNVictim("acrobot", build_q_network(get_domain("acrobot")))
    path = victim.save(tmp_path / "acrobot.pt")
    with pytest.raises(CheckpointError, match=r"for domain 'acrobot', not 'mountaincar'"):
        load_victim("mountaincar", path)


@pytest.mark.parametrize("name", sorted(DOMAINS))
@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty"])
def test_corrupt_checkpoint_is_a_clear_error(name: str, damage: str, tmp_path: Path) -> None:
    original = default_checkpoint_path(name)
    path = tmp_path / original.name
    if damage == "garbage":
        path.write_bytes(b"\x00not a checkpoint\xff" * 50)
    elif damage == "truncated":
        path.write_bytes(original.read_bytes()[: original.stat().st_size // 2])
    else:
        path.write_bytes(b"")
    with pytest.raises(CheckpointError, match=str(path.name)):
        load_victim(name, path)


def test_missing_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_victim("cartpole", tmp_path / "nope.pt")
    with pytest.raises(RlguardError):
        load_victim("grid", tmp_path / "nope.npz")


def test_wrong_format_version_is_refused(tmp_path: Path) -> None:
    payload = torch.load(default_checkpoint_path("cartpole"), weights_only=True)
    payload["format_version"] = 99
    torch.save(payload, tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match="format version 99"):
        load_victim("cartpole", tmp_path / "future.pt")


def test_weights_that_do_not_fit_are_refused(tmp_path: Path) -> None:
    payload = torch.load(default_checkpoint_path("cartpole"), weights_only=True)
    wrong = QNetwork(4, (24, 24), 2)  # mountain car's sizes on cartpole's input
    payload["state_dict"] = wrong.state_dict()
    torch.save(payload, tmp_path / "misfit.pt")
    with pytest.raises(CheckpointError, match="do not fit"):
        load_victim("cartpole", tmp_path / "misfit.pt")


def test_checkpoint_copied_elsewhere_still_loads(tmp_path: Path) -> None:
    copy = shutil.copy(default_checkpoint_path("grid"), tmp_path / "anywhere.npz")
    assert load_victim("grid", copy).domain == "grid"
