"""Splitting clean data by whole episodes (fit / calibrate / test never share an episode)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rlguard.monitor.errors import MonitorError


def episode_masks(
    episodes: ArrayLike, fractions: Sequence[float], seed: int
) -> list[NDArray[np.bool_]]:
    """Row masks, one per fraction, each taking whole episodes drawn at random.

    Part sizes are rounded; the first part (the one fitted on) keeps at least one episode.
    """
    ep = np.asarray(episodes)
    if any(f < 0 for f in fractions) or not np.isclose(sum(fractions), 1.0):
        msg = f"fractions must be non-negative and sum to 1, got {list(fractions)}"
        raise MonitorError(msg)
    ids = np.random.default_rng(seed).permutation(np.unique(ep))
    if ids.size == 0:
        raise MonitorError("no episodes to split")
    cuts = np.round(np.cumsum(fractions)[:-1] * len(ids)).astype(int)
    cuts = np.maximum(cuts, 1)  # the first part keeps at least one episode
    return [np.isin(ep, part) for part in np.split(ids, cuts)]
