"""The monitor node: scores every perceived transition against a fitted partition.

One score message per transition (nothing skipped), and an alarm message when the rule fires.
It watches one run or, with run id `*`, every run on the bus.
"""

from __future__ import annotations

import logging
from collections import Counter

import numpy as np

from monitor.detector import Detector
from monitor.partition import Partition
from monitor.rules import AlarmRule, PaperRadiusRule, rule_from_partition
from monitor.sequential import SEQUENTIAL_NAMES, SequentialDetector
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
    """Algorithm 2 on the bus: d(tau, nearest centroid) against the rule's threshold."""

    name = "monitor"

    def __init__(self, settings: MonitorNodeSettings, bus: Bus, partition: Partition) -> None:
        super().__init__(bus, settings.run_id, settings.idle_timeout_s)
        self.settings = settings
        self.partition = partition
        self.layout = partition.layout
        # The paper rule's detector gives distance and nearest cluster for every rule.
        self.detector = Detector(partition, PaperRadiusRule(partition.radii))
        self.rule_name = settings.rule
        self.rule: AlarmRule | None = None
        if settings.rule in SEQUENTIAL_NAMES:
            partition.sequential_detector(settings.rule)  # fails now if not calibrated
        else:
            self.rule = rule_from_partition(partition, settings.rule)
        self.sequential: dict[str, tuple[int, SequentialDetector]] = {}
        self.run_keys: dict[str, Keys] = {}
        self.scored: Counter[str] = Counter()
        self.alarms: Counter[str] = Counter()
        keys = Keys(settings.run_id)
        if settings.run_id != "*":  # a wildcard monitor's keys are known run by run
            bus.prepare(keys.score, keys.alarm, keys.error(self.name))
        bus.subscribe(keys.perceived_stream, "stream")
        bus.subscribe(keys.control("monitor"), "control")

    def start(self) -> None:
        # The token names the partition: victims trust only verdicts of the one they expect.
        self.bus.announce(self.settings.run_id, self.name, self.partition.partition_id)
        log.info("monitor: partition %s (%s, k=%d), rule %s", self.partition.partition_id,
                 self.layout.describe(), self.partition.k, self.rule_name)

    def _sequential_for(self, run_id: str, episode: int) -> SequentialDetector:
        """The run's detector for this episode: a fresh one when the episode changes."""
        current = self.sequential.get(run_id)
        if current is None or current[0] != episode:
            current = (episode, self.partition.sequential_detector(self.rule_name))
            self.sequential[run_id] = current
        return current[1]

    def stop(self) -> None:
        for run_id in sorted(self.scored):
            log.info("monitor: run %s: %d transitions scored, %d alarms", run_id,
                     self.scored[run_id], self.alarms[run_id])

    def handle(self, delivery: Delivery) -> None:
        if delivery.channel == "control":
            self._on_control(delivery.key, decode_as(delivery.payload, Control))
            return
        message = decode_stream(delivery.payload, self.layout.state_dim)
        if isinstance(message, EpisodeStart):
            self.sequential.pop(run_id_of(delivery.key), None)  # a new episode starts afresh
            return
        run_id = run_id_of(delivery.key)
        if message.run_id != run_id:
            msg = f"transition of run {message.run_id!r} published on run {run_id!r}'s key"
            raise ProtocolError(msg)
        self._score(run_id, message)

    def _on_control(self, key: str, control: Control) -> None:
        """`stop` ends the monitor only if addressed to all it watches.

        A wildcard monitor serves every run: a stop on one run's control key must not end it
        for the others, so it needs the wildcard key itself (`rlguard/*/control/monitor`).
        """
        if control.command != "stop":
            return
        if key != Keys(self.settings.run_id).control("monitor"):
            msg = f"stop on {key} ignored: this monitor watches run {self.settings.run_id!r}"
            raise ProtocolError(msg)
        self.finished = True

    def _score(self, run_id: str, transition: Transition) -> None:
        row = self.layout.vectorize(transition.s, transition.a, transition.s_next, transition.r)
        paper = self.detector.score_one(row)
        statistic = None
        if self.rule is None:
            sequential = self._sequential_for(run_id, transition.episode)
            alarm = sequential.update(paper.distance)
            threshold, statistic = sequential.threshold, sequential.statistic
        else:
            thresholds, alarms = self.rule.apply(
                np.array([paper.distance]), np.array([paper.nearest])
            )
            threshold, alarm = float(thresholds[0]), bool(alarms[0])
        keys = self._keys(run_id)
        score = Score(
            run_id=run_id,
            episode=transition.episode,
            step=transition.step,
            global_step=transition.global_step,
            distance=paper.distance,
            nearest_cluster=paper.nearest,
            threshold=threshold,
            alarm=alarm,
            rule=self.rule_name,
            paper_threshold=paper.threshold,
            paper_alarm=paper.alarm,
            partition_id=self.partition.partition_id,
            statistic=statistic,
        )
        self.publish(keys.score, score)
        self.scored[run_id] += 1
        if alarm:
            self.alarms[run_id] += 1
            fields = {name: getattr(score, name) for name in Alarm.model_fields
                      if name not in ("kind", "timestamp")}
            self.publish(keys.alarm, Alarm(**fields))

    def _keys(self, run_id: str) -> Keys:
        """The run's keys, built once per run (not once per transition)."""
        keys = self.run_keys.get(run_id)
        if keys is None:
            keys = self.run_keys[run_id] = Keys(run_id)
        return keys
