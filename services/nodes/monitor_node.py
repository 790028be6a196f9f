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

With `share_runs`, the wildcard monitors of one pool split the runs (`services.nodes.pool`):
each declares its own member token, a run is scored by the member `protocol.pool.owner_of`
names among those alive, and when a member dies or joins, its runs are handed over with their
evidence from the first step nobody scored: no verdict lost or doubled (docs/scale-out.md).
"""

from __future__ import annotations

import logging
import time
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
    RunState,
    Score,
    ScoreBlock,
    Transition,
    TransitionBlock,
    digest,
    run_id_of,
)
from protocol.messages import LaneState
from services.bus import Bus, Delivery
from services.metrics import MonitorMetrics
from services.nodes.base import Node, decode_stream
from services.nodes.pool import MonitorPool, position_of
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
        #: Per run, the lanes with a detector stream, and (session, global step) of the last
        #: transition this monitor's streams include (scored, published or not).
        self.run_lanes: dict[str, set[int]] = {}
        self.positions: OrderedDict[str, tuple[str | None, int]] = OrderedDict()
        #: Per run, the last transition anyone scored (this monitor, or a pool member seen):
        #: a transition of the same session at or before it is stale, and not scored again.
        self.scored_through: OrderedDict[str, tuple[str | None, int]] = OrderedDict()
        self.stale = 0
        #: The pool this monitor shares runs in (`share_runs`), None if it scores every run.
        self.pool = MonitorPool(self, settings, bus) if settings.share_runs else None
        self.monitor_metrics: MonitorMetrics | None = None
        if settings.metrics_port is not None:
            self.monitor_metrics = MonitorMetrics(lambda: len(self.run_keys))
            self.serve_metrics(self.monitor_metrics, settings.metrics_port,
                               settings.metrics_address)

    def start(self) -> None:
        if self.pool is not None:
            self.pool.start()  # its own member token: victims watch their run's owner
        else:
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
            self.run_lanes.setdefault(run_id, set()).add(lane)
            if len(self.streams) > self.settings.max_runs:
                (old_run, old_lane), _ = self.streams.popitem(last=False)
                self._forget_lane(old_run, old_lane)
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
        if self.pool is not None and self.pool.handles(delivery):
            return
        run_id = run_id_of(delivery.key)
        if self.pool is not None and not self.pool.admit(run_id, delivery.payload):
            return  # another member's run, or one this member takes over from a successor
        self.apply(run_id, self.decode_for(run_id, delivery.payload), delivery.payload)

    def on_tick(self) -> None:
        if self.pool is not None:
            self.pool.on_tick()

    def decode_for(self, run_id: str, payload: bytes
                   ) -> EpisodeStart | Transition | TransitionBlock:
        """A delivery of the run's perceived stream, checked to be of that run."""
        message = decode_stream(payload, self.layout.state_dim, blocks=True)
        if message.run_id != run_id:
            msg = f"{message.kind} of run {message.run_id!r} published on run {run_id!r}'s key"
            raise ProtocolError(msg)
        return message

    def apply(self, run_id: str, message: EpisodeStart | Transition | TransitionBlock,
              payload: bytes, *, publish: bool = True) -> None:
        """Update the run's evidence with one message; publish its verdicts unless a takeover
        replays what the previous owner scored already (`publish=False`)."""
        if isinstance(message, EpisodeStart):
            last = self.scored_through.get(run_id)
            if publish and last is not None and message.global_step <= last[1]:
                # Its first transition is scored already: a publisher's cache offered it
                # again (a heal), and it must not reset the evidence of a later episode.
                self.stale += 1
                return
            # Evidence is per episode, of the lane that starts one (lane 0: per-step stream).
            self._stream_for(run_id, message.lane or 0).reset(message.episode)
            self._check_policy(run_id, message.policy)
            return
        position = position_of(message)
        if publish and self.is_stale(run_id, position):
            self.stale += 1  # a publisher's cache offered it again: scored once already
            log.debug("monitor: run %s: step %d of session %s scored already", run_id,
                      position[1], position[0])
            return
        began = time.perf_counter()
        if isinstance(message, TransitionBlock):
            self._score_block(run_id, message, digest(payload), publish=publish)
        else:
            self._score(run_id, message, digest(payload), publish=publish)
        if publish and self.monitor_metrics is not None:
            self.monitor_metrics.latency.observe(time.perf_counter() - began)
        self._remember(self.positions, run_id, position)
        self.mark_scored(run_id, position)
        if publish and self.pool is not None:
            self.pool.after_scored(run_id)

    def is_stale(self, run_id: str, position: tuple[str | None, int]) -> bool:
        """Scored already: the same session (a sessionless stream is never stale) at a global
        step no later than the last one scored."""
        last = self.scored_through.get(run_id)
        return (position[0] is not None and last is not None and last[0] == position[0]
                and position[1] <= last[1])

    def mark_scored(self, run_id: str, position: tuple[str | None, int]) -> None:
        """Someone scored the run through `position` (a later step, or another session)."""
        last = self.scored_through.get(run_id)
        if last is None or last[0] != position[0] or position[1] > last[1]:
            self._remember(self.scored_through, run_id, position)

    def _remember(self, table: OrderedDict[str, tuple[str | None, int]], run_id: str,
                  position: tuple[str | None, int]) -> None:
        table[run_id] = position
        table.move_to_end(run_id)
        if len(table) > self.settings.max_runs:
            table.popitem(last=False)

    # -- a run's evidence, for a pool's handovers ---------------------------------------------
    def run_snapshot(self, run_id: str) -> list[LaneState]:
        """Each lane's detector stream of the run (`DetectorStream.snapshot`)."""
        out = []
        for lane in sorted(self.run_lanes.get(run_id, ())):
            snap = self.streams[(run_id, lane)].snapshot()
            out.append(LaneState(lane=lane, episode=snap["episode"], state=snap["state"]))
        return out

    def restore_run(self, run_id: str, state: RunState) -> None:
        """Resume the run from a member's evidence: its lanes, through its global step."""
        self.drop_run(run_id)
        for lane in state.lanes:
            self._stream_for(run_id, lane["lane"]).restore(
                {"rule": self.detector.spec.make_rule().label, "episode": lane["episode"],
                 "state": dict(lane["state"])})
        if state.global_step is not None:
            self._remember(self.positions, run_id, (state.session, state.global_step))
            self.mark_scored(run_id, (state.session, state.global_step))

    def drop_run(self, run_id: str) -> None:
        """Forget the run's evidence (another member scores it now)."""
        for lane in self.run_lanes.pop(run_id, set()):
            self.streams.pop((run_id, lane), None)
        self.positions.pop(run_id, None)

    def holds(self, run_id: str) -> bool:
        """Whether this monitor has evidence of the run (it scores it, or did)."""
        return run_id in self.run_lanes

    def _forget_lane(self, run_id: str, lane: int) -> None:
        lanes = self.run_lanes.get(run_id)
        if lanes is not None:
            lanes.discard(lane)
            if not lanes:
                del self.run_lanes[run_id]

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

    def _score(self, run_id: str, transition: Transition, judged: str, *,
               publish: bool = True) -> None:
        row = self.layout.row(transition.s, transition.a, transition.s_next, transition.r)
        stream = self._stream_for(run_id)
        stream.enter(transition.episode)
        v = stream.score_one(row)
        if not publish:
            return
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

    def _score_block(self, run_id: str, block: TransitionBlock, judged: str, *,
                     publish: bool = True) -> None:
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
        if not publish:
            return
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
