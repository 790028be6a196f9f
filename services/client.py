"""Guard your own agent: publish its perceived transitions to the monitor and act on verdicts.

`Guard` is the session: it publishes episode starts and transitions on the run's perceived
stream (the key the proxy uses, so order is kept) and returns the monitor's `Score`s, blocking
or not. `MonitoredEnv` wraps any gymnasium env with Box or Discrete spaces: each step publishes
the transition the agent perceives and, when gated, waits for its score; an alarm ends the
episode (`truncated=True`), raises `AttackDetected` or only warns. `MonitoredVectorEnv` is the
vector form: one run, one `TransitionBlock` per step (a lane per sub-env), one `ScoreBlock`
back, whose rows the guard reads as the `Score`s of the sub-envs.

The fail-safe watches the monitor's liveliness token (`rlguard/<run>/alive/monitor/<partition>`):
a gated step whose monitor is gone, or whose score does not come within `score_timeout_s`,
halts the episode or goes on unguarded, as `GuardSettings.on_monitor_loss` says.

A score is this session's verdict on a step only if it names the digest of the very bytes the
guard published for that step (`Score.digest`); any other is counted and ignored, and the
first verdict of a step is never replaced.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import uuid
import warnings
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, SupportsFloat

import gymnasium as gym
import numpy as np
import zenoh
from numpy.typing import NDArray

from rlguard.monitor.recovery import PerturbationBudget, Reconstructor, RecoveryStep
from rlguard.protocol import (
    EpisodeStart,
    ErrorReport,
    Keys,
    ProtocolError,
    Recovery,
    RlguardError,
    Score,
    ScoreBlock,
    Spaces,
    Transition,
    TransitionBlock,
    decode,
    digest,
    encode,
)
from rlguard.protocol.pool import MonitorWatch, parse_monitor_token
from rlguard.services.bus import Bus
from rlguard.services.recovery import domain_of, reconstructor_for, recovery_message
from rlguard.services.settings import GuardSettings
from rlguard.simulators.spaces import (
    SPACES_KEY,
    action_value,
    check_spaces,
    describe_spaces,
    flat_observation,
)

log = logging.getLogger(__name__)
#: What an alarm does: end the episode, raise `AttackDetected`, only warn, or act on a
#: reconstructed observation while the monitor flags the stream (`rlguard.monitor.recovery`).
OnAlarm = Literal["truncate", "raise", "warn", "recover"]
ON_ALARM: tuple[OnAlarm, ...] = ("truncate", "raise", "warn", "recover")
_POLL_S = 0.02


class GuardError(RlguardError):
    """The guard cannot do its job: no monitor at start, or the monitor rejects our stream."""


class AttackDetected(RlguardError):  # noqa: N818  (the name the issue asks for)
    """The monitor raised an alarm on a transition of the guarded agent."""

    def __init__(self, score: Score) -> None:
        value = score.distance if score.statistic is None else score.statistic
        super().__init__(f"alarm at episode {score.episode} step {score.step}: {value:.4g} > "
                         f"{score.threshold:.4g} ({score.rule}, partition {score.partition_id})")
        self.score = score


#: Score fields a step's report leaves out: the wire's, and the lane (the report's own index).
#: Clock difference allowed between the monitor and this process when a report names no
#: session: one stamped earlier than that before `open` is an earlier session's, from a cache.
_REPORT_SLACK_S = 5.0
_NOT_REPORTED = {"kind", "v", "run_id", "timestamp", "lane"}
#: Published steps whose digests are kept for their verdicts (the oldest go first).
_MAX_SENT = 4096


#: What a single env's step report leaves out as well: the run's counters and stamps, so the
#: same transition after the same seeded reset gets the same report (gymnasium's `check_env`
#: compares them); `env.guard.episode` and `env.guard.global_step` hold the counters.
_RUN_LEVEL = {"episode", "global_step", "session", "digest", "warning"}
#: How long a guard waits for a monitor before it says it is waiting (and waits on).
_SAY_WAITING_S = 0.5


def _report(scores: list[Score], episode: int, global_step: int, lost: bool,
            run_level: bool = True) -> tuple[dict[str, Any], Score | None]:
    """A step's `info["rlguard"]`: its last score's fields, and the alarm of the current
    episode among `scores` (None if none fired); without `run_level`, the transition's own
    verdict only (no episode, global step, session, digest or one-off warning)."""
    report: dict[str, Any] = {"monitor_lost": lost}
    if run_level:
        report["global_step"] = global_step
    if scores:
        exclude = _NOT_REPORTED if run_level else _NOT_REPORTED | _RUN_LEVEL
        report.update(scores[-1].model_dump(exclude=exclude))
    alarm = next((s for s in scores if s.alarm and s.episode == episode), None)
    report["alarm"] = alarm is not None
    return report, alarm


def _alarm_truncates(on_alarm: OnAlarm, alarm: Score) -> bool:
    """Act on an alarm as `on_alarm` says: raise, warn, or say the episode ends (True)."""
    if on_alarm == "raise":
        raise AttackDetected(alarm)
    if on_alarm == "warn":
        warnings.warn(str(AttackDetected(alarm)), stacklevel=3)
        return False
    return True


def judge_lanes(guard: Guard, lanes: list[int], global_steps: list[int], scores: list[Score],
                lost: bool, ending: NDArray[np.bool_], alarmed: NDArray[np.bool_],
                on_alarm: OnAlarm) -> tuple[list[dict[str, Any]], list[int]]:
    """A vector step's verdicts: each sub-env's report, and the sub-envs whose episode the
    guard ends now (an alarm under "truncate", or a lost monitor under "halt"), sorted.

    `lanes` had the rows of `global_steps`; `ending` says which sub-envs' episodes end by
    themselves on this step; `alarmed` (updated) which already had their episode's alarm.
    """
    halt = lost and bool(lanes) and guard.monitor_loss_halts(global_steps[0])
    row_of = dict(zip(lanes, global_steps, strict=True))
    reports: list[dict[str, Any]] = []
    to_reset: set[int] = set()
    for i in range(len(ending)):
        report: dict[str, Any] = {"episode": guard.lane_episode[i], "monitor_lost": False,
                                  "alarm": False}
        reports.append(report)
        if i not in row_of:
            continue
        lane_scores = [sc for sc in scores if sc.lane == i]
        found, alarm = _report(lane_scores, guard.lane_episode[i], row_of[i], lost)
        report.update(found)
        if halt and not ending[i]:
            to_reset.add(i)
        if alarm is not None and not alarmed[i]:
            alarmed[i] = True
            # under "recover" the lane acts on its reconstruction instead (the caller's)
            if on_alarm != "recover" and _alarm_truncates(on_alarm, alarm) and not ending[i]:
                to_reset.add(i)
    return reports, sorted(to_reset)


class Guard:
    """One agent's session with the monitor: publish transitions, get their scores.

    `Guard(run_id="mine", connect=["tcp/127.0.0.1:7447"])` builds its `GuardSettings`;
    `Guard(settings=...)` takes them whole. Use it as a context manager.
    """

    def __init__(self, settings: GuardSettings | None = None, *, run_id: str | None = None,
                 connect: list[str] | None = None, **options: Any) -> None:
        if settings is None:
            fields: dict[str, Any] = dict(options)
            if run_id is not None:
                fields["run_id"] = run_id
            if connect is not None:
                fields["bus"] = {"connect": connect}  # merged with RLGUARD_BUS__... values
            settings = GuardSettings(**fields)
        elif run_id is not None or connect is not None or options:
            raise GuardError("give either settings or run_id/connect/options, not both")
        self.settings = settings
        self.keys = Keys(settings.run_id)
        self.bus: Bus | None = None
        self.episode = -1
        self.step = 0
        self.global_step = 0
        #: The episode and step of each lane of a vector form (`start_lanes`, `publish_block`).
        self.lane_episode: dict[int, int] = {}
        self.lane_step: dict[int, int] = {}
        self.scores: dict[int, Score] = {}  # global step -> score not yet taken
        self._given_up = -1  # scores of steps up to this one were waited for in vain
        self.monitor_errors: list[ErrorReport] = []
        #: This session's id, in every transition it sends and every score it takes (a new
        #: one at each `open`): the same run id's earlier sessions' scores are not its own.
        self.session = uuid.uuid4().hex
        #: Scores received of other sessions of this run id (publishers' caches offer them),
        #: and the monitor's error reports on input that was not this session's.
        self.foreign_scores = 0
        self.foreign_errors = 0
        #: Global step -> digest of the bytes published for it, until its verdict is taken.
        self._sent: dict[int, str] = {}
        #: Scores of this session naming other bytes than those published for their step.
        self.mismatched_verdicts = 0
        self._opened_at = time.time()
        #: The monitor tokens seen alive: who serves this run (a pool's owner of it).
        self._watch = MonitorWatch(self.keys.run_id)
        self._watch_lock = threading.Lock()
        #: (monotonic time, owner before, owner after) at each change of the run's pool owner.
        self.owner_changes: list[tuple[float, str | None, str | None]] = []
        #: Steps given up (no verdict in time, or no monitor): never scored as live later.
        self.abandoned = 0
        self._liveliness: zenoh.Subscriber | None = None

    # -- session ---------------------------------------------------------------------------
    def __enter__(self) -> Guard:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def open(self) -> None:
        """Join the bus, see the monitor alive and subscribed, then announce the agent."""
        if self.bus is not None:
            return
        self.session = uuid.uuid4().hex
        self._opened_at = time.time()
        bus = Bus(self.settings.bus)
        try:
            bus.subscribe(self.keys.score, "score")
            bus.subscribe(self.keys.error("monitor"), "error")
            # A monitor's token names its partition (alive/monitor/<partition_id>), and a
            # pool member's its pool and id: the owner of this run is computed from them.
            self._liveliness = bus.session.liveliness().declare_subscriber(
                self.keys.alive_monitors, self._on_token, history=True)
            wait_s = self.settings.await_monitor_s
            deadline = time.monotonic() + wait_s
            # A missing monitor is said at once; the wait goes on to `await_monitor_s`.
            if bus.await_nodes(self.settings.run_id, ["monitor"], min(_SAY_WAITING_S, wait_s)):
                log.warning("guard: no monitor for run %r yet: waiting up to %g s (start one: "
                            "rlguard node monitor --partition P --run-id %s)",
                            self.settings.run_id, wait_s, self.settings.run_id)
            if bus.await_nodes(self.settings.run_id, ["monitor"],
                               max(0.0, deadline - time.monotonic())) or \
                    not bus.await_subscribers(self.keys.perceived_stream,
                                              max(0.0, deadline - time.monotonic())):
                msg = (f"no monitor for run {self.settings.run_id!r} within {wait_s} s "
                       f"(start one: rlguard node monitor --partition P)")
                raise GuardError(msg)
            bus.prepare(self.keys.recovery("agent"))
            bus.announce(self.settings.run_id, "agent")
        except BaseException:
            self._close_bus(bus)
            raise
        self.bus = bus

    def close(self) -> None:
        if self.bus is not None:
            self._close_bus(self.bus)
            self.bus = None
        if self.foreign_scores:
            log.info("guard: ignored %d scores of earlier sessions of run %s",
                     self.foreign_scores, self.settings.run_id)

    def _close_bus(self, bus: Bus) -> None:
        if self._liveliness is not None:
            self._liveliness.undeclare()
            self._liveliness = None
        bus.close()

    def _on_token(self, sample: zenoh.Sample) -> None:
        """A monitor token came or went (on zenoh's thread)."""
        key = str(sample.key_expr)
        try:
            token = parse_monitor_token(key)
        except ProtocolError as exc:
            log.warning("guard: %s", exc)
            return
        with self._watch_lock:
            before = self._watch.owner(None)
            if sample.kind == zenoh.SampleKind.PUT:
                self._watch.put(token)
            else:
                self._watch.remove(key)
            after = self._watch.owner(None)
            if after != before and before is not None:
                self.owner_changes.append((time.monotonic(), before, after))
        if after != before and before is not None:
            log.info("guard: run %s now owned by %s (was %s)", self.keys.run_id, after, before)

    @property
    def monitor_alive(self) -> bool:
        with self._watch_lock:
            return self._watch.serving(None)

    @property
    def owner(self) -> str | None:
        """`<pool>/<member>` scoring this run when a pool serves it (None: a single monitor)."""
        with self._watch_lock:
            return self._watch.owner(None)

    def _bus(self) -> Bus:
        if self.bus is None:
            raise GuardError("the guard is not open: use it as a context manager")
        return self.bus

    def await_monitor(self) -> None:
        """Under `on_monitor_loss="halt"`, wait for a lost monitor to be back, up to
        `await_monitor_s` (saying so at once), before a new episode starts: a halted episode
        is not followed by a train of one-step ones. GuardError when it does not come back."""
        if self.monitor_alive or self.settings.on_monitor_loss != "halt":
            return
        wait_s = self.settings.await_monitor_s
        start = time.monotonic()
        said = False
        while not self.monitor_alive:
            waited = time.monotonic() - start
            if waited >= wait_s:
                msg = (f"the monitor of run {self.settings.run_id!r} is lost and not back "
                       f"within {wait_s:g} s: no episode starts unguarded under "
                       "on_monitor_loss='halt' (restart the monitor, or 'continue')")
                raise GuardError(msg)
            if not said and waited >= min(_SAY_WAITING_S, wait_s / 2):
                log.warning("guard: the monitor of run %r is lost: the next episode waits up "
                            "to %g s for it (on_monitor_loss=halt)", self.settings.run_id,
                            wait_s)
                said = True
            time.sleep(_POLL_S)
        # Its token is declared after its subscription; through a router the two may cross.
        self._bus().await_subscribers(self.keys.perceived_stream,
                                      max(_SAY_WAITING_S, wait_s - (time.monotonic() - start)))
        if said:
            log.warning("guard: the monitor of run %r is back after %.1f s",
                        self.settings.run_id, time.monotonic() - start)

    # -- publishing --------------------------------------------------------------------------
    def start_episode(self, observation: list[float], domain: str,
                      spaces: Spaces | None = None) -> int:
        """Publish an episode start (the perceived s_0) of env `domain` (its id) with `spaces`
        (a monitor of another env's partition refuses the run); returns the episode index.
        A lost monitor is waited for first (`await_monitor`)."""
        self.await_monitor()
        self.episode += 1
        self.step = 0
        self._bus().publish(self.keys.perceived_stream, EpisodeStart(
            run_id=self.settings.run_id, episode=self.episode, global_step=self.global_step,
            domain=domain[:64], observation=observation, policy=self.settings.policy,
            spaces=spaces, session=self.session))
        return self.episode

    def publish(self, s: list[float], a: int | list[float], s_next: list[float],
                r: float, terminated: bool, truncated: bool) -> int:
        """Publish the perceived transition of the current step; returns its global step."""
        if self.episode < 0:
            raise GuardError("start_episode() must come before the first transition")
        global_step = self.global_step
        self._send(encode(Transition(
            run_id=self.settings.run_id, episode=self.episode, step=self.step,
            global_step=global_step, s=s, a=a, s_next=s_next, r=r,
            terminated=terminated, truncated=truncated, session=self.session)), [global_step])
        self.step += 1
        self.global_step += 1
        return global_step

    def start_lanes(self, observations: dict[int, list[float]], domain: str,
                    spaces: Spaces | None = None) -> list[int]:
        """Publish an episode start (the perceived s_0) for each lane given; their episodes
        (after waiting for a lost monitor, as `start_episode`)."""
        self.await_monitor()
        episodes = []
        for lane, observation in observations.items():
            episode = self.lane_episode[lane] = self.lane_episode.get(lane, -1) + 1
            self.lane_step[lane] = 0
            self._bus().publish(self.keys.perceived_stream, EpisodeStart(
                run_id=self.settings.run_id, episode=episode, global_step=self.global_step,
                domain=domain[:64], observation=observation, lane=lane,
                policy=self.settings.policy, spaces=spaces, session=self.session))
            episodes.append(episode)
        return episodes

    def publish_block(self, lanes: list[int], s: list[list[float]], a: list[Any],
                      s_next: list[list[float]], r: list[float], terminated: list[bool],
                      truncated: list[bool]) -> list[int]:
        """Publish one `TransitionBlock`, a row per lane (each started with `start_lanes`);
        returns the rows' global steps (one counter over the run's rows)."""
        if not lanes:
            return []
        unstarted = [lane for lane in lanes if lane not in self.lane_episode]
        if unstarted:
            msg = f"start_lanes() must come before the first transition of lanes {unstarted}"
            raise GuardError(msg)
        first = self.global_step
        global_steps = list(range(first, first + len(lanes)))
        block = TransitionBlock.pack(
            self.settings.run_id, lane=lanes, episode=[self.lane_episode[i] for i in lanes],
            step=[self.lane_step[i] for i in lanes], global_step=global_steps, s=s,
            a=np.asarray(a, dtype=np.float64).reshape(len(lanes), -1), s_next=s_next, r=r,
            terminated=terminated, truncated=truncated, session=self.session)
        self._send(encode(block), global_steps)
        for lane in lanes:
            self.lane_step[lane] += 1
        self.global_step += len(lanes)
        return global_steps

    def publish_recovery(self, message: Recovery) -> None:
        """Say what the agent acted on instead of a flagged observation (or that it halted)."""
        self._bus().publish(self.keys.recovery("agent"), message)

    def _send(self, payload: bytes, global_steps: list[int]) -> None:
        """Publish a transition's (or block's) bytes; their digest awaits the verdicts."""
        self._bus().publish_raw(self.keys.perceived_stream, payload)
        judged = digest(payload)
        for g in global_steps:
            self._sent[g] = judged
        while len(self._sent) > _MAX_SENT:
            del self._sent[next(iter(self._sent))]

    # -- verdicts ----------------------------------------------------------------------------
    def _take(self, timeout_s: float) -> None:
        """Move at most one delivery from the inbox into the scores (or the monitor's errors)."""
        try:
            delivery = self._bus().inbox.get(timeout=timeout_s)
        except queue.Empty:
            return
        try:
            message = decode(delivery.payload)
        except ProtocolError as exc:
            log.warning("guard: undecodable message on %s: %s", delivery.key, exc)
            return
        if isinstance(message, Score | ScoreBlock) and message.session != self.session:
            self.foreign_scores += 1 if isinstance(message, Score) else message.rows
            return
        if isinstance(message, Score):
            self._keep(message)
        elif isinstance(message, ScoreBlock):
            for score in message.scores():
                self._keep(score)
        elif isinstance(message, ErrorReport):
            if self._reports_on_this_session(message):
                self.monitor_errors.append(message)
            else:
                self.foreign_errors += 1
                log.info("guard: a monitor report of another session of run %s: %s",
                         self.settings.run_id, message.error)

    def _keep(self, score: Score) -> None:
        """A score of this session is a step's verdict if it names the bytes sent for it."""
        g = score.global_step
        if g <= self._given_up or g in self.scores:
            return  # given up on, or the step's verdict is in already (never replaced)
        if score.digest is None or self._sent.get(g) != score.digest:
            self.mismatched_verdicts += 1
            log.warning("guard: a score of step %d names other bytes than those published "
                        "(%d such): ignored", g, self.mismatched_verdicts)
            return
        del self._sent[g]
        self.scores[g] = score

    def _reports_on_this_session(self, report: ErrorReport) -> bool:
        """A report names this session; or it names none (input it could not read, a lost
        sample, a monitor too old to know sessions) and is not older than this session,
        give or take `_REPORT_SLACK_S` of clock difference (a cache offers older ones)."""
        if report.session is not None:
            return report.session == self.session
        return report.timestamp >= self._opened_at - _REPORT_SLACK_S

    def poll(self) -> list[Score]:
        """Every score received so far and not yet taken, in step order (never blocks)."""
        while not self._bus().inbox.empty():
            self._take(0.0)
        taken = [self.scores.pop(g) for g in sorted(self.scores)]
        self._raise_monitor_errors()
        return taken

    def verdict(self, global_step: int, timeout_s: float | None = None) -> Score | None:
        """The score of `global_step`, waiting up to `timeout_s` (default: the settings').

        None when it does not come in time or the monitor's liveliness token is gone.
        """
        scores = self.verdicts([global_step], timeout_s)
        return None if scores is None else scores[0]

    def verdicts(self, global_steps: list[int], timeout_s: float | None = None
                 ) -> list[Score] | None:
        """The scores of all `global_steps` (a block's rows), as `verdict` waits for one."""
        wait_s = self.settings.score_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + wait_s
        while any(g not in self.scores for g in global_steps):
            self._raise_monitor_errors()
            if not self.monitor_alive or time.monotonic() > deadline:
                # Given up: these steps' scores, now or when late, are of no use any more.
                for g in global_steps:
                    self.scores.pop(g, None)
                    self._sent.pop(g, None)
                self._given_up = max(self._given_up, *global_steps)
                self._abandon(len(global_steps))
                return None
            self._take(_POLL_S)
        return [self.scores.pop(g) for g in global_steps]

    def _abandon(self, steps: int) -> None:
        """Given up on: a router outage may still hold these steps in our publisher's cache,
        to be recovered and scored as if live after it heals. A new publisher drops them."""
        self.abandoned += steps
        bus = self._bus()
        bus.release(self.keys.perceived_stream)
        bus.prepare(self.keys.perceived_stream)

    def monitor_loss_halts(self, global_step: int) -> bool:
        """Log a lost monitor at `global_step`; whether the fail-safe says to halt."""
        why = ("its liveliness token is gone" if not self.monitor_alive else
               f"no score within {self.settings.score_timeout_s} s")
        log.warning("guard: monitor lost at step %d (%s): %s", global_step, why,
                    self.settings.on_monitor_loss)
        return self.settings.on_monitor_loss == "halt"

    def _raise_monitor_errors(self) -> None:
        if self.monitor_errors:
            report = self.monitor_errors.pop(0)
            msg = f"the monitor rejected this run's stream: {report.error}"
            raise GuardError(msg)


def check_partition_spaces(partition: str | Path, env: Any) -> None:
    """Raise unless `env`'s spaces are those the partition was fitted on."""
    from rlguard.monitor.partition import Partition

    recorded = Partition.load(partition).meta.get(SPACES_KEY)
    if recorded is None:
        msg = f"{partition}: the partition records no spaces to check the env against"
        raise GuardError(msg)
    check_spaces(recorded, env, f"partition {partition}")


def _check_on_alarm(on_alarm: str, gate: bool, partition: str | Path | None,
                    observation_space: gym.Space[Any]) -> None:
    if on_alarm not in ON_ALARM:
        msg = f"on_alarm must be one of {', '.join(ON_ALARM)}, got {on_alarm!r}"
        raise GuardError(msg)
    if on_alarm != "recover":
        return
    if not gate:
        raise GuardError("on_alarm='recover' needs gate=True: it acts on each step's verdict")
    if partition is None:
        raise GuardError("on_alarm='recover' needs partition=: the monitor's partition file, "
                         "whose forward model reconstructs the flagged observations")
    if not isinstance(observation_space, gym.spaces.Box):
        raise GuardError("on_alarm='recover' needs a Box observation space")


def _recoverer(on_alarm: str, partition: str | Path | None, budget: PerturbationBudget | None,
               env_id: str) -> tuple[Reconstructor | None, str]:
    """The reconstruction `on_alarm` asks for (None for the others), and its partition's id."""
    if on_alarm != "recover" or partition is None:
        return None, ""
    from rlguard.monitor.partition import Partition

    try:
        loaded = Partition.load(partition)
        return reconstructor_for(loaded, budget, domain_of(env_id)), loaded.partition_id
    except RlguardError as exc:
        raise GuardError(str(exc)) from exc


def _acted_observation(space: gym.spaces.Box, step: RecoveryStep) -> Any:
    """The estimate as the env's observation (its shape and dtype)."""
    return np.asarray(step.estimate, dtype=space.dtype).reshape(space.shape)


def _check_scorer(score: Score, partition_id: str) -> None:
    """The forward model reconstructing must be the one of the partition judging."""
    if score.partition_id != partition_id:
        msg = (f"the monitor serves partition {score.partition_id}, the reconstruction was "
               f"given {partition_id}: recover with the monitor's own partition file")
        raise GuardError(msg)


def _recovery_report(step: RecoveryStep) -> dict[str, Any]:
    return {"source": step.source, "spread": step.spread, "open_loop": step.open_loop,
            "safe": step.safe, "estimate": step.estimate.tolist()}


class MonitoredEnv(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Any Box/Discrete-observation env with a Discrete or Box action, guarded by the monitor.

    `info["rlguard"]` of every step holds the score's fields (distance, threshold, alarm,
    rule, nearest cluster, ...) and `monitor_lost`. With `partition`, the env's spaces are
    checked against those the partition was fitted on before anything is published.

    `on_alarm="recover"` (with the monitor's `partition` file, and `budget`, the perturbation
    budget, unless the env is one of rlguard's domains): while the monitor flags the stream the
    agent is given a reconstructed observation (`rlguard.monitor.recovery`; `info["rlguard"]
    ["recovery"]` says how it was reached, and a `Recovery` goes on `recovery/agent`), and the
    observation itself again once the evidence clears; where the forward model's members
    disagree past the safe bound it truncates, as `truncate` would. An episode the monitor
    never flags is the unguarded one, bit for bit. `on_alarm=None` takes the settings' value.
    """

    def __init__(self, env: gym.Env[Any, Any], *, run_id: str | None = None,
                 connect: list[str] | None = None, on_alarm: OnAlarm | None = None,
                 gate: bool = True, partition: str | Path | None = None,
                 guard: Guard | None = None, budget: PerturbationBudget | None = None,
                 **options: Any) -> None:
        # Its arguments go into the env's spec, so `gym.make(env.spec)` (gymnasium's
        # check_env does) builds the same guarded env, with a guard of its own on the run.
        gym.utils.RecordConstructorArgs.__init__(
            self, run_id=run_id if guard is None else guard.settings.run_id, connect=connect,
            on_alarm=on_alarm, gate=gate, partition=partition, budget=budget,
            **(options if guard is None else {}))
        gym.Wrapper.__init__(self, env)
        if partition is not None:
            check_partition_spaces(partition, env)
        flat_observation(env.observation_space, env.observation_space.sample())
        action_value(env.action_space, env.action_space.sample())
        self.gate = gate
        self._domain = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
        self._owns_guard = guard is None  # a guard the caller gave stays the caller's to close
        self.guard = guard or Guard(run_id=run_id, connect=connect, **options)
        self.on_alarm: OnAlarm = on_alarm or self.guard.settings.on_alarm
        _check_on_alarm(self.on_alarm, gate, partition, env.observation_space)
        self.reconstructor, self._partition_id = _recoverer(self.on_alarm, partition, budget,
                                                            self._domain)
        self.guard.open()
        self._obs: list[float] = []
        self._alarmed = False
        self._spaces = Spaces.model_validate(describe_spaces(env))
        #: The monitor's caveat on this run's verdicts (e.g. a policy it was not fitted on).
        self.warning: str | None = None

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self.guard.poll()  # scores of the last episode are of no use any more
        self._obs = flat_observation(self.observation_space, obs).tolist()
        self._alarmed = False
        if self.reconstructor is not None:
            self.reconstructor.reset(self._obs)
        info["rlguard"] = {"episode": self.guard.start_episode(self._obs, self._domain,
                                                                  self._spaces)}
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        s_next = flat_observation(self.observation_space, obs).tolist()
        a = action_value(self.action_space, action)
        global_step = self.guard.publish(self._obs, a, s_next, float(reward), bool(terminated),
                                         bool(truncated))
        self._obs = s_next
        if self.gate:
            score = self.guard.verdict(global_step)
            scores = [] if score is None else [score]
            lost = score is None
        else:
            scores, lost = self.guard.poll(), False
        info["rlguard"], alarm = _report(scores, self.guard.episode, global_step, lost,
                                         run_level=False)
        # The monitor says its caveat on the run's first score; every later report repeats it.
        self.warning = next((s.warning for s in scores if s.warning), self.warning)
        if self.warning is not None:
            info["rlguard"]["warning"] = self.warning
        if lost and self.guard.monitor_loss_halts(global_step):
            truncated = True
        if self.reconstructor is not None:
            flagged = bool(scores) and scores[-1].alarm
            if scores:
                _check_scorer(scores[-1], self._partition_id)
            rec = self.reconstructor.step(a, s_next, flagged)
            if rec.source != "observed":
                self.guard.publish_recovery(recovery_message(
                    self.guard.settings.run_id, rec, np.asarray(s_next),
                    episode=self.guard.episode, step_index=self.guard.step - 1,
                    global_step=global_step, session=self.guard.session))
                info["rlguard"]["recovery"] = _recovery_report(rec)
                if rec.safe:
                    obs = _acted_observation(self.observation_space, rec)
                else:
                    log.warning("guard: the reconstruction is not safe at step %d (spread "
                                "%.3g): halting the episode", global_step, rec.spread)
                    truncated = True
        elif alarm is not None and not self._alarmed:
            self._alarmed = True
            truncated = _alarm_truncates(self.on_alarm, alarm) or truncated
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        if self._owns_guard:
            self.guard.close()
        super().close()


class MonitoredVectorEnv(gym.vector.VectorWrapper):
    """A vector env guarded as one run: each step publishes ONE `TransitionBlock`, a row per
    sub-env, and (gated) waits for its one `ScoreBlock`.

    Sub-env i is lane i of the run: its episodes are numbered on their own and the monitor
    keeps its detector state apart, so a row gets the verdict it would get alone. Needs the
    vector env's default autoreset mode (next step): the step after a sub-env's episode ends
    publishes that lane's new episode start (an `EpisodeStart` with its `lane`) and no row of
    it. `infos["rlguard"]` is one report per sub-env, as `MonitoredEnv`'s `info["rlguard"]`.
    An alarm under `on_alarm="truncate"` resets that sub-env only, at once (its `truncated` is
    True and its observation is the new episode's first); "raise" and "warn" and a lost
    monitor behave as in `MonitoredEnv`, a lost monitor under `on_monitor_loss="halt"`
    resetting every sub-env that had a row. Under "recover" each lane has its own
    reconstruction: a flagged row's sub-env is given the estimate (and resets where it is not
    safe), the others their observations.
    """

    def __init__(self, env: gym.vector.VectorEnv, *, run_id: str | None = None,
                 connect: list[str] | None = None, on_alarm: OnAlarm | None = None,
                 gate: bool = True, partition: str | Path | None = None,
                 guard: Guard | None = None, budget: PerturbationBudget | None = None,
                 **options: Any) -> None:
        super().__init__(env)
        mode = env.metadata.get("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP)
        if mode != gym.vector.AutoresetMode.NEXT_STEP:
            msg = f"MonitoredVectorEnv needs autoreset mode next-step, the env has {mode}"
            raise GuardError(msg)
        if partition is not None:
            check_partition_spaces(partition, _SingleSpaces(env))
        self.gate = gate
        self._domain = _vector_domain(env)
        self._owns_guard = guard is None  # a guard the caller gave stays the caller's to close
        self.guard = guard or Guard(run_id=run_id, connect=connect, **options)
        self.on_alarm: OnAlarm = on_alarm or self.guard.settings.on_alarm
        _check_on_alarm(self.on_alarm, gate, partition, env.single_observation_space)
        first, self._partition_id = _recoverer(self.on_alarm, partition, budget, self._domain)
        #: One reconstruction per lane (under `recover`).
        self.reconstructors = ([] if first is None else
                               [first, *(first.fresh() for _ in range(env.num_envs - 1))])
        self.guard.open()
        self._obs: list[list[float]] = []
        self._restart = np.zeros(env.num_envs, dtype=bool)
        self._alarmed = np.zeros(env.num_envs, dtype=bool)
        self._spaces = Spaces.model_validate(describe_spaces(_SingleSpaces(env)))

    def _flat(self, observations: Any, i: int) -> list[float]:
        return flat_observation(self.env.single_observation_space, observations[i]).tolist()

    def _start(self, lanes: list[int]) -> None:
        for i in lanes if self.reconstructors else ():
            self.reconstructors[i].reset(self._obs[i])
        self.guard.start_lanes({i: self._obs[i] for i in lanes}, self._domain, self._spaces)
        self._restart[lanes] = False
        self._alarmed[lanes] = False

    def reset(self, *, seed: int | list[int] | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, infos = self.env.reset(seed=seed, options=options)
        self.guard.poll()  # scores of the last episodes are of no use any more
        self._obs = [self._flat(obs, i) for i in range(self.num_envs)]
        self._start(list(range(self.num_envs)))
        infos["rlguard"] = [{"episode": self.guard.lane_episode[i]}
                            for i in range(self.num_envs)]
        return obs, infos

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        obs, rewards, terminated, truncated, infos = self.env.step(actions)
        terminated = np.array(terminated, dtype=bool)
        truncated = np.array(truncated, dtype=bool)
        s_next = [self._flat(obs, i) for i in range(self.num_envs)]
        restarted = np.flatnonzero(self._restart).tolist()  # reset by the vector env now
        lanes = np.flatnonzero(~self._restart).tolist()
        space = self.env.single_action_space
        s, self._obs = self._obs, s_next
        if restarted:
            self._start(restarted)
        global_steps = self.guard.publish_block(
            lanes, [s[i] for i in lanes], [action_value(space, actions[i]) for i in lanes],
            [s_next[i] for i in lanes], [float(rewards[i]) for i in lanes],
            terminated[lanes].tolist(), truncated[lanes].tolist())
        lost = False
        if not lanes:
            scores: list[Score] = []
        elif self.gate:
            got = self.guard.verdicts(global_steps)
            lost, scores = got is None, got or []
        else:
            scores = self.guard.poll()
        ending = np.logical_or(terminated, truncated)
        reports, to_reset = judge_lanes(self.guard, lanes, global_steps, scores, lost, ending,
                                        self._alarmed, self.on_alarm)
        estimates: dict[int, RecoveryStep] = {}  # lanes given a reconstruction
        for i, global_step in zip(lanes, global_steps, strict=True) if self.reconstructors \
                else ():
            rec = self._recover(i, [sc for sc in scores if sc.lane == i],
                                action_value(space, actions[i]), s_next[i], global_step)
            if rec is None:
                continue
            reports[i]["recovery"] = _recovery_report(rec)
            if rec.safe:
                estimates[i] = rec
            elif not ending[i]:
                to_reset = sorted({*to_reset, i})
        self._restart = np.logical_or(terminated, truncated)
        if to_reset:
            obs = self._restart_now(to_reset)
            truncated[to_reset] = True
        kept = {i: rec for i, rec in estimates.items() if i not in to_reset}
        if kept:
            obs = np.array(obs, copy=True)
            space_one = self.env.single_observation_space
            for i, rec in kept.items():
                obs[i] = _acted_observation(space_one, rec)
        infos["rlguard"] = reports
        return obs, rewards, terminated, truncated, infos

    def _recover(self, lane: int, scores: list[Score], action: int | list[float],
                 s_next: list[float], global_step: int) -> RecoveryStep | None:
        """Lane `lane`'s reconstruction step; the `RecoveryStep` when it is not the
        observation (published as a `Recovery`), else None."""
        if scores:
            _check_scorer(scores[-1], self._partition_id)
        rec = self.reconstructors[lane].step(action, s_next, any(sc.alarm for sc in scores))
        if rec.source == "observed":
            return None
        self.guard.publish_recovery(recovery_message(
            self.guard.settings.run_id, rec, np.asarray(s_next),
            episode=self.guard.lane_episode[lane], step_index=self.guard.lane_step[lane] - 1,
            global_step=global_step, lane=lane, session=self.guard.session))
        if not rec.safe:
            log.warning("guard: lane %d's reconstruction is not safe at step %d (spread %.3g):"
                        " resetting it", lane, global_step, rec.spread)
        return rec

    def _restart_now(self, lanes: list[int]) -> Any:
        """Reset these sub-envs now; their next episodes start on this step."""
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[lanes] = True
        obs, _ = self.env.reset(options={"reset_mask": mask})
        for i in lanes:
            self._obs[i] = self._flat(obs, i)
        self._start(lanes)
        return obs

    def close(self, **kwargs: Any) -> None:
        if self._owns_guard:
            self.guard.close()
        super().close(**kwargs)


def _vector_domain(env: gym.vector.VectorEnv) -> str:
    """The env id of a vector env, or of its first sub-env (a hand-built `SyncVectorEnv`)."""
    if env.spec is not None:
        return env.spec.id
    try:
        spec = env.get_attr("spec")[0]
    except (AttributeError, IndexError):
        spec = None
    return spec.id if spec is not None else type(env).__name__


class _SingleSpaces:
    """A vector env's single-env spaces, for the space check."""

    def __init__(self, env: gym.vector.VectorEnv) -> None:
        self.observation_space = env.single_observation_space
        self.action_space = env.single_action_space
