"""Prometheus /metrics of a live monitor (started by `rlguard node monitor --metrics-port`) and
victim, scraped over loopback while a run goes on: the counters move."""

from __future__ import annotations

import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from prometheus_client.parser import text_string_to_metric_families

from rlguard.monitor.partition import Partition
from rlguard.protocol import Keys
from rlguard.services.demo import free_port
from rlguard.services.settings import EnvNodeSettings, ProxyNodeSettings, VictimNodeSettings

from .conftest import Hub

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[2]


def _scrape(port: int) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    """Every sample of /metrics: (name, sorted labels) -> value."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as response:
        text = response.read().decode()
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(text) for s in family.samples}


def _value(samples: dict, name: str, **labels: str) -> float:
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


def _wait_scrape(port: int, proc: subprocess.Popen[str], timeout_s: float = 60) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        try:
            return _scrape(port)
        except (urllib.error.URLError, ConnectionError):
            time.sleep(0.2)
    raise AssertionError(f"no /metrics on port {port} within {timeout_s} s")


def test_scraped_counters_move_during_a_run(hub: Hub, cartpole_partition: Path) -> None:
    run_id = "metrics"
    monitor_port, victim_port = free_port(), free_port()
    monitor = subprocess.Popen(
        [sys.executable, "-m", "rlguard", "node", "monitor", "--partition",
         str(cartpole_partition), "--run-id", "*", "--connect", hub.endpoint,
         "--metrics-port", str(monitor_port), "--idle-timeout", "60"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        before = _wait_scrape(monitor_port, monitor)
        assert _value(before, "rlguard_transitions_scored_total", run_id=run_id) == 0
        assert _value(before, "rlguard_runs_held") == 0
        # Garbage on the stream: rejected, by reason, and the monitor goes on.
        hub.bus.publish_raw(Keys(run_id).perceived_stream, b"\x00not msgpack")
        bus = hub.client()
        hub.start("victim", VictimNodeSettings(run_id=run_id, bus=bus, idle_timeout_s=30,
                                               metrics_port=victim_port))
        hub.start("proxy", ProxyNodeSettings(run_id=run_id, attack="uniform", bus=bus,
                                             attack_from_episode=1, idle_timeout_s=30))
        hub.start("env", EnvNodeSettings(run_id=run_id, episodes=3, seed=3, bus=bus,
                                         await_nodes=["proxy", "victim", "monitor"],
                                         idle_timeout_s=30))
        # Scraped while the run goes on: the scored counter grows between two scrapes.
        seen: list[float] = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(set(seen)) < 3:
            seen.append(_value(_scrape(monitor_port), "rlguard_transitions_scored_total",
                               run_id=run_id))
            time.sleep(0.05)
        assert len(set(seen)) >= 3 and seen == sorted(seen), seen
        # The victim (which the env's stop ends with the run) halts the attacked episodes.
        victim: dict = {}
        while time.monotonic() < deadline and _value(
                victim, "rlguard_victim_halts_total", cause="alarm") < 2:
            victim = _scrape(victim_port)
            time.sleep(0.05)
        for thread in hub.threads:
            thread.join(timeout=60)
        after = _scrape(monitor_port)  # a monitor of every run outlives the run
    finally:
        monitor.terminate()
        out, err = monitor.communicate(timeout=30)
    scored = _value(after, "rlguard_transitions_scored_total", run_id=run_id)
    assert scored > seen[0]
    # Every transition scored has its statistic and p-value observed, and a latency.
    assert _value(after, "rlguard_statistic_count", run_id=run_id) == scored
    assert _value(after, "rlguard_p_value_count", run_id=run_id) == scored
    assert _value(after, "rlguard_scoring_latency_seconds_count") == scored
    # The attacked episodes (1 and 2) raise alarms, and the victim halts them.
    assert _value(after, "rlguard_alarms_total", run_id=run_id) >= 2
    assert _value(victim, "rlguard_victim_halts_total", cause="alarm") >= 2
    assert _value(victim, "rlguard_victim_guarded") == 1
    assert _value(after, "rlguard_runs_held") == 1
    assert _value(after, "rlguard_rejected_inputs_total", node="monitor", channel="stream",
                  reason="ProtocolError") == 1
    # SIGTERM stops it cleanly, after it said at start-up what it serves.
    assert monitor.returncode == 0, err[-2000:]
    first, *_, last = out.strip().splitlines()
    served = Partition.load(cartpole_partition)
    threshold = served.threshold_of(served.deployed)
    assert first.startswith(f"monitor node: partition {served.partition_id} (")
    assert f"{served.deployed} threshold {threshold:.6g}, run *, bus {hub.endpoint}" in first
    assert f"metrics http://127.0.0.1:{monitor_port}/metrics" in first
    assert last.startswith("monitor node done: received")
