"""The monitor node: scores every perceived transition against a fitted partition.

One score message per transition (nothing skipped), and an alarm message when the detector
fires. It watches one run or, with run id `*`, every run on the bus; each run has its own
detector state, reset at its episode starts, and the state of at most `max_runs` runs is kept
(the least recently active run is forgotten first, so many short runs cannot exhaust memory).
"""

from __future__ import annotations

import logging
from collections import Counter, OrderedDict

from monitor.detector import Detector, DetectorStream
from monitor.partition import Partition
from protocol import (
    Alarm,
    Control,
    EpisodeStart,
    Keys,
    ProtocolError,
    Score,
    Transition,
    run_id_of,
)
from protocol.codec import decode_as
from services.bus import Bus, Delivery
from services.nodes.base import Node, decode_stream
from services.settings import MonitorNodeSettings

log = logging.getLogger(__name__)


class MonitorNode(Node):
    """Algorithm 2 on the bus, with the partition's deployed (or the named) detector."""

    name = "monitor"

    def __init__(self, settings: MonitorNodeSettings, bus: Bus, partition: Partition) -> None:
        super().__init__(bus, settings.run_id, settings.idle_timeout_s)
        self.settings = settings
        self.partition = partition
        self.layout = partition.layout
        self.detector = Detector(partition, settings.detector)  # fails now if not calibrated
        self.streams: OrderedDict[str, DetectorStream] = OrderedDict()
        self.run_keys: OrderedDict[str, Keys] = OrderedDict()
        self.scored: Counter[str] = Counter()
        self.alarms: Counter[str] = Counter()
        self.forgotten_runs = 0
        # A partition fitted on given policies warns, once per run, when another one is served.
        self.policies = frozenset(partition.meta.get("policies", ()))
        self.policy_specific = bool(partition.meta.get("policy_specific", True)) and bool(
            self.policies)
        self.policy_warnings: OrderedDict[str, str | None] = OrderedDict()  # None: sent
        keys = Keys(settings.run_id)
        bus.subscribe(keys.perceived_stream, "stream")
        bus.subscribe(keys.control("monitor"), "control")

    def start(self) -> None:
        self.bus.announce(self.settings.run_id, self.name)
        log.info("monitor: partition %s (%s, k=%d), detector %s (threshold %.6g)",
                 self.partition.partition_id, self.layout.describe(), self.partition.k,
                 self.detector.name, self.detector.threshold)

    def _stream_for(self, run_id: str) -> DetectorStream:
        stream = self.streams.get(run_id)
        if stream is None:
            stream = self.streams[run_id] = self.detector.stream()
            if len(self.streams) > self.settings.max_runs:
                self.streams.popitem(last=False)
                self.forgotten_runs += 1
        else:
            self.streams.move_to_end(run_id)
        return stream

    def stop(self) -> None:
        for run_id in sorted(self.scored):
            log.info("monitor: run %s: %d transitions scored, %d alarms", run_id,
                     self.scored[run_id], self.alarms[run_id])

    def handle(self, delivery: Delivery) -> None:
        if delivery.channel == "control":
            if decode_as(delivery.payload, Control).command == "stop":
                self.finished = True
            return
        message = decode_stream(delivery.payload, self.layout.state_dim)
        run_id = run_id_of(delivery.key)
        if message.run_id != run_id:
            msg = f"{message.kind} of run {message.run_id!r} published on run {run_id!r}'s key"
            raise ProtocolError(msg)
        if isinstance(message, EpisodeStart):
            self._stream_for(run_id).reset(message.episode)  # evidence is per episode
            self._check_policy(run_id, message.policy)
            return
        self._score(run_id, message)

    def _score(self, run_id: str, transition: Transition) -> None:
        row = self.layout.vectorize(transition.s, transition.a, transition.s_next, transition.r)
        stream = self._stream_for(run_id)
        stream.enter(transition.episode)
        verdict = stream.score_one(row)
        keys = self._keys(run_id)
        score = Score(
            run_id=run_id,
            episode=transition.episode,
            step=transition.step,
            global_step=transition.global_step,
            distance=verdict.distance,
            nearest_cluster=verdict.nearest,
            threshold=verdict.threshold,
            alarm=verdict.alarm,
            rule=self.detector.name,
            paper_threshold=verdict.radius,
            paper_alarm=verdict.paper_alarm,
            partition_id=self.partition.partition_id,
            statistic=verdict.statistic,
            score=verdict.score,
            p_value=verdict.p_value,
            warning=self._pending_warning(run_id),
        )
        self.publish(keys.score, score)
        self.scored[run_id] += 1
        if verdict.alarm:
            self.alarms[run_id] += 1
            fields = {name: getattr(score, name) for name in Alarm.model_fields
                      if name not in ("kind", "timestamp")}
            self.publish(keys.alarm, Alarm(**fields))

    def _check_policy(self, run_id: str, policy: str | None) -> None:
        if (not self.policy_specific or policy is None or policy in self.policies
                or run_id in self.policy_warnings):
            return
        warning = (f"partition {self.partition.partition_id} was fitted on other policies "
                   f"than {policy[:80]}: expect false halts; use a policy-independent "
                   "partition (<domain>-any.npz) or refit on this policy")
        log.warning("monitor: run %s: %s", run_id, warning)
        self.policy_warnings[run_id] = warning
        if len(self.policy_warnings) > self.settings.max_runs:
            self.policy_warnings.popitem(last=False)

    def _pending_warning(self, run_id: str) -> str | None:
        """The run's policy warning, on its first score after the mismatch only."""
        warning = self.policy_warnings.get(run_id)
        if warning is not None:
            self.policy_warnings[run_id] = None
        return warning

    def _keys(self, run_id: str) -> Keys:
        """The run's keys, built once per run (not once per transition)."""
        keys = self.run_keys.get(run_id)
        if keys is None:
            keys = self.run_keys[run_id] = Keys(run_id)
            if len(self.run_keys) > self.settings.max_runs:
                self.run_keys.popitem(last=False)
        else:
            self.run_keys.move_to_end(run_id)
        return keys
