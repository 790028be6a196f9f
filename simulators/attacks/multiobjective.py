"""The paper's multi-objective (MO) attack: an RL attacker choosing, each step, no attack or one
vector of the set, trained for reward ``w * damage - (1 - w) * cost`` (see `train_mo`).

A trained attacker is a small Q-network over {0 = no attack, 1..N = vector i}; its input is the
true observation standardised by clean-state statistics, plus the episode's elapsed fraction
t / K (the victim's return is over K steps, so the attacker's problem is only Markov with t),
and with `inputs="flips"` (the default) the Q each vector would make the victim lose at this
state (`base.flip_losses`, in the damage unit): the white-box knowledge the strategically-timed
and Q-value attacks use. `inputs="state"` is the paper's attacker (state and t only). The
strategy counts t itself: callers must `reset(None)` at every env reset, as the contract says.
Checkpoints live in `simulators/checkpoints/attackers/<domain>-w<w>.pt` (a `torch.save` dict of
plain types and tensors, loaded with `weights_only=True`).
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from rlguard.simulators.attacks.base import (
    AttackConfigError,
    AttackContext,
    AttackDecision,
    AttackStrategy,
    flip_losses,
)

if TYPE_CHECKING:
    from rlguard.simulators.victims import Victim

MO_FORMAT = "rlguard.mo-attacker"
MO_FORMAT_VERSION = 1
ATTACKER_DIR = Path(__file__).resolve().parent.parent / "checkpoints" / "attackers"
HIDDEN = (64, 64)
INPUTS = ("flips", "state")  # the attacker's input beyond state and t: flip losses, or nothing


def attacker_path(domain: str, w: float) -> Path:
    return ATTACKER_DIR / f"{domain}-w{w:g}.pt"


def attacker_input(
    obs: NDArray[np.float64],
    t: int,
    max_steps: int,
    losses: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """The attacker's observation: the true state, the elapsed fraction of the episode and, for
    `inputs="flips"`, each vector's flip loss in the damage unit."""
    x = np.append(np.asarray(obs, dtype=np.float64).ravel(), t / max_steps)
    return x if losses is None else np.concatenate([x, np.asarray(losses, dtype=np.float64)])


