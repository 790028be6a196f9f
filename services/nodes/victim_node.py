"""The victim agent: acts on perceived observations; on an alarm it stops and halts the episode.

With `gate_on_monitor`, the victim acts on a transition's s' only after the monitor has scored
that transition: the monitor is inside the loop, and an alarm stops the very next action.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from protocol import (
    Action,
    Alarm,
    Control,
    EpisodeStart,
    Keys,
    ProtocolError,
    Score,
    Transition,
)
from protocol.codec import decode_as
from services.bus import Bus, Delivery
from services.nodes.base import Node, decode_stream
from services.settings import VictimNodeSettings
from simulators.domains import get_domain
from simulators.victims import load_victim

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class _PendingStep:
    episode: int
    next_step: int
    observation: np.ndarray
    deadline: float


class VictimNode(Node):
    """Chooses greedy actions from perceived observations, unless halted."""

    name = "victim"

    def __init__(self, settings: VictimNodeSettings, bus: Bus) -> None:
        super().__init__(bus, settings.run_id, settings.idle_timeout_s)
        self.settings = settings
        self.keys = Keys(settings.run_id)
        self.spec = get_domain(settings.domain)
        self.victim = load_victim(settings.domain, settings.checkpoint)
        self.episode = -1
        self.halted = False  # this episode: stopped by an alarm or a halt
        self.suspended = False  # the whole agent: halted by an operator until `resume`
        self.waiting_start: EpisodeStart | None = None  # an episode start seen while suspended
        self.pending: dict[int, _PendingStep] = {}  # global_step -> step waiting for its score
        self.early_scores: dict[int, Score] = {}  # scores that arrived before their transition
        bus.subscribe(self.keys.perceived_stream, "stream")
        bus.subscribe(self.keys.score, "score")
        bus.subscribe(self.keys.alarm, "alarm")
        bus.subscribe(self.keys.control("victim"), "control")

    def start(self) -> None:
        self.bus.announce(self.run_id, self.name)

    def handle(self, delivery: Delivery) -> None:
        match delivery.channel:
            case "stream":
                message = decode_stream(delivery.payload, self.spec.state_dim)
                if isinstance(message, EpisodeStart):
                    self._on_start(message)
                else:
                    self._on_transition(message)
            case "score":
                self._on_score(decode_as(delivery.payload, Score))
            case "alarm":
                alarm = decode_as(delivery.payload, Alarm)
                if alarm.episode == self.episode:
                    value = alarm.distance if alarm.statistic is None else alarm.statistic
                    self._halt(f"alarm at step {alarm.step}: {value:.4g} "
                               f"> {alarm.threshold:.4g} ({alarm.rule})")
            case _:
                self._on_control(decode_as(delivery.payload, Control))

    def _act(self, episode: int, step: int, observation: np.ndarray) -> None:
        action = self.victim.act(observation)
        self.publish(
            self.keys.action,
            Action(run_id=self.run_id, episode=episode, step=step, action=int(action)),
        )

    def _on_start(self, start: EpisodeStart) -> None:
        if self.suspended:
            self.waiting_start = start
            return
        self.episode = start.episode
        self.halted = False
        self.pending.clear()
        self.early_scores = {g: s for g, s in self.early_scores.items() if g >= start.global_step}
        self._act(start.episode, 0, np.asarray(start.observation, dtype=np.float64))

    def _on_transition(self, transition: Transition) -> None:
        if transition.episode != self.episode or self.halted:
            return
        if transition.terminated or transition.truncated:
            return  # the env ends the episode; nothing to act on
        observation = np.asarray(transition.s_next, dtype=np.float64)
        if not self.settings.gate_on_monitor:
            self._act(transition.episode, transition.step + 1, observation)
            return
        pending = _PendingStep(
            transition.episode,
            transition.step + 1,
            observation,
            time.monotonic() + self.settings.monitor_timeout_s,
        )
        score = self.early_scores.pop(transition.global_step, None)
        if score is None:
            self.pending[transition.global_step] = pending
        else:
            self._resolve(pending, score)

    def _on_score(self, score: Score) -> None:
        pending = self.pending.pop(score.global_step, None)
        if pending is None:
            if score.episode == self.episode and not self.halted:
                self.early_scores[score.global_step] = score
            return
        self._resolve(pending, score)

    def _resolve(self, pending: _PendingStep, score: Score) -> None:
        if self.halted or pending.episode != self.episode:
            return
        if score.alarm:
            value = score.distance if score.statistic is None else score.statistic
            self._halt(f"score at step {score.step}: {value:.4g} "
                       f"> {score.threshold:.4g} ({score.rule})")
        else:
            self._act(pending.episode, pending.next_step, pending.observation)

    def _halt(self, reason: str) -> None:
        if self.halted:
            return
        self.halted = True
        self.pending.clear()
        log.info("victim: halting episode %d: %s", self.episode, reason)
        self.publish(
            self.keys.control("env"),
            Control(run_id=self.run_id, command="halt", episode=self.episode, reason=reason),
        )

    def _on_control(self, control: Control) -> None:
        """`halt` with an episode halts that episode; without one, the agent until `resume`."""
        if control.command == "halt":
            if control.episode is None:
                self.suspended = True
            if control.episode in (None, self.episode):
                self._halt(control.reason or "halt requested")
        elif control.command == "resume":
            self.suspended = False
            start, self.waiting_start = self.waiting_start, None
            if start is not None:
                self._on_start(start)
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
                self._act(pending.episode, pending.next_step, pending.observation)
            else:
                self._halt(f"no score for step {global_step} within "
                           f"{self.settings.monitor_timeout_s} s")
        if expired:
            msg = f"monitor did not score steps {expired} in time"
            raise ProtocolError(msg)
