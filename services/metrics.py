"""Prometheus metrics of a node, served on `/metrics` (`--metrics-port`).

Each node has its own registry (several nodes in one process, as in the demo and the tests,
do not share counters), updated on the node's thread and read by prometheus-client's HTTP
thread. Per-run series are removed when the monitor forgets the run (`max_runs`), so a
monitor of every run cannot grow its series without bound.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from wsgiref.simple_server import WSGIServer

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

log = logging.getLogger(__name__)

#: The evidence statistics are -log p (mean or sum): clean rows sit near 1, attacks far above.
_STATISTIC_BUCKETS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0)
_P_VALUE_BUCKETS = (1e-6, 1e-4, 1e-3, 0.01, 0.05, 0.1, 0.25, 0.5, 0.75, 1.0)
#: Scoring one transition takes tens to hundreds of microseconds; a block, up to milliseconds.
_LATENCY_BUCKETS = (2.5e-5, 5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 5e-2, 0.25, 1.0)


class NodeMetrics:
    """What every node exports: inputs rejected (by reason) and samples the bus lost."""

    def __init__(self, node: str) -> None:
        self.node = node
        self.registry = CollectorRegistry()
        self.rejected = Counter(
            "rlguard_rejected_inputs", "Inputs rejected (counted, reported, skipped), by reason",
            ["node", "channel", "reason"], registry=self.registry)
        self.lost = Counter("rlguard_lost_samples", "Samples the bus missed and could not recover",
                            ["node"], registry=self.registry)
        self._server: WSGIServer | None = None

    def rejected_input(self, channel: str, exc: Exception) -> None:
        self.rejected.labels(self.node, channel, type(exc).__name__).inc()

    def lost_samples(self, count: int) -> None:
        self.lost.labels(self.node).inc(count)

    def serve(self, port: int, address: str) -> int:
        """Serve /metrics on address:port (0: any free port); the port bound."""
        self._server, _ = start_http_server(port, address, registry=self.registry)
        bound = int(self._server.server_port)
        log.info("%s: metrics on http://%s:%d/metrics", self.node, address, bound)
        return bound

    def close(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None


class MonitorMetrics(NodeMetrics):
    """The monitor's counters, per run: transitions scored, alarms, statistics, p-values."""

    def __init__(self, runs_held: Callable[[], int]) -> None:
        super().__init__("monitor")
        r = self.registry
        self.scored = Counter("rlguard_transitions_scored", "Transitions scored", ["run_id"],
                              registry=r)
        self.alarms = Counter("rlguard_alarms", "Alarms raised", ["run_id"], registry=r)
        self.statistic = Histogram("rlguard_statistic", "The detector's statistic per transition",
                                   ["run_id"], buckets=_STATISTIC_BUCKETS, registry=r)
        self.p_value = Histogram("rlguard_p_value", "The step score's p-value per transition",
                                 ["run_id"], buckets=_P_VALUE_BUCKETS, registry=r)
        self.latency = Histogram("rlguard_scoring_latency_seconds",
                                 "From a transition (or block) taken off the inbox to its score"
                                 " published", buckets=_LATENCY_BUCKETS, registry=r)
        self.runs = Gauge("rlguard_runs_held", "Runs whose detector state the monitor keeps",
                          registry=r)
        self.runs.set_function(runs_held)  # read at scrape time; len() is atomic

    def scored_rows(self, run_id: str, statistics: list[float], p_values: list[float],
                    alarms: int) -> None:
        self.scored.labels(run_id).inc(len(statistics))
        if alarms:
            self.alarms.labels(run_id).inc(alarms)
        statistic, p_value = self.statistic.labels(run_id), self.p_value.labels(run_id)
        for value in statistics:
            statistic.observe(value)
        for value in p_values:
            p_value.observe(value)

    def forget(self, run_id: str) -> None:
        """The run's series go with its state."""
        for metric in (self.scored, self.alarms, self.statistic, self.p_value):
            with contextlib.suppress(KeyError):  # never scored (only an episode start seen)
                metric.remove(run_id)


class VictimMetrics(NodeMetrics):
    """The victim's fail-safe: agent suspensions and halted episodes, by cause."""

    def __init__(self) -> None:
        super().__init__("victim")
        r = self.registry
        self.suspensions = Counter(
            "rlguard_victim_suspensions",
            "Agent suspended until resumed: no monitor of the trusted partition alive"
            " (monitor_lost), or an operator's halt (operator)", ["cause"], registry=r)
        self.halts = Counter("rlguard_victim_halts",
                             "Episodes halted: alarm, operator, monitor_timeout", ["cause"],
                             registry=r)
        self.guarded = Gauge("rlguard_victim_guarded",
                             "1 while a monitor of the trusted partition is alive", registry=r)
