"""Faults over a real loopback bus: a dead or frozen monitor, a router killed mid-run, fuzzed
input under valid traffic, many runs under one wildcard monitor, a router that comes late.

Quick enough for CI (`make test-chaos`), and part of the default suite. The same scenarios,
larger, give the figures of `benchmarks/reliability.py`.
"""

from __future__ import annotations

import contextlib
import queue
import signal
import threading
import time

import pytest

from rlguard.services.bus import Bus, BusError
from rlguard.services.demo import free_port
from rlguard.services.settings import BusSettings
from tests.harness import reliability

pytestmark = [pytest.mark.integration, pytest.mark.chaos]
LEASE_MS = BusSettings().lease_ms
#: One step of the run, with room for a loaded 2-core machine.
STEP_BUDGET_MS = 200.0


def test_killed_monitor_suspends_the_agent_at_once_and_a_new_one_resumes_it() -> None:
    result = reliability.monitor_loss(signal.SIGKILL)
    assert result.suspend_ms <= STEP_BUDGET_MS  # the socket closes: no lease to wait for
    assert result.actions_after_suspend == 0
    assert result.episodes_ended_while_suspended == 1  # the halted one, then the env waits
    assert result.resumed


def test_frozen_monitor_is_caught_by_the_lease() -> None:
    result = reliability.monitor_loss(signal.SIGSTOP)
    # Frozen, its socket stays open: only the lease can tell, so not before ~3/4 of it.
    assert 0.5 * LEASE_MS <= result.suspend_ms <= LEASE_MS + STEP_BUDGET_MS
    assert result.actions_after_suspend == 0
    # The victim is ungated: until the lease ran out it acted ahead of its verdicts, at most
    # --max-unscored of them (at least one: it was acting, so the bound is what held it).
    assert 1 <= result.unscored_actions <= result.max_unscored
    assert result.episodes_ended_while_suspended == 1
    assert result.resumed


def test_router_killed_and_restarted_mid_run_loses_and_doubles_nothing() -> None:
    result = reliability.router_restart(episodes=2, kill_after_scores=150, outage_s=0.5)
    assert result.transitions > 150
    assert result.lost == 0
    assert result.duplicated == 0
    assert result.scored == result.transitions


def test_fuzzed_payloads_are_all_counted_and_valid_traffic_is_all_scored() -> None:
    result = reliability.fuzz(2000, min_valid=200)
    assert result.crashes == 0
    assert result.expected_rejections > 2000  # the perceived stream has two subscribers
    assert result.counted_rejections == result.expected_rejections
    assert result.valid_transitions >= 200
    assert result.valid_lost == 0
    assert result.valid_duplicated == 0


def test_one_wildcard_monitor_scores_every_transition_of_concurrent_runs() -> None:
    result = reliability.load(runs=4, per_run=500)
    assert result.published == 2000
    assert result.scored == result.published


def test_a_node_started_before_its_router_waits_for_it() -> None:
    port = free_port()
    opened: list[float] = []

    def join() -> None:
        t0 = time.monotonic()
        with Bus(BusSettings(connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_s=20)):
            opened.append(time.monotonic() - t0)

    thread = threading.Thread(target=join, daemon=True)
    thread.start()
    time.sleep(1.5)
    with Bus(BusSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"], connect=[])):
        thread.join(timeout=20)
    assert len(opened) == 1
    assert 1.4 <= opened[0] < 20


def test_a_node_gives_up_on_a_router_that_never_comes_in_bounded_time() -> None:
    t0 = time.monotonic()
    with pytest.raises(BusError, match="within 1 s"):
        Bus(BusSettings(connect=[f"tcp/127.0.0.1:{free_port()}"], connect_timeout_s=1))
    assert time.monotonic() - t0 < 5


def test_what_an_outage_loses_beyond_the_cache_is_reported_not_silent() -> None:
    """A publisher caching 2 samples, 10 puts while the router is down: the subscriber gets
    the cached last ones back and is told how many it missed."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = BusSettings(mode="router", listen=[endpoint], connect=[])
    key = "rlguard/outage/perceived/stream"
    hub = Bus(router)
    with Bus(BusSettings(connect=[endpoint], stream_cache_samples=2)) as pub, \
            Bus(BusSettings(connect=[endpoint])) as sub:
        sub.subscribe(key, "stream")
        pub.prepare(key)
        time.sleep(0.5)
        pub.publish_raw(key, b"0")
        assert sub.inbox.get(timeout=5).payload == b"0"
        hub.close()
        for i in range(1, 11):
            pub.publish_raw(key, str(i).encode())
        hub = Bus(router)
        received: list[bytes] = []
        missed = 0
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and len(received) + missed < 10:
            while not sub.losses.empty():
                missed += sub.losses.get().count
            with contextlib.suppress(queue.Empty):
                received.append(sub.inbox.get(timeout=0.05).payload)
        hub.close()
    assert received == [b"9", b"10"]
    assert missed == 8