def _register_scaling(
    module: nn.Module,
    state_dim: int,
    obs_mean: NDArray[np.float64],
    obs_std: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Buffers `obs_mean`, `obs_std` standardising (state, t / K); returns the std. A constant
    dimension (std 0) is left as is rather than blown up."""
    mean = np.append(np.asarray(obs_mean, dtype=np.float64).ravel()[:state_dim], 0.5)
    std = np.asarray(obs_std, dtype=np.float64).ravel()[:state_dim]
    std = np.append(np.where(std > 1e-8, std, 1.0), 0.3)
    module.register_buffer("obs_mean", torch.as_tensor(mean, dtype=torch.float32))
    module.register_buffer("obs_std", torch.as_tensor(std, dtype=torch.float32))
    return std


def _mlp(width: int, hidden: tuple[int, ...], out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(width, h), nn.ReLU()]
        width = h
    layers.append(nn.Linear(width, out))
    return nn.Sequential(*layers)


class AttackerNetwork(nn.Module):
    """The paper's attacker (`inputs="state"`): Q over the choices from (state, t / K).

    `state_dim` counts the state only; the network takes `state_dim + 1` inputs (time last) and
    standardises them with buffers saved alongside.
    """

    def __init__(
        self,
        state_dim: int,
        n_choices: int,
        obs_mean: NDArray[np.float64],
        obs_std: NDArray[np.float64],
        hidden: tuple[int, ...] = HIDDEN,
    ) -> None:
        super().__init__()
        _register_scaling(self, state_dim, obs_mean, obs_std)
        self.hidden = tuple(hidden)
        self.layers = _mlp(state_dim + 1, self.hidden, n_choices)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.layers((obs - self.obs_mean) / self.obs_std)


class FlipAttackerNetwork(nn.Module):
    """The white-box attacker (`inputs="flips"`): one scorer shared by every choice.

    Its input is (state, t / K, flip loss of vectors 1..N). The Q of choice k is the same MLP
    applied to (standardised state and t, the choice's flip loss, 1[k > 0], v_k / std), with
    choice 0 (no attack) the zero vector of loss 0: what it learns about one vector's flips
    carries over to the others, which a head per choice would have to learn N times.

    A vector with flip loss 0 leaves the victim's action (and so the env) as it is, at a cost:
    it is dominated by "no attack" and masked out (Q = -inf), in training and when attacking.
    """

    def __init__(
        self,
        state_dim: int,
        vectors: NDArray[np.float64],
        obs_mean: NDArray[np.float64],
        obs_std: NDArray[np.float64],
        hidden: tuple[int, ...] = HIDDEN,
    ) -> None:
        super().__init__()
        std = _register_scaling(self, state_dim, obs_mean, obs_std)
        rows = np.asarray(vectors, dtype=np.float64) / std[:state_dim]
        choices = np.vstack([np.zeros((1, state_dim)), rows])
        self.register_buffer("choices", torch.as_tensor(choices, dtype=torch.float32))
        self.state_dim = state_dim
        self.hidden = tuple(hidden)
        self.layers = _mlp(2 * state_dim + 3, self.hidden, 1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        d = self.state_dim
        base = (obs[:, : d + 1] - self.obs_mean) / self.obs_std
        n = self.choices.shape[0]
        losses = torch.cat([torch.zeros_like(obs[:, :1]), obs[:, d + 1 :]], dim=1)
        attack = torch.ones(n, dtype=obs.dtype, device=obs.device)
        attack[0] = 0.0
        per_choice = torch.cat(
            [
                base[:, None, :].expand(-1, n, -1),
                losses[:, :, None],
                attack[None, :, None].expand(obs.shape[0], -1, -1),
                self.choices[None].expand(obs.shape[0], -1, -1),
            ],
            dim=2,
        )
        q = self.layers(per_choice).squeeze(2)
        return torch.where(available_choices(obs, d), q, torch.full_like(q, -torch.inf))


def available_choices(obs: torch.Tensor, state_dim: int) -> torch.Tensor:
    """(B, N + 1) bool: no attack, and the vectors whose flip loss (in `obs`) is positive."""
    always = torch.ones_like(obs[:, :1], dtype=torch.bool)
    return torch.cat([always, obs[:, state_dim + 1 :] > 0], dim=1)


def save_attacker(
    path: Path,
    network: AttackerNetwork | FlipAttackerNetwork,
    *,
    domain: str,
    w: float,
    vectors: NDArray[np.float64],
    metadata: dict[str, Any],
    inputs: str = "state",
    unit: float = 1.0,
) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    plain = {
        str(k): (v if isinstance(v, bool | int | float | str) else str(v))
        for k, v in metadata.items()
    }
    payload = {
        "format": MO_FORMAT,
        "format_version": MO_FORMAT_VERSION,
        "domain": domain,
        "w": float(w),
        "vectors": torch.as_tensor(np.asarray(vectors), dtype=torch.float64),
        "hidden": list(network.hidden),
        "inputs": inputs,
        "damage_unit": float(unit),
        "state_dict": {k: v.detach().clone() for k, v in network.state_dict().items()},
        "metadata": plain,
    }
    torch.save(payload, path)
    return path


def load_attacker(
    path: Path, domain: str, w: float
) -> tuple[AttackerNetwork | FlipAttackerNetwork, dict[str, Any]]:
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError as exc:
        raise AttackConfigError(
            f"no MO attacker checkpoint {path}; train one with "
            f"`rlguard train-attacker --env {domain} --w {w:g}`"
        ) from exc
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError) as exc:
        raise AttackConfigError(f"{path}: not a readable MO attacker checkpoint ({exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != MO_FORMAT:
        raise AttackConfigError(f"{path}: not an rlguard MO attacker checkpoint")
    if payload.get("format_version") != MO_FORMAT_VERSION:
        raise AttackConfigError(f"{path}: format version {payload.get('format_version')!r}")
    if payload.get("domain") != domain or abs(float(payload.get("w", -1)) - w) > 1e-9:
        raise AttackConfigError(
            f"{path}: attacker for {payload.get('domain')!r} w={payload.get('w')}, "
            f"not {domain!r} w={w:g}"
        )
    vectors = payload["vectors"].numpy()
    state = payload["state_dict"]
    dim = vectors.shape[1]
    # Attackers saved before the flip inputs existed see the state and t only.
    inputs = str(payload.get("inputs", "state"))
    if inputs not in INPUTS:
        raise AttackConfigError(f"{path}: unknown attacker inputs {inputs!r}")
    mean, std = state["obs_mean"].numpy()[:dim], state["obs_std"].numpy()[:dim]
    hidden = tuple(payload.get("hidden", HIDDEN))
    net: AttackerNetwork | FlipAttackerNetwork
    if inputs == "flips":
        net = FlipAttackerNetwork(dim, vectors, mean, std, hidden)
    else:
        net = AttackerNetwork(dim, len(vectors) + 1, mean, std, hidden)
    try:
        net.load_state_dict(state)
    except (RuntimeError, KeyError) as exc:
        raise AttackConfigError(f"{path}: weights do not fit ({exc})") from exc
    return net.eval(), {
        "vectors": vectors,
        "inputs": inputs,
        "unit": float(payload.get("damage_unit", 1.0)),
        "metadata": dict(payload.get("metadata", {})),
    }


class MOAttack(AttackStrategy):
    """Greedy policy of a trained MO attacker: choice 0 = no attack, i = vector i."""

    def __init__(
        self,
        ctx: AttackContext,
        seed: int | None,
        *,
        w: float,
        network: AttackerNetwork | FlipAttackerNetwork,
        max_steps: int,
        inputs: str = "state",
        unit: float = 1.0,
    ) -> None:
        super().__init__(ctx, seed)
        self.name = f"mo-{w:g}"
        self.w = w
        self.network = network
        self.max_steps = max_steps
        self.inputs = inputs
        self.unit = unit
        self.t = 0  # decisions since the last reset: the episode step of `obs_true`

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self.t = 0

    @classmethod
    def from_checkpoint(
        cls, ctx: AttackContext, seed: int | None, *, w: float, path: Any = None
    ) -> MOAttack:
        file = Path(path) if path is not None else attacker_path(ctx.domain, w)
        network, info = load_attacker(file, ctx.domain, w)
        if info["vectors"].shape != ctx.vectors.shape or not np.allclose(
            info["vectors"], ctx.vectors
        ):
            raise AttackConfigError(
                f"{file}: attacker was trained on another perturbation set than the one asked for"
            )
        from rlguard.simulators.domains import get_domain

        return cls(
            ctx,
            seed,
            w=w,
            network=network,
            max_steps=get_domain(ctx.domain).max_steps,
            inputs=info["inputs"],
            unit=info["unit"],
        )

    def observe(self, obs_true: NDArray[np.float64], victim: Victim, t: int) -> NDArray[np.float64]:
        """The network's input at this state and step."""
        losses = None
        if self.inputs == "flips":
            losses = flip_losses(self.ctx, victim, obs_true) / self.unit
        return attacker_input(obs_true, t, self.max_steps, losses)

    def choose(self, x: NDArray[np.float64]) -> int:
        with torch.no_grad():
            q = self.network(torch.as_tensor(x[None], dtype=torch.float32))
        return int(torch.argmax(q[0]))

    def decide(self, obs_true: NDArray[np.float64], victim: Victim) -> AttackDecision:
        choice = self.choose(self.observe(obs_true, victim, self.t))
        self.t += 1
        if choice == 0:
            return self._clean()
        return self._deliver(obs_true, victim, choice)
