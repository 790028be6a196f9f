"""The monitor node: scores every perceived transition against a fitted partition.

One score message per transition (nothing skipped), and an alarm message when the detector
fires. It watches one run or, with run id `*`, every run on the bus; each run has its own
detector state, reset at its episode starts. No traffic can erase a run's evidence: at most
`max_runs` runs and `max_lanes` (lane, session) streams per run are kept, a new one takes the
place of one idle for `run_idle_s` only, and is refused (counted, reported) while all are
active. In a stream, episodes only move forward and global steps only grow: a second
transition for a step, or an episode start repeating the current episode, is refused. A run
idle for `run_idle_s` has its publishers released (their caches and heartbeats go with them).

A `TransitionBlock` (many rows of a run's lanes: a vectorised env) is scored in one call and
answered with one `ScoreBlock`, plus an `Alarm` per row that fired; each lane of a run has its
own detector state, updated row by row in order, so a row's verdict is the one it would get
as a single `Transition` (lane 0 is the run's per-step stream). An `EpisodeStart` with a
`lane` resets that lane's state only.

With `share_runs`, the wildcard monitors of one pool split the runs (`rlguard.services.nodes.pool`):
each declares its own member token, a run is scored by the member `rlguard.protocol.pool.owner_of`
names among those alive, and when a member dies or joins, its runs are handed over with their
evidence (every (lane, session) stream, its last global step, the run's env refusal and policy
warning) from the first step nobody scored: no verdict lost or doubled (docs/scale-out.md).
In a pool, a transition (or episode start) of a session at or before the last step anyone
scored is stale, a publisher's cache offering it again: dropped and counted, never scored.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from rlguard.monitor.detector import Detector, DetectorStream
from rlguard.monitor.partition import Partition
from rlguard.protocol import (
    Alarm,
    Control,
    EpisodeStart,
    Keys,
    Message,
    ProtocolError,
    RunState,
    Score,
    ScoreBlock,
    Transition,
    TransitionBlock,
    digest,
    encode_fields,
    run_id_of,
)
from rlguard.protocol.messages import LaneState
from rlguard.services.bus import Bus, Delivery
from rlguard.services.metrics import MonitorMetrics
from rlguard.services.nodes.base import Node, decode_stream
from rlguard.services.nodes.capacity import BoundedTable, CapacityError
from rlguard.services.nodes.pool import MonitorPool, Position, position_of, positions_of
from rlguard.services.settings import MonitorNodeSettings
from rlguard.simulators.spaces import SPACES_KEY, env_mismatch

log = logging.getLogger(__name__)


#: A stream of a run: a lane (0: the per-step stream) of one sending session.
LaneKey = tuple[int, str | None]
_SWEEP_S = 1.0


@dataclass
class _Lane:
    """One stream's detector state and the last global step it scored."""

    stream: DetectorStream
    last_global_step: int = -1


