"""The monitor node: scores every perceived transition against a fitted partition.

One score message per transition (nothing skipped), and an alarm message when the detector
fires. It watches one run or, with run id `*`, every run on the bus; each run has its own
detector state, reset at its episode starts, and the state of at most `max_runs` runs is kept
(the least recently active run is forgotten first, so many short runs cannot exhaust memory).

A `TransitionBlock` (many rows of a run's lanes: a vectorised env) is scored in one call and
answered with one `ScoreBlock`, plus an `Alarm` per row that fired; each lane of a run has its
own detector state, updated row by row in order, so a row's verdict is the one it would get
as a single `Transition` (lane 0 is the run's per-step stream). An `EpisodeStart` with a
`lane` resets that lane's state only.

With `share_runs`, several wildcard monitors split the runs: each declares a member token
(`rlguard/*/member/monitor/<id>`), watches the others', and scores a run only when it has the
highest rendezvous hash with the run id among the members alive. When a member dies its token
goes (within the session lease) and its runs fall to the others, whose evidence for them starts
afresh; while members join or leave, a run's samples may briefly reach two or none.
"""

from __future__ import annotations

import hashlib
import logging
import time
import uuid
from collections import Counter, OrderedDict

import numpy as np
from threadpoolctl import threadpool_limits

from monitor.detector import Detector, DetectorStream
from monitor.partition import Partition
from protocol import (
    Alarm,
    Control,
    EpisodeStart,
    Keys,
    ProtocolError,
    Score,
    ScoreBlock,
    Transition,
    TransitionBlock,
    digest,
    run_id_of,
)
from services.bus import Bus, Delivery
from services.metrics import MonitorMetrics
from services.nodes.base import Node, decode_stream
from services.settings import MonitorNodeSettings

log = logging.getLogger(__name__)


def _rendezvous(member_id: str, run_id: str) -> int:
    return int.from_bytes(hashlib.blake2b(f"{member_id}/{run_id}".encode(),
                                          digest_size=8).digest(), "big")


