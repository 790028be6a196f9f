"""The victim agent: acts on perceived observations; on an alarm it stops and halts the episode
(`on_alarm=halt`), or acts on a reconstruction while the stream is flagged (`recover`: the
forward model of the monitor's partition file, `monitor.recovery`; each such step is published
as a `Recovery` on `recovery/victim`), or acts on the observation anyway (`continue`).

With `gate_on_monitor`, the victim acts on a transition's s' only after the monitor has scored
that transition: the monitor is inside the loop, and an alarm stops the very next action.

The fail-safe latches: the victim watches the liveliness token of the monitors of its run
(`alive/monitor/<partition_id>`). While none of the trusted partition is alive, it is
`unguarded`: with `on_monitor_loss=halt` it suspends the agent and pauses the env (a `halt`
without an episode) until such a monitor is back, then resumes both by itself; with `continue`
it acts unguarded and logs it once per episode. Each change is published as a `NodeState` on
`state/victim`. Scores and alarms of any other partition are rejected, counted and reported.

A verdict is bound to the transition it judged (`Score.digest`, the digest of the bytes the
monitor scored): the victim acts on a transition only after a score naming its own bytes, so
a second transition for the same step cannot borrow the first one's verdict. A second
transition for a step (the global step does not grow) is refused and counted, never replaces
the first; a transition whose body contradicts its key (another run id, an action the domain
does not have) is never acted on. Scores that come before their transition are kept, at most
`MAX_EARLY_VERDICTS`. An alarm halts only if it is fresh and of the session acted on.

Ungated (`--no-gate`), the victim acts at once but holds the next action while
`max_unscored` actions still wait for their verdict: a frozen monitor costs at most that many.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace

import numpy as np

from rlguard.protocol import (
    Action,
    Alarm,
    Control,
    EpisodeStart,
    Keys,
    NodeState,
    ProtocolError,
    Score,
    Transition,
)
from rlguard.protocol.codec import decode_as, digest
from rlguard.protocol.pool import MonitorWatch, parse_monitor_token
from rlguard.services.bus import Bus, Delivery
from rlguard.services.metrics import VictimMetrics
from rlguard.services.nodes.base import Node, decode_stream
from rlguard.services.recovery import reconstructor_for, recovery_message
from rlguard.services.settings import VictimNodeSettings
from rlguard.simulators.domains import get_domain

log = logging.getLogger(__name__)
#: Scores kept for transitions not seen yet (a score may overtake its transition).
MAX_EARLY_VERDICTS = 64


@dataclass(frozen=True)
class _PendingStep:
    episode: int
    next_step: int
    observation: np.ndarray
    deadline: float
    #: The session of the transition waited on: only a score echoing it is its verdict.
    session: str | None
    #: The digest of the transition's bytes: only a score naming it is its verdict.
    digest: str
    global_step: int
    #: The transition's action (what the reconstruction steps with).
    action: int | list[float] = 0
    #: The policy's action on `observation`, chosen while the monitor scores the transition
    #: (sent only after a clean verdict): off the loop's path from verdict to action.
    chosen: int | None = None


class VictimNode(Node):
    """Chooses greedy actions from perceived observations, unless halted or unguarded."""

    name = "victim"

    def __init__(self, settings: VictimNodeSettings, bus: Bus) -> None:
        super().__init__(bus, settings.run_id, settings.idle_timeout_s)
        self.settings = settings
        self.keys = Keys(settings.run_id)
        self.spec = get_domain(settings.domain)
        from rlguard.simulators.victims import load_victim  # torch loads with a victim only

        self.victim = load_victim(settings.domain, settings.checkpoint)
        self.episode = -1
        self.halted = False  # this episode: stopped by an alarm or a halt
        self.suspended = False  # the whole agent: halted by an operator until `resume`
        self.waiting_start: EpisodeStart | None = None  # an episode start seen while not acting
        self.pending: dict[int, _PendingStep] = {}  # global_step -> step waiting for its score
        #: Scores that arrived before their transition, by (global step, digest): a score
        #: of other bytes for the same step (an earlier session's) does not displace it.
        self.early_scores: dict[tuple[int, str | None], Score] = {}
        #: The partition whose verdicts are trusted (pinned by the first monitor if not set).
        self.trusted_partition = settings.expected_partition_id
        #: `on_alarm=recover`: the reconstruction, with the forward model of the monitor's
        #: partition file, whose verdicts alone are then trusted.
        self.reconstructor = None
        self.recovered_steps = 0
        if settings.on_alarm == "recover" and settings.partition is not None:
            from rlguard.monitor.partition import Partition

            partition = Partition.load(settings.partition)
            if self.trusted_partition not in (None, partition.partition_id):
                msg = (f"--partition {settings.partition} is {partition.partition_id}, not the "
                       f"expected partition {self.trusted_partition}")
                raise ProtocolError(msg)
            self.trusted_partition = partition.partition_id
            self.reconstructor = reconstructor_for(partition, None, settings.domain)
        self.monitors: set[str] = set()  # liveliness keys of the trusted monitors alive now
        #: The trusted monitors' tokens: which pool member owns this run (one function).
        self.watch = MonitorWatch(settings.run_id)
        self.env_paused = False  # this victim paused the env when its monitor went
        self.rejected_verdicts = 0
        self.foreign_scores = 0  # scores of another session of this run id: not verdicts
        #: The last global step seen in this episode: a transition must come after it.
        self.last_global_step = -1
        #: The session of the transitions acted on (an alarm must name it).
        self.session: str | None = None
        self.refused_transitions = 0  # a second one for a step, or a body against its key
        self.mismatched_verdicts = 0  # scores naming other bytes than the step's transition
        self.dropped_early = 0  # scores before their transition beyond MAX_EARLY_VERDICTS
        self.stale_alarms = 0  # of another session, or stamped too long ago
        #: Ungated: global step -> (digest, deadline) of actions taken before their verdict,
        #: and the step held while `max_unscored` of them wait.
        self.unscored: dict[int, tuple[str, float]] = {}
        self.held: _PendingStep | None = None
        self.warned_episode = -1  # the last episode logged as acting unguarded
        bus.prepare(self.keys.action, self.keys.control("env"), self.keys.state(self.name),
                    self.keys.error(self.name), self.keys.recovery(self.name))
        bus.subscribe(self.keys.perceived_stream, "stream")
        bus.subscribe(self.keys.score, "score")
        bus.subscribe(self.keys.alarm, "alarm")
        bus.subscribe(self.keys.control("victim"), "control")
        bus.watch_liveliness(self.keys.alive_monitors, "monitor")
        self.victim_metrics: VictimMetrics | None = None
        if settings.metrics_port is not None:
            self.victim_metrics = VictimMetrics()
            self.serve_metrics(self.victim_metrics, settings.metrics_port,
                               settings.metrics_address)

    @property
    def guarded(self) -> bool:
        return bool(self.monitors)

    @property
    def owner(self) -> str | None:
        """`<pool>/<member>` scoring this run, if a pool serves it."""
        return self.watch.owner(self.trusted_partition)

    def start(self) -> None:
        self._publish_state("no monitor seen yet")
        self.bus.announce(self.run_id, self.name)

    def describe(self) -> str:
        served = self.metrics_url()
        return (f"victim node: run {self.run_id}, domain {self.settings.domain}, gate "
                f"{self.settings.gate_on_monitor}, on monitor loss "
                f"{self.settings.on_monitor_loss}" + (f", metrics {served}" if served else ""))

    def stop(self) -> None:
        if self.rejected_verdicts:
            log.warning("victim: rejected %d verdicts of partitions other than %s",
                        self.rejected_verdicts, self.trusted_partition)
        if self.foreign_scores:
            log.info("victim: ignored %d scores of earlier sessions of run %s",
                     self.foreign_scores, self.run_id)
        if self.recovered_steps:
            log.info("victim: acted on %d reconstructed observations", self.recovered_steps)

    def _acting(self) -> bool:
        if self.suspended:
            return False
        return self.guarded or self.settings.on_monitor_loss == "continue"

    def _publish_state(self, reason: str) -> None:
        if self.victim_metrics is not None:
            self.victim_metrics.guarded.set(int(self.guarded))
        self.publish(self.keys.state(self.name), NodeState(
            run_id=self.run_id, node=self.name,
            state="guarded" if self.guarded else "unguarded", acting=self._acting(),
            partition_id=self.trusted_partition, rejected_verdicts=self.rejected_verdicts,
            reason=reason[:512], owner=self.owner))

    def handle(self, delivery: Delivery) -> None:
        match delivery.channel:
            case "stream":
                message = decode_stream(delivery.payload, self.spec.state_dim)
                if message.run_id != self.run_id:
                    self.refused_transitions += 1
                    msg = (f"{message.kind} of run {message.run_id!r} on run "
                           f"{self.run_id!r}'s key: not acted on")
                    raise ProtocolError(msg)
                if isinstance(message, EpisodeStart):
                    self._on_start(message)
                else:
                    self._on_transition(message, digest(delivery.payload))
            case "score":
                score = decode_as(delivery.payload, Score)
                self._check_verdict(score.partition_id)
                self._on_score(score)
            case "alarm":
                alarm = decode_as(delivery.payload, Alarm)
                self._check_verdict(alarm.partition_id)
                self._check_fresh(alarm)
                if alarm.episode == self.episode and self.settings.on_alarm == "halt":
                    value = alarm.distance if alarm.statistic is None else alarm.statistic
                    self._halt(f"alarm at step {alarm.step}: {value:.4g} "
                               f"> {alarm.threshold:.4g} ({alarm.rule})", "alarm")
            case "monitor":
                self._on_monitor(delivery.key, gone=delivery.gone)
            case _:
                control = self.control_of(delivery)
                if control is not None:
                    self._on_control(control)

    def _check_verdict(self, partition_id: str) -> None:
        """A verdict counts only if it comes from the trusted partition."""
        if partition_id == self.trusted_partition:
            return
        self.rejected_verdicts += 1
        trusted = self.trusted_partition or "none yet"
        msg = (f"verdict of partition {partition_id!r} rejected (trusted: {trusted}; "
               f"{self.rejected_verdicts} rejected)")
        raise ProtocolError(msg)

    def _check_fresh(self, alarm: Alarm) -> None:
        """An alarm counts only if it is of the session acted on and not stamped long ago
        (before this node started, or more than `alarm_max_age_s` before now)."""
        age = time.time() - alarm.timestamp
        if alarm.session == self.session and alarm.timestamp >= self.started_at and \
                age <= self.settings.alarm_max_age_s:
            return
        self.stale_alarms += 1
        msg = (f"stale alarm ignored (session {alarm.session}, acting on {self.session}; "
               f"{age:.1f} s old; {self.stale_alarms} ignored)")
        raise ProtocolError(msg)

    def _on_monitor(self, key: str, *, gone: bool) -> None:
        token = parse_monitor_token(key)
        partition_id = token.partition_id
        was_guarded, was_owner = self.guarded, self.owner
        if gone:
            self.monitors.discard(key)
            self.watch.remove(key)
        elif self.trusted_partition is None:
            self.trusted_partition = partition_id
            log.info("victim: trusting the verdicts of partition %s", partition_id)
            self.monitors.add(key)
            self.watch.put(token)
        elif partition_id == self.trusted_partition:
            self.monitors.add(key)
            self.watch.put(token)
        else:
            msg = (f"a monitor of partition {partition_id!r} is alive, but the victim trusts "
                   f"{self.trusted_partition!r}: it does not guard this agent")
            raise ProtocolError(msg)
        if was_guarded and not self.guarded:
            self._on_unguarded()
        elif self.guarded and not was_guarded:
            self._on_guarded()
        elif self.guarded and self.owner != was_owner:
            # The pool re-dealt the run: the new owner scores it from the first step its
            # predecessor did not, so the steps waiting for a verdict stay waiting.
            log.info("victim: run %s now owned by %s (was %s)", self.run_id, self.owner,
                     was_owner)
            self._publish_state(f"owner {was_owner} of the run gone: {self.owner} takes it "
                                "over" if gone else f"{self.owner} takes the run over from "
                                f"{was_owner}")

    def _on_unguarded(self) -> None:
        reason = f"monitor of partition {self.trusted_partition} lost"
        self._publish_state(reason)
        if self.settings.on_monitor_loss == "continue":
            self._warn_unguarded(self.episode)
            pending = sorted(self.pending.items())
            self.pending.clear()
            self.unscored.clear()
            if self.held is not None:
                pending.append((self.held.global_step, self.held))
                self.held = None
            for _, step in pending:
                self._act(step.episode, step.next_step, step.observation)
            return
        log.warning("victim: %s: agent suspended, env paused until it is back", reason)
        if self.victim_metrics is not None:
            self.victim_metrics.suspensions.labels("monitor_lost").inc()
        self.pending.clear()
        self.held = None
        self.halted = True
        self.env_paused = True
        self.publish(self.keys.control("env"),
                     Control(run_id=self.run_id, command="halt", reason=reason))

    def _on_guarded(self) -> None:
        self._publish_state(f"monitor of partition {self.trusted_partition} alive")
        if self.env_paused:
            self.env_paused = False
            log.info("victim: monitor back: resuming the env")
            self.publish(self.keys.control("env"), Control(run_id=self.run_id, command="resume"))
        self._take_waiting_start()

    def _take_waiting_start(self) -> None:
        start, self.waiting_start = self.waiting_start, None
        if start is not None:
            self._on_start(start)

    def _warn_unguarded(self, episode: int) -> None:
        if episode != self.warned_episode:
            self.warned_episode = episode
            log.warning("victim: ACTING UNGUARDED in episode %d: no monitor of partition %s "
                        "is alive (--on-monitor-loss continue)", episode, self.trusted_partition)

    def _act(self, episode: int, step: int, observation: np.ndarray,
             chosen: int | None = None) -> None:
        """Send the policy's action on `observation` (`chosen`: already computed on it)."""
        action = self.victim.act(observation) if chosen is None else chosen
        # Counts this node took from validated messages and the policy's argmax: valid, so
        # encoded without building the model (`publish_fields`, the same bytes).
        self.publish_fields(self.keys.action, Action, run_id=self.run_id, episode=episode,
                            step=step, action=int(action))

    def _on_start(self, start: EpisodeStart) -> None:
        if start.episode <= self.episode:
            self.refused_transitions += 1
            msg = (f"episode start of episode {start.episode} while in episode {self.episode}:"
                   " episodes only move forward")
            raise ProtocolError(msg)
        if not self._acting():
            self.waiting_start = start
            return
        self.episode = start.episode
        self.halted = False
        self.pending.clear()
        self.held = None
        self.last_global_step = start.global_step - 1
        self.early_scores = {key: s for key, s in self.early_scores.items()
                             if key[0] >= start.global_step}
        if not self.guarded:
            self._warn_unguarded(start.episode)
        observation = np.asarray(start.observation, dtype=np.float64)
        if self.reconstructor is not None:
            self.reconstructor.reset(observation)
        self._act(start.episode, 0, observation)

    def _refuse(self, why: str) -> None:
        self.refused_transitions += 1
        msg = f"{why}: not acted on ({self.refused_transitions} refused)"
        raise ProtocolError(msg)

    def _on_transition(self, transition: Transition, judged: str) -> None:
        if not isinstance(transition.a, int) or transition.a >= self.spec.n_actions:
            self._refuse(f"transition {transition.global_step} carries the action "
                         f"{transition.a!r}, the domain has {self.spec.n_actions} actions")
        if transition.episode != self.episode or self.halted or not self._acting():
            return
        if transition.global_step <= self.last_global_step:
            self._refuse(f"a second transition for step {transition.global_step} (the last "
                         f"was {self.last_global_step})")
        self.last_global_step = transition.global_step
        self.session = transition.session
        if transition.terminated or transition.truncated:
            return  # the env ends the episode; nothing to act on
        observation = np.asarray(transition.s_next, dtype=np.float64)
        if not self.guarded:
            self._act_observed(transition.episode, transition.step + 1, observation,
                               transition.a)
            return
        pending = _PendingStep(
            transition.episode,
            transition.step + 1,
            observation,
            time.monotonic() + self.settings.monitor_timeout_s,
            transition.session,
            judged,
            transition.global_step,
            transition.a,
        )
        if not self.settings.gate_on_monitor:
            self._act_ungated(pending)
            return
        if self.reconstructor is None:  # else what is acted on depends on the verdict
            pending = replace(pending, chosen=int(self.victim.act(observation)))
        score = self.early_scores.pop((transition.global_step, judged), None)
        self.pending[transition.global_step] = pending
        if score is not None:
            self._on_score(score)

    def _act_ungated(self, step: _PendingStep) -> None:
        """Act now, unless `max_unscored` actions already wait for their verdicts."""
        if len(self.unscored) >= self.settings.max_unscored:
            if self.held is not None:  # the env waits for the held step's action
                self._refuse(f"a second transition while step {self.held.global_step} "
                             "waits for a verdict")
            self.held = step
            return
        self.unscored[step.global_step] = (step.digest, step.deadline)
        self._act_observed(step.episode, step.next_step, step.observation, step.action)

    def _on_score(self, score: Score) -> None:
        if not self.settings.gate_on_monitor:
            self._on_ungated_score(score)
            return
        pending = self.pending.get(score.global_step)
        if pending is not None and score.session != pending.session:
            self.foreign_scores += 1  # an earlier session's, from a publisher's cache
            return
        if pending is None:
            if score.episode == self.episode and not self.halted and \
                    score.global_step > self.last_global_step:
                self._keep_early(score)
            return
        if score.digest != pending.digest:
            self.mismatched_verdicts += 1
            msg = (f"score of step {score.global_step} names other bytes than its transition "
                   f"({self.mismatched_verdicts} mismatched): still waiting")
            raise ProtocolError(msg)
        del self.pending[score.global_step]
        self._resolve(pending, score)

    def _keep_early(self, score: Score) -> None:
        key = (score.global_step, score.digest)
        if key not in self.early_scores and len(self.early_scores) >= MAX_EARLY_VERDICTS:
            self.dropped_early += 1
            msg = (f"score of step {score.global_step} before its transition, beyond "
                   f"{MAX_EARLY_VERDICTS} kept: dropped ({self.dropped_early} so far)")
            raise ProtocolError(msg)
        self.early_scores.setdefault(key, score)  # the first is kept, never overwritten

    def _on_ungated_score(self, score: Score) -> None:
        entry = self.unscored.get(score.global_step)
        if entry is None or entry[0] != score.digest:
            return  # not an action taken unscored (a held step's verdict comes after it)
        del self.unscored[score.global_step]
        if score.alarm and score.episode == self.episode and self.settings.on_alarm != "continue":
            value = score.distance if score.statistic is None else score.statistic
            self._halt(f"score at step {score.step}: {value:.4g} "  # acted on: too late to recover
                       f"> {score.threshold:.4g} ({score.rule})", "alarm")
        self._release_held()

    def _release_held(self) -> None:
        held, self.held = self.held, None
        if held is not None and not self.halted and held.episode == self.episode:
            self._act_ungated(held)

    def _resolve(self, pending: _PendingStep, score: Score) -> None:
        if self.halted or pending.episode != self.episode:
            return
        if not score.alarm:
            if self.reconstructor is not None:
                self._act_tracked(pending)
                return
            self._act_observed(pending.episode, pending.next_step, pending.observation,
                               pending.action, pending.chosen)
            return
        value = score.distance if score.statistic is None else score.statistic
        why = f"score at step {score.step}: {value:.4g} > {score.threshold:.4g} ({score.rule})"
        if self.settings.on_alarm == "continue":
            log.info("victim: %s; acting on the observation (--on-alarm continue)", why)
            self._act(pending.episode, pending.next_step, pending.observation, pending.chosen)
        elif self.reconstructor is not None:
            self._act_recovered(pending, why)
        else:
            self._halt(why, "alarm")

    def _act_observed(self, episode: int, step: int, observation: np.ndarray,
                      action: int | list[float], chosen: int | None = None) -> None:
        """Act on the observation as it came (the reconstruction follows it unflagged)."""
        if self.reconstructor is not None:
            self.reconstructor.step(action, observation, False)
        self._act(episode, step, observation, chosen)

    def _act_tracked(self, pending: _PendingStep) -> None:
        """An unflagged step: the observation as it came, unless the reconstruction still
        tracks an attack it found and the observation does not explain itself yet."""
        assert self.reconstructor is not None
        rec = self.reconstructor.step(pending.action, pending.observation, False)
        if rec.source == "observed":
            self._act(pending.episode, pending.next_step, pending.observation)
            return
        self.publish(self.keys.recovery(self.name), recovery_message(
            self.run_id, rec, pending.observation, episode=pending.episode,
            step_index=pending.next_step - 1, global_step=pending.global_step,
            session=pending.session))
        self.recovered_steps += 1
        self._act(pending.episode, pending.next_step, rec.estimate)

    def _act_recovered(self, pending: _PendingStep, why: str) -> None:
        """Act on the reconstruction of a flagged observation, or halt where it is not safe."""
        assert self.reconstructor is not None
        rec = self.reconstructor.step(pending.action, pending.observation, True)
        self.publish(self.keys.recovery(self.name), recovery_message(
            self.run_id, rec, pending.observation, episode=pending.episode,
            step_index=pending.next_step - 1, global_step=pending.global_step,
            session=pending.session))
        if not rec.safe:
            self._halt(f"{why}; the reconstruction is not safe (spread {rec.spread:.3g})",
                       "alarm")
            return
        self.recovered_steps += 1
        self._act(pending.episode, pending.next_step, rec.estimate)

    def _halt(self, reason: str, cause: str) -> None:
        if self.halted:
            return
        if self.victim_metrics is not None:
            self.victim_metrics.halts.labels(cause).inc()
        self.halted = True
        self.pending.clear()
        self.held = None
        log.info("victim: halting episode %d: %s", self.episode, reason)
        self.publish(
            self.keys.control("env"),
            Control(run_id=self.run_id, command="halt", episode=self.episode, reason=reason),
        )

    def _on_control(self, control: Control) -> None:
        """`halt` with an episode halts that episode; without one, the agent until `resume`."""
        if control.command == "halt":
            if control.episode is None:
                if not self.suspended and self.victim_metrics is not None:
                    self.victim_metrics.suspensions.labels("operator").inc()
                self.suspended = True
            if control.episode in (None, self.episode):
                self._halt(control.reason or "halt requested", "operator")
        elif control.command == "resume":
            self.suspended = False
            if self._acting():
                self._take_waiting_start()
        elif control.command == "stop":
            self.finished = True

    def on_tick(self) -> None:
        now = time.monotonic()
        expired = [g for g, p in self.pending.items() if p.deadline < now]
        for global_step in expired:
            pending = self.pending.pop(global_step, None)
            if pending is None:
                break  # a halt below cleared the rest
            if self.settings.on_monitor_timeout == "act":
                self._act_observed(pending.episode, pending.next_step, pending.observation,
                                   pending.action, pending.chosen)
            else:
                self._halt(f"no score for step {global_step} within "
                           f"{self.settings.monitor_timeout_s} s", "monitor_timeout")
        late = [g for g, (_, deadline) in self.unscored.items() if deadline < now]
        for global_step in late:  # ungated: an action whose verdict did not come in time
            del self.unscored[global_step]
            if self.settings.on_monitor_timeout == "halt":
                self._halt(f"no score for step {global_step} within "
                           f"{self.settings.monitor_timeout_s} s", "monitor_timeout")
        if late:
            self._release_held()
        if expired or late:
            msg = f"monitor did not score steps {sorted(expired + late)} in time"
            raise ProtocolError(msg)
