"""`torch:PATH` policies: a TorchScript file acts in our domains and in `rlguard collect`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from rlguard.protocol.batch import TransitionBatch
from rlguard.services.cli import main
from rlguard.simulators.errors import CheckpointError
from rlguard.simulators.policies import TorchPolicy, is_policy_spec, load_domain_policy

# cartpole: push towards the pole's fall (theta + 0.5 theta_dot), a controller that balances
WEIGHTS = torch.tensor([[0.0, 0.0, -1.0, -0.5], [0.0, 0.0, 1.0, 0.5]])


class _Linear(nn.Module):
    def __init__(self, weights: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("weights", weights)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return obs @ self.weights.T


class _Actions(nn.Module):
    """Returns the action itself: right when the pole falls right."""

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs[:, 2] + 0.5 * obs[:, 3] > 0).long()


def _save(module: nn.Module, path: Path) -> Path:
    torch.jit.script(module.eval()).save(str(path))
    return path


def test_a_torchscript_file_acts_greedily_on_its_preferences(tmp_path: Path) -> None:
    path = _save(_Linear(WEIGHTS), tmp_path / "pd.pt")
    policy = load_domain_policy(f"torch:{path}", "cartpole")
    assert isinstance(policy, TorchPolicy) and policy.outputs == "preferences"
    obs = np.random.default_rng(0).normal(0.0, 0.1, size=(50, 4)).astype(np.float32)
    expected = (obs @ WEIGHTS.numpy().T).argmax(axis=1)
    assert [policy.act(o) for o in obs] == expected.tolist()
    assert policy.q_values(obs).shape == (50, 2)
    assert policy.identity.startswith("sha256:")


def test_a_module_returning_actions_acts_them(tmp_path: Path) -> None:
    path = _save(_Actions(), tmp_path / "actions.pt")
    policy = load_domain_policy(f"torch:{path}", "cartpole")
    assert policy.outputs == "actions"
    assert policy.act(np.array([0.0, 0.0, 0.1, 0.0], np.float32)) == 1
    assert policy.act(np.array([0.0, 0.0, -0.1, 0.0], np.float32)) == 0
    assert policy.q_values(np.array([0.0, 0.0, 0.1, 0.0], np.float32)).tolist() == [0.0, 1.0]


def test_a_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no such TorchScript policy file"):
        load_domain_policy(f"torch:{tmp_path / 'absent.pt'}", "cartpole")


def test_a_file_that_is_not_torchscript_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "junk.pt"
    path.write_bytes(b"not a module")
    with pytest.raises(CheckpointError, match="not a TorchScript module"):
        load_domain_policy(f"torch:{path}", "cartpole")


def test_a_module_for_other_observations_is_refused(tmp_path: Path) -> None:
    # MountainCar's 2-dimensional observations, offered to CartPole's 4
    path = _save(_Linear(torch.ones(3, 2)), tmp_path / "mc.pt")
    with pytest.raises(CheckpointError, match=r"does not take a \(4, 4\) float32"):
        load_domain_policy(f"torch:{path}", "cartpole")


def test_a_module_for_other_actions_is_refused(tmp_path: Path) -> None:
    # four observations in, three preferences out: Acrobot's actions, not CartPole's two
    path = _save(_Linear(torch.ones(3, 4)), tmp_path / "three.pt")
    with pytest.raises(CheckpointError, match=r"returns \(4, 3\).*needs \(4, 2\) float"):
        load_domain_policy(f"torch:{path}", "cartpole")


def test_policy_specs_are_told_from_module_callables() -> None:
    assert is_policy_spec("torch:agent.pt")
    assert not is_policy_spec("mypolicies:act")
    assert not is_policy_spec("random")


def test_collect_runs_a_torch_policy(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _save(_Linear(WEIGHTS), tmp_path / "pd.pt")
    out = tmp_path / "batch.npz"
    code = main(["collect", "--env", "cartpole", "--policy", f"torch:{path}", "--episodes", "3",
                 "--seed", "5", "--out", str(out), "--no-progress"])
    assert code == 0, capsys.readouterr().err
    batch = TransitionBatch.load(out)
    assert batch.n_episodes == 3
    expected = (batch.s @ WEIGHTS.numpy().T.astype(np.float64)).argmax(axis=1)
    assert np.array_equal(batch.a[:, 0], expected)
    assert np.bincount(batch.episode).min() > 100  # it balances: a real controller acted
    assert batch.policies == (load_domain_policy(f"torch:{path}", "cartpole").identity,)


@pytest.mark.parametrize(("make", "message"), [
    (lambda d: d / "absent.pt", "no such TorchScript policy file"),
    (lambda d: _save(_Linear(torch.ones(3, 4)), d / "three.pt"), "needs (4, 2) float"),
])
def test_collect_refuses_a_torch_policy_that_does_not_fit(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], make: object, message: str,
) -> None:
    path = make(tmp_path)  # type: ignore[operator]
    out = tmp_path / "batch.npz"
    code = main(["collect", "--env", "cartpole", "--policy", f"torch:{path}", "--episodes", "2",
                 "--out", str(out), "--no-progress"])
    assert code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()