class MonitorNode(Node):
    """Algorithm 2 on the bus, with the partition's deployed (or the named) detector."""

    name = "monitor"

    def __init__(self, settings: MonitorNodeSettings, bus: Bus, partition: Partition) -> None:
        super().__init__(bus, settings.run_id, settings.idle_timeout_s)
        self.settings = settings
        self.partition = partition
        self.layout = partition.layout
        self.detector = Detector(partition, settings.detector)  # fails now if not calibrated
        self.detector.warm_up()  # compiled kernels loaded before the node announces itself
        # One BLAS thread: a (64 x 1024) product gains nothing from more, and idle BLAS threads
        # spin against the node's own on a shared machine.
        threadpool_limits(limits=1, user_api="blas")
        #: Detector state per (run, lane); lane 0 is a run's per-step stream.
        self.streams: OrderedDict[tuple[str, int], DetectorStream] = OrderedDict()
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
        if settings.run_id != "*":  # a wildcard monitor's keys are known run by run
            bus.prepare(keys.score, keys.alarm, keys.error(self.name))
        bus.subscribe(keys.perceived_stream, "stream")
        bus.subscribe(keys.control("monitor"), "control")
        #: Sharing monitors alive (this one included), and which runs are this one's.
        self.member_id = uuid.uuid4().hex[:12]
        self.members = {self.member_id}
        self._owned: dict[str, bool] = {}
        self.not_owned = 0
        if settings.share_runs:
            bus.watch_liveliness(Keys.any_run().member(self.name, "*"), "members")
        self.monitor_metrics: MonitorMetrics | None = None
        if settings.metrics_port is not None:
            self.monitor_metrics = MonitorMetrics(lambda: len(self.run_keys))
            self.serve_metrics(self.monitor_metrics, settings.metrics_port,
                               settings.metrics_address)

    def start(self) -> None:
        if self.settings.share_runs:
            self.bus.declare_token(Keys.any_run().member(self.name, self.member_id))
        # The token names the partition: victims trust only verdicts of the one they expect.
        self.bus.announce(self.settings.run_id, self.name, self.partition.partition_id)
        log.info("monitor: partition %s (%s, k=%d), detector %s (threshold %.6g)",
                 self.partition.partition_id, self.layout.describe(), self.partition.k,
                 self.detector.name, self.detector.threshold)

    def describe(self) -> str:
        where = ", ".join(self.settings.bus.connect or self.settings.bus.listen)
        served = self.metrics_url()
        return (f"monitor node: partition {self.partition.partition_id} "
                f"({self.settings.partition}; env {self.layout.describe()}, "
                f"k={self.partition.k}), detector {self.detector.name} threshold "
                f"{self.detector.threshold:.6g}, run {self.settings.run_id}, bus {where}"
                + (f", metrics {served}" if served else ""))

    def _stream_for(self, run_id: str, lane: int = 0) -> DetectorStream:
        stream = self.streams.get((run_id, lane))
        if stream is None:
            stream = self.streams[(run_id, lane)] = self.detector.stream()
            if len(self.streams) > self.settings.max_runs:
                self.streams.popitem(last=False)
                self.forgotten_runs += 1
        else:
            self.streams.move_to_end((run_id, lane))
        return stream

    def stop(self) -> None:
        for run_id in sorted(self.scored):
            log.info("monitor: run %s: %d transitions scored, %d alarms", run_id,
                     self.scored[run_id], self.alarms[run_id])

    def handle(self, delivery: Delivery) -> None:
        if delivery.channel == "control":
            control = self.control_of(delivery)
            if control is not None:
                self._on_control(delivery.key, control)
            return
        if delivery.channel == "members":
            self._on_member(delivery.key.rsplit("/", 1)[-1], gone=delivery.gone)
            return
        run_id = run_id_of(delivery.key)
        if self.settings.share_runs and not self._owns(run_id):
            self.not_owned += 1
            return
        message = decode_stream(delivery.payload, self.layout.state_dim, blocks=True)
        if message.run_id != run_id:
            msg = f"{message.kind} of run {message.run_id!r} published on run {run_id!r}'s key"
            raise ProtocolError(msg)
        if isinstance(message, EpisodeStart):
            # Evidence is per episode, of the lane that starts one (lane 0: per-step stream).
            self._stream_for(run_id, message.lane or 0).reset(message.episode)
            self._check_policy(run_id, message.policy)
            return
        began = time.perf_counter()
        if isinstance(message, TransitionBlock):
            self._score_block(run_id, message, digest(delivery.payload))
        else:
            self._score(run_id, message, digest(delivery.payload))
        if self.monitor_metrics is not None:
            self.monitor_metrics.latency.observe(time.perf_counter() - began)

    def _on_member(self, member_id: str, *, gone: bool) -> None:
        """A sharing monitor came or went: runs are re-dealt; state of runs that left goes."""
        if gone and member_id != self.member_id:
            self.members.discard(member_id)
        elif not gone:
            self.members.add(member_id)
        self._owned.clear()
        for key in [k for k in self.streams if not self._owns(k[0])]:
            del self.streams[key]
        log.info("monitor %s: %d sharing monitor(s) alive", self.member_id, len(self.members))

    def _owns(self, run_id: str) -> bool:
        """Rendezvous hashing: the run is scored by the member with the highest hash with it."""
        owned = self._owned.get(run_id)
        if owned is None:
            owner = max(self.members, key=lambda m: (_rendezvous(m, run_id), m))
            owned = self._owned[run_id] = owner == self.member_id
            if len(self._owned) > self.settings.max_runs:
                self._owned.clear()
        return owned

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

    def _score(self, run_id: str, transition: Transition, judged: str) -> None:
        row = self.layout.row(transition.s, transition.a, transition.s_next, transition.r)
        stream = self._stream_for(run_id)
        stream.enter(transition.episode)
        v = stream.score_one(row)
        keys = self._keys(run_id)
        # Every value is the detector's (finite, checked) or the validated transition's.
        common = {"run_id": run_id, "episode": transition.episode, "step": transition.step,
                  "global_step": transition.global_step, "distance": v.distance,
                  "threshold": v.threshold, "rule": self.detector.name,
                  "partition_id": self.partition.partition_id, "statistic": v.statistic,
                  "session": transition.session, "digest": judged}
        self.publish_fields(keys.score, Score, **common, nearest_cluster=v.nearest,
                            alarm=v.alarm, paper_threshold=v.radius, paper_alarm=v.paper_alarm,
                            score=v.score, p_value=v.p_value,
                            warning=self._pending_warning(run_id))
        self.scored[run_id] += 1
        if v.alarm:
            self.alarms[run_id] += 1
            self.publish_fields(keys.alarm, Alarm, **common)
        if self.monitor_metrics is not None:
            self.monitor_metrics.scored_rows(run_id, [v.statistic], [v.p_value], int(v.alarm))

    def _score_block(self, run_id: str, block: TransitionBlock, judged: str) -> None:
        """Every row in one call; the rule row by row, in order, per lane."""
        cols = block.columns()
        if block.state_dim != self.layout.state_dim:
            msg = (f"transition block states have {block.state_dim} components, "
                   f"expected {self.layout.state_dim}")
            raise ProtocolError(msg)
        if self.layout.kind == "transition" and block.action_dim != self.layout.action_dim:
            msg = (f"transition block actions have {block.action_dim} components, "
                   f"expected {self.layout.action_dim}")
            raise ProtocolError(msg)
        # Columns are validated finite; an overflowing row fails the block (DetectorInputError).
        X = self.layout.vectorize(cols["s"], cols["a"], cols["s_next"], cols["r"])
        steps = self.detector.step_scores(X)
        values = self.detector.rule_inputs(steps).tolist()
        threshold = self.detector.threshold
        statistic = np.empty(block.rows)
        for i, (lane, episode, value) in enumerate(zip(cols["lane"].tolist(),
                                                       cols["episode"].tolist(), values,
                                                       strict=True)):
            stream = self._stream_for(run_id, lane)
            stream.enter(episode)
            statistic[i] = stream.update(value)
        alarm = statistic > threshold
        keys = self._keys(run_id)
        pid = self.partition.partition_id
        # Every column is the detector's (finite, p-values in [0, 1]) or the validated block's.
        self.publish_fields(
            keys.score, ScoreBlock,
            run_id=run_id, rows=block.rows, rule=self.detector.name, partition_id=pid,
            threshold=threshold, lane=block.lane, episode=block.episode, step=block.step,
            global_step=block.global_step, nearest_cluster=steps.nearest.tobytes(),
            distance=steps.distance.tobytes(), paper_threshold=steps.radius.tobytes(),
            statistic=statistic.tobytes(), score=steps.score.tobytes(),
            p_value=steps.p_value.tobytes(), alarm=alarm.astype(np.uint8).tobytes(),
            paper_alarm=(steps.distance > steps.radius).astype(np.uint8).tobytes(),
            warning=self._pending_warning(run_id), session=block.session, digest=judged,
        )
        self.scored[run_id] += block.rows
        if self.monitor_metrics is not None:
            self.monitor_metrics.scored_rows(run_id, statistic.tolist(), steps.p_value.tolist(),
                                             int(alarm.sum()))
        for i in np.flatnonzero(alarm).tolist():
            self.alarms[run_id] += 1
            self.publish(keys.alarm, Alarm(
                run_id=run_id, episode=int(cols["episode"][i]), step=int(cols["step"][i]),
                global_step=int(cols["global_step"][i]), distance=float(steps.distance[i]),
                threshold=threshold, statistic=float(statistic[i]), rule=self.detector.name,
                partition_id=pid, lane=int(cols["lane"][i]), session=block.session,
                digest=judged))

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
                old_run, old = self.run_keys.popitem(last=False)
                self.bus.release(old.score, old.alarm)  # publishers and caches are per run
                if self.monitor_metrics is not None:
                    self.monitor_metrics.forget(old_run)
        else:
            self.run_keys.move_to_end(run_id)
        return keys
