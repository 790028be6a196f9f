"""A run id used again by a new agent session gets its own verdicts, never the last session's.

Every publisher keeps a cache of its recent samples, and a subscriber that meets a publisher
fetches it (that is what recovers what a router outage drops). A long-lived monitor's score
publisher for run "lab-1" therefore offers the previous session's scores to the next session
that joins under "lab-1", for global steps 0, 1, 2, ... that the new session will use again.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from rlguard.monitor.partition import Partition
from rlguard.protocol import ErrorReport, Keys
from rlguard.services.client import Guard, GuardError
from rlguard.services.settings import MonitorNodeSettings

from .conftest import Hub, wildcard_monitor

pytestmark = pytest.mark.integration
RUN = "lab-1"
STEPS = 20


@pytest.fixture
def monitor(hub: Hub, cartpole_partition: Path) -> Iterator[None]:
    """One monitor for every run, alive across both sessions (as deployed)."""
    with wildcard_monitor(hub, cartpole_partition):
        yield


def _session(hub: Hub, rows: list[tuple[list[float], int, list[float], float]],
             cached: int = 0) -> list[float]:
    """One gated session of `rows` under RUN: the distance of each verdict. With `cached`,
    first wait (bounded) until that many scores of an earlier session have been offered."""
    distances = []
    with Guard(run_id=RUN, connect=[hub.endpoint], score_timeout_s=10.0) as guard:
        deadline = time.monotonic() + 10.0
        while guard.foreign_scores < cached:  # the monitor's cache, offered to a late joiner
            assert time.monotonic() < deadline, f"{guard.foreign_scores} cached scores came"
            guard.poll()
            time.sleep(0.01)
        assert guard.foreign_scores == cached and not guard.poll()
        guard.start_episode(rows[0][0], "cartpole")
        for s, a, s_next, r in rows:
            g = guard.publish(s, a, s_next, r, terminated=False, truncated=False)
            score = guard.verdict(g)
            assert score is not None, f"no verdict for global step {g}"
            assert score.global_step == g
            distances.append(score.distance)
    return distances


def _cartpole_rows(seed: int, noise: float) -> list[tuple[list[float], int, list[float], float]]:
    env = gym.make("CartPole-v1")
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rows = []
    for _ in range(STEPS):
        a = int(rng.integers(2))
        nxt, r, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            nxt, _ = env.reset()
        s_next = nxt + noise * rng.normal(size=nxt.shape)
        rows.append((obs.tolist(), a, s_next.tolist(), float(r)))
        obs = nxt
    env.close()
    return rows


def test_a_new_session_is_not_answered_with_the_last_sessions_scores(
        hub: Hub, monitor: None, cartpole_partition: Path) -> None:
    partition = Partition.load(cartpole_partition)
    first = _cartpole_rows(seed=1, noise=3.0)  # far off: large distances, alarms
    second = _cartpole_rows(seed=2, noise=0.0)
    d_first = _session(hub, first)
    # Session 1's scores are offered but its first `publisher_after_rows`: a wildcard
    # monitor sends a run's first verdicts as plain puts (no publisher, no cache).
    after = MonitorNodeSettings(partition=cartpole_partition).publisher_after_rows
    assert STEPS - after >= 8
    d_second = _session(hub, second, cached=STEPS - after)
    for rows, got in ((first, d_first), (second, d_second)):
        X = np.stack([partition.layout.row(s, a, s_next, r) for s, a, s_next, r in rows])
        want, _ = partition.score_batch(X)
        np.testing.assert_array_equal(got, want)  # each session's own transitions, bit for bit
    assert min(d_first) > max(d_second)  # the two sessions' verdicts cannot be mistaken


def test_an_earlier_sessions_rejected_input_is_not_this_sessions_error(
        hub: Hub, cartpole_partition: Path) -> None:
    """The monitor's report on session 1's malformed transition ends session 1's wait with
    the error; session 2 under the same run id is offered that report too (the run's own
    monitor's error publisher caches it; a wildcard monitor's reports are plain puts), counts
    it as not its own and runs on."""
    hub.start("monitor", MonitorNodeSettings(run_id=RUN, partition=cartpole_partition,
                                             bus=hub.client(), idle_timeout_s=30))
    rows = _cartpole_rows(seed=3, noise=0.0)
    with Guard(run_id=RUN, connect=[hub.endpoint], score_timeout_s=10.0) as guard:
        guard.start_episode(rows[0][0], "cartpole")
        g = guard.publish([0.0, 0.0, 0.0], 0, [0.0, 0.0, 0.0], 1.0, False, False)  # 3 of 4
        with pytest.raises(GuardError, match=r"the monitor rejected this run.s stream: .*"
                                             r"3 components"):
            guard.verdict(g)
    partition = Partition.load(cartpole_partition)
    with Guard(run_id=RUN, connect=[hub.endpoint], score_timeout_s=10.0) as guard:
        deadline = time.monotonic() + 5.0
        while guard.foreign_errors + len(guard.monitor_errors) == 0:  # the cached report
            assert time.monotonic() < deadline, "the earlier session's report never came"
            guard.poll()
            time.sleep(0.01)
        assert guard.foreign_errors == 1
        guard.start_episode(rows[0][0], "cartpole")
        for s, a, s_next, r in rows:
            score = guard.verdict(guard.publish(s, a, s_next, r, False, False))
            assert score is not None
            want, _ = partition.score_batch(partition.layout.row(s, a, s_next, r)[None, :])
            assert score.distance == want[0]


def test_a_report_naming_no_session_counts_unless_older_than_the_session(
        hub: Hub, monitor: None) -> None:
    """A monitor too old to know sessions, a lost sample, unreadable bytes: a report without a
    session is this session's when stamped after it opened (a wait ends with the error), and
    a cache's replay when stamped well before (counted, the session runs on)."""
    rows = _cartpole_rows(seed=4, noise=0.0)
    key = Keys(RUN).error("monitor")
    with Guard(run_id=RUN, connect=[hub.endpoint], score_timeout_s=10.0) as guard:
        hub.bus.publish(key, ErrorReport(run_id=RUN, node="monitor", key=key, error="stale",
                                         error_count=1, timestamp=time.time() - 60.0))
        deadline = time.monotonic() + 5.0
        while guard.foreign_errors == 0:
            assert time.monotonic() < deadline, "the stale report never came"
            guard.poll()
            time.sleep(0.01)
        guard.start_episode(rows[0][0], "cartpole")
        s, a, s_next, r = rows[0]
        assert guard.verdict(guard.publish(s, a, s_next, r, False, False)) is not None
        hub.bus.publish(key, ErrorReport(run_id=RUN, node="monitor", key=key,
                                         error="invalid transition message: session: Extra "
                                               "inputs are not permitted", error_count=2))
        s, a, s_next, r = rows[1]
        g = guard.publish(s, a, s_next, r, False, False)
        with pytest.raises(GuardError, match="Extra inputs are not permitted"):
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:  # the report may trail this step's own score
                guard.verdict(g)
                g = guard.publish(s, a, s_next, r, False, False)
