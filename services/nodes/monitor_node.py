"""The monitor node: scores every perceived transition against a fitted partition.

One score message per transition (nothing skipped), and an alarm message when the rule fires.
It watches one run or, with run id `*`, every run on the bus.
"""

from __future__ import annotations

import logging
from collections import Counter

from monitor.detector import Detector
from monitor.partition import Partition
from monitor.rules import PaperRadiusRule, rule_from_partition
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
from protocol.codec import decode, decode_as
from services.bus import Bus, Delivery
from services.nodes.base import Node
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
        self.detector = Detector(partition, rule_from_partition(partition, settings.rule))
        self.paper_rule = PaperRadiusRule(partition.radii)
        self.scored: Counter[str] = Counter()
        self.alarms: Counter[str] = Counter()
        keys = Keys(settings.run_id)
        bus.subscribe(keys.perceived_stream, "stream")
        bus.subscribe(keys.control("monitor"), "control")

    def start(self) -> None:
        if self.settings.run_id != "*":
            self.bus.announce(self.settings.run_id, self.name)
        log.info("monitor: partition %s (%s, k=%d), rule %s", self.partition.partition_id,
                 self.layout.describe(), self.partition.k, self.detector.rule.name)

    def stop(self) -> None:
        for run_id in sorted(self.scored):
            log.info("monitor: run %s: %d transitions scored, %d alarms", run_id,
                     self.scored[run_id], self.alarms[run_id])

    def handle(self, delivery: Delivery) -> None:
        if delivery.channel == "control":
            if decode_as(delivery.payload, Control).command == "stop":
                self.finished = True
            return
        message = decode(delivery.payload, state_dim=self.layout.state_dim)
        if isinstance(message, EpisodeStart):
            return  # no transition yet: the first one of the episode is scored
        if not isinstance(message, Transition):
            msg = f"a {message.kind} message on the perceived stream"
            raise ProtocolError(msg)
        self._score(run_id_of(delivery.key), message)

    def _score(self, run_id: str, transition: Transition) -> None:
        row = self.layout.vectorize(transition.s, transition.a, transition.s_next, transition.r)
        verdict = self.detector.score_one(row)
        paper_threshold, paper_alarm = self.paper_rule.apply(
            verdict.distance, verdict.nearest  # type: ignore[arg-type]
        )
        keys = Keys(run_id)
        self.publish(
            keys.score,
            Score(
                run_id=run_id,
                episode=transition.episode,
                step=transition.step,
                global_step=transition.global_step,
                distance=verdict.distance,
                nearest_cluster=verdict.nearest,
                threshold=verdict.threshold,
                alarm=verdict.alarm,
                rule=self.detector.rule.name,
                paper_threshold=float(paper_threshold),
                paper_alarm=bool(paper_alarm),
                partition_id=self.partition.partition_id,
            ),
        )
        self.scored[run_id] += 1
        if verdict.alarm:
            self.alarms[run_id] += 1
            self.publish(
                keys.alarm,
                Alarm(
                    run_id=run_id,
                    episode=transition.episode,
                    step=transition.step,
                    global_step=transition.global_step,
                    distance=verdict.distance,
                    threshold=verdict.threshold,
                    rule=self.detector.rule.name,
                    partition_id=self.partition.partition_id,
                ),
            )
