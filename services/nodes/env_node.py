"""The simulator node: steps the domain on executed actions and publishes true transitions."""

from __future__ import annotations

import logging
import math
import time
import uuid

import numpy as np

from rlguard.protocol import (
    Action,
    Control,
    EpisodeEnd,
    EpisodeStart,
    Keys,
    ProtocolError,
    Spaces,
    Transition,
)
from rlguard.protocol.codec import decode_as
from rlguard.services.bus import Bus, BusError, Delivery
from rlguard.services.nodes.base import Node
from rlguard.services.settings import EnvNodeSettings
from rlguard.simulators.domains import make_env
from rlguard.simulators.spaces import describe_spaces

log = logging.getLogger(__name__)


class EnvNode(Node):
    """Runs `settings.episodes` episodes; each step waits for the action of that exact step."""

    name = "env"

    def __init__(self, settings: EnvNodeSettings, bus: Bus) -> None:
        super().__init__(bus, settings.run_id, settings.idle_timeout_s)
        self.settings = settings
        self.keys = Keys(settings.run_id)
        self.env = make_env(settings.domain, seed=settings.seed)
        self.n_actions = int(self.env.action_space.n)  # type: ignore[attr-defined]
        #: Declared in every episode start: a monitor of another env's partition refuses it.
        self.spaces = Spaces.model_validate(describe_spaces(self.env))
        self.episode = 0
        self.step = 0
        self.global_step = 0
        #: This run of the env: its transitions carry it, the victim takes only verdicts
        #: echoing it (a long-lived monitor's cache holds an earlier run's under this run id).
        self.session = uuid.uuid4().hex
        self.episode_return = 0.0
        self.obs: np.ndarray = np.zeros(0)
        self.waiting_since = 0.0
        #: Paused by a `halt` without an episode (the victim lost its monitor): no new episode
        #: begins until `resume`.
        self.paused = False
        bus.prepare(self.keys.true_stream, self.keys.episode_end, self.keys.error(self.name))
        bus.subscribe(self.keys.executed_action, "action")
        bus.subscribe(self.keys.control("env"), "control")

    def start(self) -> None:
        self.bus.announce(self.run_id, self.name)
        missing = self.bus.await_nodes(
            self.run_id, self.settings.await_nodes, self.settings.await_timeout_s
        )
        if missing:
            msg = f"nodes {sorted(missing)} not alive after {self.settings.await_timeout_s} s"
            error = BusError(msg)
            self.report_error("start", self.keys.control("env"), error)
            raise error
        self._begin_episode()

    def _begin_episode(self) -> None:
        self.obs, _ = self.env.reset(seed=self.settings.seed + self.episode)
        self.step = 0
        self.episode_return = 0.0
        self.waiting_since = time.monotonic()
        self.publish(
            self.keys.true_stream,
            EpisodeStart(
                run_id=self.run_id,
                episode=self.episode,
                global_step=self.global_step,
                domain=self.settings.domain,
                observation=np.asarray(self.obs, dtype=np.float64).tolist(),
                spaces=self.spaces,
                session=self.session,
            ),
        )

    def _end_episode(self, outcome: str) -> None:
        self.publish(
            self.keys.episode_end,
            EpisodeEnd(
                run_id=self.run_id,
                episode=self.episode,
                steps=self.step,
                global_step=self.global_step,
                episode_return=self.episode_return,
                outcome=outcome,  # type: ignore[arg-type]
            ),
        )
        self.episode += 1
        if self.episode >= self.settings.episodes:
            self.finished = True
        elif not self.paused:
            self._begin_episode()

    def handle(self, delivery: Delivery) -> None:
        if delivery.channel == "control":
            control = self.control_of(delivery)
            if control is not None:
                self._on_control(control)
        else:
            self._on_action(decode_as(delivery.payload, Action))

    def _on_control(self, control: Control) -> None:
        if control.command == "stop":
            self.finished = True
        elif control.command == "halt" and control.episode in (None, self.episode):
            if self.paused:
                return
            self.paused = control.episode is None
            log.info("env: episode %d halted at step %d (%s)%s", self.episode, self.step,
                     control.reason, "; paused until resume" if self.paused else "")
            self._end_episode("halted")
        elif control.command == "resume" and self.paused:
            log.info("env: resumed at episode %d", self.episode)
            self.paused = False
            if not self.finished:
                self._begin_episode()

    def _on_action(self, action: Action) -> None:
        if (action.episode, action.step) != (self.episode, self.step):
            msg = (f"action for episode {action.episode} step {action.step}, "
                   f"expected episode {self.episode} step {self.step}")
            raise ProtocolError(msg)
        if action.action >= self.n_actions:
            msg = f"action {action.action} outside 0..{self.n_actions - 1}"
            raise ProtocolError(msg)
        s = np.asarray(self.obs, dtype=np.float64)
        self.obs, reward, terminated, truncated, _ = self.env.step(action.action)
        self.episode_return += float(reward)
        s_next = np.asarray(self.obs, dtype=np.float64)
        fields = {"run_id": self.run_id, "episode": self.episode, "step": self.step,
                  "global_step": self.global_step, "s": s.tolist(), "a": action.action,
                  "s_next": s_next.tolist(), "r": float(reward),
                  "terminated": bool(terminated), "truncated": bool(truncated),
                  "session": self.session}
        if np.isfinite(s_next).all() and math.isfinite(fields["r"]):
            # Every field valid by construction (the states of one env, finite): encoded
            # without building the model (`publish_fields`, the same bytes).
            self.publish_fields(self.keys.true_stream, Transition, **fields)
        else:  # the model refuses it, and the loop reports why
            self.publish(self.keys.true_stream, Transition(**fields))
        self.step += 1
        self.global_step += 1
        self.waiting_since = time.monotonic()
        if terminated or truncated:
            self._end_episode("terminated" if terminated else "truncated")

    def stop(self) -> None:
        self.env.close()

    def on_tick(self) -> None:
        if self.finished or self.paused:
            return
        if time.monotonic() - self.waiting_since > self.settings.action_timeout_s:
            msg = (f"no action for episode {self.episode} step {self.step} "
                   f"within {self.settings.action_timeout_s} s; ending the episode")
            self.waiting_since = time.monotonic()
            self._end_episode("halted")
            raise ProtocolError(msg)
