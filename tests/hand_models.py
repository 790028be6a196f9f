"""A 2-D toy system and a least-squares forward model, for tests that must not train a network.

The toy system is a damped noisy rotation with an additive push:
s' = A s + b a + noise, A = 0.99 R(0.2), b = (0, 0.1), a in {0, 1} chosen by a fixed policy
(push when s_0 < 0), reward r = s_0. Its forward model s' - s = (A - I) s + b a is linear, so a
least-squares fit recovers it and gives a real `DynamicsScore` without torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
from numpy.typing import NDArray

from rlguard.monitor.features import TransitionLayout
from rlguard.monitor.fitting import FitConfig, dynamics_split, fit_monitor
from rlguard.monitor.partition import Partition
from rlguard.monitor.scores import DynamicsScore, action_columns

LAYOUT = TransitionLayout(state_dim=2)  # columns s0, s1, a, s'0, s'1, r
ANGLE = 0.2
DAMPING = 0.99
PUSH = np.array([0.0, 0.1])
NOISE = 0.01
A_MATRIX = DAMPING * np.array([[np.cos(ANGLE), -np.sin(ANGLE)], [np.sin(ANGLE), np.cos(ANGLE)]])


def rotation_episodes(
    n_episodes: int, length: int, seed: int, *, first_episode: int = 0
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Clean rows (LAYOUT) and episode ids of `n_episodes` episodes of `length` steps."""
    rng = np.random.default_rng(seed)
    rows, episodes = [], []
    for e in range(n_episodes):
        phase = rng.uniform(0.0, 2 * np.pi)
        s = rng.uniform(0.5, 1.5) * np.array([np.cos(phase), np.sin(phase)])
        for _ in range(length):
            a = 1.0 if s[0] < 0 else 0.0
            s_next = A_MATRIX @ s + PUSH * a + rng.normal(0.0, NOISE, size=2)
            rows.append([s[0], s[1], a, s_next[0], s_next[1], s[0]])
            episodes.append(first_episode + e)
            s = s_next
    return np.asarray(rows), np.asarray(episodes, dtype=np.int64)


def linear_dynamics(
    X: NDArray[np.float64],
    episodes: NDArray[np.int64] | None = None,
    layout: TransitionLayout = LAYOUT,
    *,
    seed: int = 0,
    on_epoch: object = None,  # fit_dynamics' progress hook: a closed form has no epochs
) -> DynamicsScore:
    """A one-layer (linear) `DynamicsScore` fitted by least squares on the rows.

    Same signature as `rlguard.monitor.scores.fit_dynamics`, so a test can stand it in for the MLP.
    """
    del episodes, seed  # a closed-form fit uses every row and no randomness
    n = layout.state_dim
    n_in = n + action_columns(layout)
    inputs = X[:, :n_in]
    delta = X[:, n_in : n_in + n] - X[:, :n]
    in_mean, in_std = inputs.mean(0), np.where(inputs.std(0) > 1e-12, inputs.std(0), 1.0)
    out_mean, out_std = delta.mean(0), np.where(delta.std(0) > 1e-12, delta.std(0), 1.0)
    xs = (inputs - in_mean) / in_std
    ys = (delta - out_mean) / out_std
    design = np.column_stack([xs, np.ones(len(xs))])
    coef, *_ = np.linalg.lstsq(design, ys, rcond=None)
    weights, bias = coef[:-1], coef[-1]
    resid = ys - design @ coef
    residual_std = np.maximum(np.sqrt(np.mean(resid * resid, axis=0)), 1e-3)
    return DynamicsScore([weights], [bias], in_mean, in_std, out_mean, out_std, residual_std, n)


@dataclass(frozen=True, eq=False)
class RotationMonitor:
    """A monitor fitted on the toy system, with the clean episodes it was fitted on."""

    partition: Partition
    config: FitConfig
    X_fit: NDArray[np.float64]
    ep_fit: NDArray[np.int64]
    X_cal: NDArray[np.float64]
    ep_cal: NDArray[np.int64]


ROTATION_CONFIG = FitConfig(k=12, seed=0, target_rate=0.1, scaling="standard")


@cache
def rotation_monitor() -> RotationMonitor:
    """Every score (the linear forward model stands in for the MLP), every default rule:
    12 fit episodes, 60 calibration episodes (30 reference, 30 threshold), 40 steps each."""
    X_fit, ep_fit = rotation_episodes(12, 40, seed=10)
    X_cal, ep_cal = rotation_episodes(60, 40, seed=11, first_episode=100)
    model_rows, _ = dynamics_split(ep_fit, ROTATION_CONFIG)  # what fit_monitor trains on
    partition = fit_monitor(X_fit, ep_fit, X_cal, ep_cal, layout=LAYOUT, env_id="rotation",
                            config=ROTATION_CONFIG, meta={"system": "rotation"},
                            dynamics=linear_dynamics(X_fit[model_rows], ep_fit[model_rows]))
    return RotationMonitor(partition, ROTATION_CONFIG, X_fit, ep_fit, X_cal, ep_cal)