@dataclass
class _Run:
    keys: Keys
    lanes: BoundedTable[LaneKey, _Lane]
    scored: int = 0
    alarms: int = 0
    #: The policy warning to set on the next score (once per run); `warned` once sent.
    warning: str | None = None
    warned: bool = False
    #: Its score and alarm publishers are declared (released while the run is idle).
    publishing: bool = False
    #: Why its last episode start was refused (another env than the partition's), if it was.
    refused: str | None = None
    #: (session, global step) of the last transition its streams include (scored, published
    #: or replayed silently in a takeover); None before any.
    position: Position | None = None
    #: This monitor scores the run (False once handed to another pool member: the entry
    #: stays, idle, until its publishers are released and it is evicted).
    held: bool = False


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
        #: Detector state per run, then per (lane, session); bounded, evicting only the idle.
        self.runs: BoundedTable[str, _Run] = BoundedTable(settings.max_runs,
                                                          settings.run_idle_s, "run")
        #: Transitions and episode starts refused: a second one for a step, or going back.
        self.refused_steps = 0
        self.runs_held = 0
        self._swept_at = time.monotonic()
        # A partition fitted on given policies warns, once per run, when another one is served.
        self.policies = frozenset(partition.meta.get("policies", ()))
        self.policy_specific = bool(partition.meta.get("policy_specific", True)) and bool(
            self.policies)
        keys = Keys(settings.run_id)
        if settings.run_id != "*":  # a wildcard monitor's keys are known run by run
            bus.prepare(keys.score, keys.alarm, keys.error(self.name))
        bus.subscribe(keys.perceived_stream, "stream")
        bus.subscribe(keys.control("monitor"), "control")
        #: Per (run, session), the last global step anyone scored (this monitor, or a pool
        #: member seen): in a pool, a transition of that session at or before it is stale.
        #: Bounded, evicting only the idle: without an entry a step meets the stream checks.
        self.scored_through: BoundedTable[Position, int] = BoundedTable(
            4 * settings.max_runs, settings.run_idle_s, "scored position of session")
        self.stale = 0
        #: The pool this monitor shares runs in (`share_runs`), None if it scores every run.
        self.pool = MonitorPool(self, settings, bus) if settings.share_runs else None
        self.monitor_metrics: MonitorMetrics | None = None
        if settings.metrics_port is not None:
            # Runs with evidence here (in a pool, not those handed to another member).
            self.monitor_metrics = MonitorMetrics(lambda: self.runs_held)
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

    def _run(self, run_id: str) -> _Run:
        """The run's state, admitted if new (`CapacityError` while every run is active)."""
        run = self.runs.admit(run_id, lambda: _Run(Keys(run_id), BoundedTable(
            self.settings.max_lanes, self.settings.run_idle_s, f"stream of run {run_id}")),
            on_evict=self._evict)
        if not run.held:
            run.held = True
            self.runs_held += 1
        if self.settings.run_id != "*":  # a single run's publishers are declared at start
            run.publishing = True
        elif not run.publishing and run.scored >= self.settings.publisher_after_rows:
            run.publishing = True
            self.bus.prepare(run.keys.score, run.keys.alarm)
        return run

    def _emit(self, run: _Run, key: str, model: type[Message], **fields: Any) -> None:
        """One verdict of the run: on its declared publisher, or (its first rows on a
        wildcard monitor, `publisher_after_rows`) a plain put that declares nothing."""
        if run.publishing:
            self.publish_fields(key, model, **fields)
            return
        self.bus.publish_once_raw(key, encode_fields(model, **fields))
        self.stats.published += 1

    def _evict(self, run_id: str, run: _Run) -> None:
        """An idle run makes room for a new one: its state and publishers go."""
        self.runs_held -= int(run.held)
        self._release(run_id, run)
        if self.monitor_metrics is not None:
            self.monitor_metrics.forget(run_id)

    def _release(self, run_id: str, run: _Run) -> None:
        if run.publishing and self.settings.run_id == "*":
            self.bus.release(run.keys.score, run.keys.alarm)  # caches and heartbeats go
        if self.pool is not None:
            self.bus.release(run.keys.run_state)  # declared at its first put again
        run.publishing = False

    def _lane(self, run: _Run, lane: int, session: str | None) -> _Lane:
        return run.lanes.admit((lane, session), self._new_lane)

    def _new_lane(self) -> _Lane:
        return _Lane(self.detector.stream())

    def _refuse(self, why: str) -> None:
        self.refused_steps += 1
        msg = f"{why}: refused ({self.refused_steps} so far)"
        raise ProtocolError(msg)

    def _check_step(self, lane: _Lane, episode: int, global_step: int,
                    last: tuple[int | None, int] | None = None) -> None:
        """Episodes only move forward and global steps only grow in a stream."""
        current, last_step = last or (lane.stream.episode, lane.last_global_step)
        if current is not None and episode < current:
            self._refuse(f"a transition of episode {episode} after episode {current}")
        if global_step <= last_step:
            self._refuse(f"a second transition for step {global_step} (the last was "
                         f"{last_step})")

    def on_tick(self) -> None:
        if self.pool is not None:
            self.pool.on_tick()
        now = time.monotonic()
        if now - self._swept_at < _SWEEP_S:
            return
        self._swept_at = now
        for run_id, run in self.runs.idle(now, self.settings.publisher_idle_s):
            if run.publishing or self.pool is not None:  # a pool's run state too
                self._release(run_id, run)

    def stop(self) -> None:
        for run_id, run in sorted(self.runs.items()):
            log.info("monitor: run %s: %d transitions scored, %d alarms", run_id,
                     run.scored, run.alarms)
        if self.runs.refused or self.refused_steps:
            log.warning("monitor: refused %d new runs at capacity and %d transitions or "
                        "episode starts out of order", self.runs.refused, self.refused_steps)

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
            return  # another member's run, or one this member waits to be handed
        self.apply(run_id, self.decode_for(run_id, delivery.payload), delivery.payload)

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
        if self.pool is not None and publish:
            position = ((message.session, message.global_step)
                        if isinstance(message, EpisodeStart) else position_of(message))
            if self.is_stale(run_id, position):
                # A publisher's cache offered it again (a heal, a handover): scored once
                # already, and an old episode start must not reset a later episode.
                self.stale += 1
                log.debug("monitor: run %s: %s at step %d of session %s scored already",
                          run_id, message.kind, position[1], position[0])
                return
        run = self._run(run_id)
        if isinstance(message, EpisodeStart):
            try:
                self._check_env(run, message)
            except ProtocolError:
                if self.pool is not None and publish:
                    self.pool.publish_state(run_id)  # a successor refuses the run too
                raise
            # Evidence is per episode, of the lane that starts one (lane 0: per-step stream).
            lane = self._lane(run, message.lane or 0, message.session)
            if lane.stream.episode is not None and message.episode <= lane.stream.episode:
                self._refuse(f"an episode start of episode {message.episode} in episode "
                             f"{lane.stream.episode}")
            lane.stream.reset(message.episode)
            lane.last_global_step = max(lane.last_global_step, message.global_step - 1)
            self._check_policy(run, message.policy)
            return
        if run.refused is not None:
            msg = f"run {run_id!r} refused: {run.refused}"
            raise ProtocolError(msg)
        began = time.perf_counter()
        if isinstance(message, TransitionBlock):
            self._score_block(run, message, digest(payload), publish=publish)
        else:
            self._score(run, message, digest(payload), publish=publish)
        if publish and self.monitor_metrics is not None:
            self.monitor_metrics.latency.observe(time.perf_counter() - began)
        if self.pool is not None:  # where the run is, for a successor and for staleness
            run.position = position_of(message)
            self.mark_scored(run_id, run.position)
            if publish:
                self.pool.after_scored(run_id)

    def is_stale(self, run_id: str, position: Position) -> bool:
        """Scored already: a global step of its session (a sessionless stream is never stale)
        no later than the last one scored of that session."""
        return position[0] is not None and self.was_scored(run_id, position)

    def was_scored(self, run_id: str, position: Position) -> bool:
        """Whether anyone scored that step of the session (a sessionless stream too: a
        takeover replays it silently)."""
        last = self.scored_through.get((run_id, position[0]))
        return last is not None and position[1] <= last

    def mark_scored(self, run_id: str, position: Position) -> None:
        """Someone scored the run's session `position[0]` through global step `position[1]`."""
        session, global_step = position
        key = (run_id, session)
        last = self.scored_through.get(key)
        if last is not None and global_step <= last:
            return
        try:
            self.scored_through.pop(key)
            self.scored_through.admit(key, lambda: global_step)
        except CapacityError:
            pass  # every entry active: this session's stale steps meet the stream checks

    def session_positions(self, run_id: str) -> dict[str | None, int]:
        """Per session, the last global step the run's held evidence includes."""
        run = self.runs.get(run_id)
        if run is None or not run.held:
            return {}
        return positions_of(((session, state.last_global_step)
                             for (_, session), state in run.lanes.items()))

    # -- a run's evidence, for a pool's handovers ---------------------------------------------
    def position(self, run_id: str) -> Position | None:
        """(session, global step) of the last transition the run's held evidence includes."""
        run = self.runs.get(run_id)
        return None if run is None or not run.held else run.position

    def run_snapshot(self, run_id: str) -> RunState | None:
        """The run's evidence: each (lane, session) stream's detector state and last global
        step, and the run's refusal and policy warning (None if not held here). Pool fields
        are the pool's to fill."""
        run = self.runs.get(run_id)
        if run is None or not run.held:
            return None
        lanes = []
        for (lane, session), state in run.lanes.items():
            snap = state.stream.snapshot()
            lanes.append(LaneState(lane=lane, session=session, episode=snap["episode"],
                                   state=snap["state"],
                                   last_global_step=state.last_global_step))
        session, global_step = run.position or (None, None)
        return RunState(run_id=run_id, pool="-", member="-",
                        partition_id=self.partition.partition_id, rule=self.detector.name,
                        global_step=global_step, session=session, lanes=lanes,
                        refused=run.refused and run.refused[:1024],
                        warning=run.warning and run.warning[:1024], warned=run.warned)

    def restore_run(self, run_id: str, state: RunState) -> None:
        """Resume the run from a member's evidence: its streams, through its global step
        (`CapacityError` if this monitor has no room for the run or its streams)."""
        self.drop_run(run_id)
        run = self._run(run_id)
        rule = self.detector.spec.make_rule().label
        for lane in state.lanes:
            restored = self._lane(run, lane["lane"], lane["session"])
            restored.stream.restore({"rule": rule, "episode": lane["episode"],
                                     "state": dict(lane["state"])})
            restored.last_global_step = lane["last_global_step"]
        run.refused, run.warning, run.warned = state.refused, state.warning, state.warned
        if state.global_step is not None:
            run.position = (state.session, state.global_step)
        for session, global_step in positions_of(
                (lane["session"], lane["last_global_step"]) for lane in state.lanes).items():
            self.mark_scored(run_id, (session, global_step))

    def drop_run(self, run_id: str) -> None:
        """Forget the run's evidence (another member scores it now). The entry stays, idle:
        its publishers' caches still answer a late subscriber, and are released when the
        run has been idle for `run_idle_s` (`on_tick`), as any run's."""
        run = self.runs.get(run_id)
        if run is None:
            return
        run.lanes = BoundedTable(self.settings.max_lanes, self.settings.run_idle_s,
                                 f"stream of run {run_id}")
        run.position, run.refused, run.warning, run.warned = None, None, None, False
        self.runs_held -= int(run.held)
        run.held = False

    def covers(self, run_id: str, message: Transition | TransitionBlock) -> bool:
        """Whether the run's held evidence includes every row of `message` already (its
        (lane, session) stream scored that global step or a later one)."""
        run = self.runs.get(run_id)
        if run is None or not run.held:
            return False
        if isinstance(message, Transition):
            rows = [(0, message.global_step)]
        else:
            cols = message.columns()
            rows = list(zip(cols["lane"].tolist(), cols["global_step"].tolist(), strict=True))
        for lane, global_step in rows:
            state = run.lanes.get((lane, message.session))
            if state is None or state.last_global_step < global_step:
                return False
        return True

    def holds(self, run_id: str) -> bool:
        """Whether this monitor has evidence of the run (it scores it, or did)."""
        run = self.runs.get(run_id)
        return run is not None and run.held

    def held_runs(self) -> list[str]:
        return [run_id for run_id, run in self.runs.items() if run.held]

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

    def _score(self, run: _Run, transition: Transition, judged: str, *,
               publish: bool = True) -> None:
        row = self.layout.row(transition.s, transition.a, transition.s_next, transition.r)
        lane = self._lane(run, 0, transition.session)
        self._check_step(lane, transition.episode, transition.global_step)
        lane.last_global_step = transition.global_step
        stream = lane.stream
        stream.enter(transition.episode)
        v = stream.score_one(row)
        if not publish:
            return
        keys, run_id = run.keys, run.keys.run_id
        # Every value is the detector's (finite, checked) or the validated transition's.
        common = {"run_id": run_id, "episode": transition.episode, "step": transition.step,
                  "global_step": transition.global_step, "distance": v.distance,
                  "threshold": v.threshold, "rule": self.detector.name,
                  "partition_id": self.partition.partition_id, "statistic": v.statistic,
                  "session": transition.session, "digest": judged}
        self._emit(run, keys.score, Score, **common, nearest_cluster=v.nearest,
                   alarm=v.alarm, paper_threshold=v.radius, paper_alarm=v.paper_alarm,
                   score=v.score, p_value=v.p_value, warning=self._pending_warning(run))
        run.scored += 1
        if v.alarm:
            run.alarms += 1
            self._emit(run, keys.alarm, Alarm, **common)
        if self.monitor_metrics is not None:
            self.monitor_metrics.scored_rows(run_id, [v.statistic], [v.p_value], int(v.alarm))

    def _score_block(self, run: _Run, block: TransitionBlock, judged: str, *,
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
        lanes_of = cols["lane"].tolist()
        episodes, global_steps = cols["episode"].tolist(), cols["global_step"].tolist()
        # Every row checked before any state moves: a refused block changes nothing. The
        # block's lanes are marked active at one time; a row that breaks the order goes to
        # `_check_step`, which refuses it (the test inlined: a call a row costs more than it).
        lanes = list(set(lanes_of))
        streams = dict(zip(lanes, run.lanes.admit_many(
            [(i, block.session) for i in lanes], self._new_lane), strict=True))
        last = {i: (s.stream.episode, s.last_global_step) for i, s in streams.items()}
        for lane, episode, global_step in zip(lanes_of, episodes, global_steps, strict=True):
            current, last_step = last[lane]
            if global_step <= last_step or (current is not None and episode < current):
                self._check_step(streams[lane], episode, global_step, last[lane])
            last[lane] = (episode, global_step)
        # Columns are validated finite; an overflowing row fails the block (DetectorInputError).
        X = self.layout.vectorize(cols["s"], cols["a"], cols["s_next"], cols["r"])
        steps = self.detector.step_scores(X)
        values = self.detector.rule_inputs(steps).tolist()
        threshold = self.detector.threshold
        statistics = []
        for lane, episode, global_step, value in zip(lanes_of, episodes, global_steps, values,
                                                     strict=True):
            state = streams[lane]
            stream = state.stream
            stream.enter(episode)
            state.last_global_step = global_step
            statistics.append(stream.rule.update(value))  # `DetectorStream.update`
        statistic = np.array(statistics, dtype=np.float64)
        if not publish:
            return
        alarm = statistic > threshold
        keys, run_id = run.keys, run.keys.run_id
        pid = self.partition.partition_id
        # Every column is the detector's (finite, p-values in [0, 1]) or the validated block's.
        self._emit(
            run, keys.score, ScoreBlock,
            run_id=run_id, rows=block.rows, rule=self.detector.name, partition_id=pid,
            threshold=threshold, lane=block.lane, episode=block.episode, step=block.step,
            global_step=block.global_step, nearest_cluster=steps.nearest.tobytes(),
            distance=steps.distance.tobytes(), paper_threshold=steps.radius.tobytes(),
            statistic=statistic.tobytes(), score=steps.score.tobytes(),
            p_value=steps.p_value.tobytes(), alarm=alarm.astype(np.uint8).tobytes(),
            paper_alarm=(steps.distance > steps.radius).astype(np.uint8).tobytes(),
            warning=self._pending_warning(run), session=block.session, digest=judged,
        )
        run.scored += block.rows
        if self.monitor_metrics is not None:
            self.monitor_metrics.scored_rows(run_id, statistic.tolist(), steps.p_value.tolist(),
                                             int(alarm.sum()))
        for i in np.flatnonzero(alarm).tolist():
            run.alarms += 1
            self._emit(
                run, keys.alarm, Alarm,
                run_id=run_id, episode=int(cols["episode"][i]), step=int(cols["step"][i]),
                global_step=int(cols["global_step"][i]), distance=float(steps.distance[i]),
                threshold=threshold, statistic=float(statistic[i]), rule=self.detector.name,
                partition_id=pid, lane=int(cols["lane"][i]), session=block.session,
                digest=judged)

    def _check_env(self, run: _Run, start: EpisodeStart) -> None:
        """Refuse a run of another env (its id or spaces) than the partition was fitted on:
        its scores would be meaningless (every clean step an alarm)."""
        spaces = None if start.spaces is None else start.spaces.described()
        run.refused = env_mismatch(self.partition.env_id, self.partition.meta.get(SPACES_KEY),
                                   start.domain, spaces)
        if run.refused is not None:
            msg = f"run {start.run_id!r} refused: {run.refused}"
            raise ProtocolError(msg)

    def _check_policy(self, run: _Run, policy: str | None) -> None:
        if (not self.policy_specific or policy is None or policy in self.policies
                or run.warned or run.warning is not None):
            return
        warning = (f"partition {self.partition.partition_id} was fitted on other policies "
                   f"than {policy[:80]}: expect false halts; use a policy-independent "
                   "partition (<domain>-any.npz) or refit on this policy")
        log.warning("monitor: run %s: %s", run.keys.run_id, warning)
        run.warning = warning

    def _pending_warning(self, run: _Run) -> str | None:
        """The run's policy warning, on its first score after the mismatch only."""
        warning, run.warning = run.warning, None
        if warning is not None:
            run.warned = True
        return warning
