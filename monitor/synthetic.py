"""Synthetic perturbations of clean episodes: how a detector is chosen without attack data.

Each family perturbs what an agent would perceive, o~_t = o_t + delta_t from a random start
step on, and rebuilds the perceived transitions <o~_t, a_t, o~_{t+1}, r_t> the way an
attacker-proxy publishes them. Sizes are in units of each state dimension's clean standard
deviation, so the same family means the same thing in every domain. The families are generic
(noise, offsets, drifts, spikes, scaling, a jump into another clean trace); none is one of the
attacks rlguard is evaluated on, and a subtle and a plain size of each are used so that the
choice rewards detectors that see small perturbations too.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rlguard.monitor.features import TransitionLayout
from rlguard.monitor.scores import action_columns

__all__ = ["FAMILIES", "PerturbedSet", "perturb_episodes"]

Perturb = Callable[[NDArray[np.float64], int, np.random.Generator, "_Context"], NDArray[np.float64]]


@dataclass(frozen=True)
class _Context:
    std: NDArray[np.float64]
    mean: NDArray[np.float64]
    pool: list[NDArray[np.float64]]  # observation sequences of other clean episodes


def _noise(c: float) -> Perturb:
    def f(obs: NDArray[np.float64], t0: int, rng: np.random.Generator, ctx: _Context
          ) -> NDArray[np.float64]:
        out = obs.copy()
        out[t0:] += rng.normal(0.0, c, size=out[t0:].shape) * ctx.std
        return out
    return f


def _offset(c: float) -> Perturb:
    def f(obs: NDArray[np.float64], t0: int, rng: np.random.Generator, ctx: _Context
          ) -> NDArray[np.float64]:
        out = obs.copy()
        d = int(rng.integers(obs.shape[1]))
        out[t0:, d] += rng.choice((-1.0, 1.0)) * c * ctx.std[d]
        return out
    return f


def _drift(c: float, steps: int = 50) -> Perturb:
    def f(obs: NDArray[np.float64], t0: int, rng: np.random.Generator, ctx: _Context
          ) -> NDArray[np.float64]:
        out = obs.copy()
        d = int(rng.integers(obs.shape[1]))
        ramp = np.minimum(np.arange(len(obs) - t0) + 1, steps) / steps
        out[t0:, d] += rng.choice((-1.0, 1.0)) * c * ctx.std[d] * ramp
        return out
    return f


def _spikes(c: float, rate: float = 0.2) -> Perturb:
    def f(obs: NDArray[np.float64], t0: int, rng: np.random.Generator, ctx: _Context
          ) -> NDArray[np.float64]:
        out = obs.copy()
        n = len(obs) - t0
        hit = rng.random(n) < rate
        dims = rng.integers(obs.shape[1], size=n)
        sign = rng.choice((-1.0, 1.0), size=n)
        rows = np.flatnonzero(hit)
        out[t0 + rows, dims[rows]] += sign[rows] * c * ctx.std[dims[rows]]
        return out
    return f


def _scale(c: float) -> Perturb:
    def f(obs: NDArray[np.float64], t0: int, rng: np.random.Generator, ctx: _Context
          ) -> NDArray[np.float64]:
        out = obs.copy()
        out[t0:] = ctx.mean + (1.0 + c) * (out[t0:] - ctx.mean)
        return out
    return f


def _splice(obs: NDArray[np.float64], t0: int, rng: np.random.Generator, ctx: _Context
            ) -> NDArray[np.float64]:
    """From t0 on, the agent perceives another clean episode's trace (a replay)."""
    out = obs.copy()
    other = ctx.pool[int(rng.integers(len(ctx.pool)))]
    need = len(obs) - t0
    start = int(rng.integers(max(1, len(other) - need + 1)))
    piece = other[start : start + need]
    if len(piece) < need:  # a short donor repeats its last state: still a clean-looking trace
        piece = np.vstack([piece, np.repeat(piece[-1:], need - len(piece), axis=0)])
    out[t0:] = piece
    return out


FAMILIES: dict[str, Perturb] = {
    "noise-0.05": _noise(0.05),
    "noise-0.2": _noise(0.2),
    "offset-0.25": _offset(0.25),
    "offset-1": _offset(1.0),
    "drift-1": _drift(1.0),
    "spikes-0.5": _spikes(0.5),
    "spikes-2": _spikes(2.0),
    "scale-0.1": _scale(0.1),
    "splice": _splice,
}


@dataclass(frozen=True, eq=False)
class PerturbedSet:
    """Perturbed copies of clean episodes: rows, episode ids, the first perturbed row of each."""

    family: str
    X: NDArray[np.float64]
    episode: NDArray[np.int64]
    attack_start: dict[int, int]  # episode id -> index within the episode of its first bad row


def _observations(X: NDArray[np.float64], layout: TransitionLayout) -> NDArray[np.float64]:
    """o_0..o_T of one chained episode: s of the first row, then every s'."""
    n = layout.state_dim
    s_next = X[:, n + action_columns(layout) : 2 * n + action_columns(layout)]
    return np.vstack([X[:1, :n], s_next])


def _rebuild(X: NDArray[np.float64], obs: NDArray[np.float64], layout: TransitionLayout
             ) -> NDArray[np.float64]:
    n, na = layout.state_dim, action_columns(layout)
    out = X.copy()
    out[:, :n] = obs[:-1]
    out[:, n + na : 2 * n + na] = obs[1:]
    return out


def perturb_episodes(
    X: NDArray[np.float64],
    episodes: NDArray[np.int64],
    layout: TransitionLayout,
    state_std: NDArray[np.float64],
    state_mean: NDArray[np.float64],
    *,
    seed: int,
    families: tuple[str, ...] = tuple(FAMILIES),
    max_start: int = 20,
) -> list[PerturbedSet]:
    """One perturbed copy of every clean episode (of 2+ steps) per family."""
    if layout.kind != "transition":
        return []
    ids = np.unique(episodes)
    by_ep = {int(e): X[episodes == e] for e in ids}
    by_ep = {e: rows for e, rows in by_ep.items() if len(rows) >= 2}
    obs = {e: _observations(rows, layout) for e, rows in by_ep.items()}
    std = np.where(state_std > 1e-12, state_std, 1.0)
    out = []
    for fi, family in enumerate(families):
        fn = FAMILIES[family]
        rng = np.random.default_rng([seed, fi])
        parts, eps, starts = [], [], {}
        for e, rows in by_ep.items():
            pool = [o for other, o in obs.items() if other != e] or [obs[e]]
            ctx = _Context(std=std, mean=state_mean, pool=pool)
            t0 = int(rng.integers(1, min(len(rows), max_start) + 1))  # first perturbed o_t
            perturbed = fn(obs[e], t0, rng, ctx)
            parts.append(_rebuild(rows, perturbed, layout))
            eps.append(np.full(len(rows), e))
            starts[e] = t0 - 1  # row t0 - 1 is the first whose s' is perturbed
        if parts:
            out.append(PerturbedSet(family, np.vstack(parts), np.concatenate(eps), starts))
    return out
