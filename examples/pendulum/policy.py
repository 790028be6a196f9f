"""A scripted Pendulum-v1 agent: pump energy until near the top, then balance (PD control).

Used as `rlguard collect --policy examples.pendulum.policy:swing_up` and as the live agent.
"""

from __future__ import annotations

import math

import numpy as np

MAX_TORQUE = 2.0


def swing_up(observation: np.ndarray) -> np.ndarray:
    """Torque for observation (cos theta, sin theta, theta dot); theta = 0 is upright."""
    cos_t, sin_t, omega = (float(v) for v in observation)
    theta = math.atan2(sin_t, cos_t)
    if cos_t > 0.95:
        torque = -10.0 * theta - 2.0 * omega
    else:
        # omega' = 15 sin(theta) + 3 u, so E = omega^2 / 2 + 15 (cos theta - 1) is 0 upright
        # at rest, and dE/dt = 3 u omega: push along omega while E < 0, coast otherwise.
        energy = 0.5 * omega**2 + 15.0 * (cos_t - 1.0)
        torque = math.copysign(MAX_TORQUE, omega) if energy < 0 else 0.0
    return np.array([min(max(torque, -MAX_TORQUE), MAX_TORQUE)], dtype=np.float32)
