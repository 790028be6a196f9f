"""Sequential detectors stored in a partition file serve a live stream like the batch path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from monitor.detector import SequentialMonitor
from monitor.errors import PartitionError
from monitor.features import TransitionLayout
from monitor.partition import Partition, fit_partition


def _clean(rng: np.random.Generator, episodes: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    X = rng.normal(size=(episodes * steps, TransitionLayout(2).width))
    return X, np.repeat(np.arange(episodes), steps)


@pytest.fixture
def partition() -> Partition:
    rng = np.random.default_rng(3)
    X, _ = _clean(rng, 40, 50)
    fitted = fit_partition(X, 16, seed=0, env_id="toy", layout=TransitionLayout(2))
    hold, episodes = _clean(rng, 200, 50)
    return fitted.with_sequential(hold, episodes, 0.01)


def test_round_trip_keeps_sequential_calibration(partition: Partition, tmp_path: Path) -> None:
    """Saved and loaded, the partition rebuilds the very detectors it was calibrated with."""
    path = partition.save(tmp_path / "p.npz")
    loaded = Partition.load(path)
    assert loaded.sequential == partition.sequential
    assert {c.name for c in loaded.sequential} == {"cusum", "page-hinkley"}
    for cal in loaded.sequential:
        assert np.isfinite(cal.threshold) and cal.threshold >= 0


def test_calibrated_rate_holds_on_the_holdout(partition: Partition) -> None:
    """At most 1% of the 200 held-out clean episodes reach each stored threshold."""
    rng = np.random.default_rng(3)
    _clean(rng, 40, 50)  # the fitting draw, to land on the same holdout
    hold, episodes = _clean(rng, 200, 50)
    for name in ("cusum", "page-hinkley"):
        _, _, alarm = SequentialMonitor(partition, partition.sequential_detector(name)) \
            .score_episodes(hold, episodes)
        halted = len(np.unique(episodes[alarm]))
        assert halted <= 2, (name, halted)


def test_live_updates_equal_the_batch_run(partition: Partition) -> None:
    """update() one distance at a time, reset per episode, equals run() on the whole stream."""
    rng = np.random.default_rng(9)
    X, episodes = _clean(rng, 5, 40)
    X[100:] += 3.0  # a shift from the middle of episode 2 on
    distances, _ = partition.score_batch(X)
    for name in ("cusum", "page-hinkley"):
        batch_stat, batch_alarm = partition.sequential_detector(name).run(distances, episodes)
        live = partition.sequential_detector(name)
        live_stat, live_alarm, current = [], [], None
        for d, ep in zip(distances.tolist(), episodes.tolist(), strict=True):
            if ep != current:
                live.reset()
                current = ep
            live_alarm.append(live.update(d))
            live_stat.append(live.statistic)
        np.testing.assert_array_equal(batch_stat, live_stat)
        np.testing.assert_array_equal(batch_alarm, live_alarm)
        assert batch_alarm[100:].any() and not batch_alarm[:100].any(), name


def test_missing_sequential_detector_is_a_clear_error() -> None:
    """A partition without sequential calibration says so and how to get one."""
    rng = np.random.default_rng(0)
    X, _ = _clean(rng, 5, 20)
    bare = fit_partition(X, 4, seed=0, env_id="toy", layout=TransitionLayout(2))
    with pytest.raises(PartitionError, match="no calibrated 'cusum' detector"):
        bare.sequential_detector("cusum")
