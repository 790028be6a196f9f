"""Guard your own agent: publish its perceived transitions to the monitor and act on verdicts.

`Guard` is the session: it publishes episode starts and transitions on the run's perceived
stream (the key the proxy uses, so order is kept) and returns the monitor's `Score`s, blocking
or not. `MonitoredEnv` wraps any gymnasium env with Box or Discrete spaces: each step publishes
the transition the agent perceives and, when gated, waits for its score; an alarm ends the
episode (`truncated=True`), raises `AttackDetected` or only warns.

The fail-safe watches the monitor's liveliness token (`rlguard/<run>/alive/monitor/<partition>`):
a gated step whose monitor is gone, or whose score does not come within `score_timeout_s`,
halts the episode or goes on unguarded, as `GuardSettings.on_monitor_loss` says.
"""

from __future__ import annotations

import logging
import queue
import time
import warnings
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, SupportsFloat

import gymnasium as gym
import numpy as np
import zenoh

from protocol import (
    EpisodeStart,
    ErrorReport,
    Keys,
    ProtocolError,
    RlguardError,
    Score,
    Transition,
    decode,
)
from services.bus import Bus
from services.settings import GuardSettings
from simulators.spaces import SPACES_KEY, action_value, check_spaces, flat_observation

log = logging.getLogger(__name__)
OnAlarm = Literal["truncate", "raise", "warn"]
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
        self.scores: dict[int, Score] = {}  # global step -> score not yet taken
        self.monitor_errors: list[ErrorReport] = []
        self._monitors: set[str] = set()  # keys of the monitor liveliness tokens seen alive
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
        bus = Bus(self.settings.bus)
        try:
            bus.subscribe(self.keys.score, "score")
            bus.subscribe(self.keys.error("monitor"), "error")
            monitors = self._monitors

            def on_token(sample: zenoh.Sample) -> None:
                if sample.kind == zenoh.SampleKind.PUT:
                    monitors.add(str(sample.key_expr))
                else:
                    monitors.discard(str(sample.key_expr))

            # The monitor's token names its partition: alive/monitor/<partition_id>.
            self._liveliness = bus.session.liveliness().declare_subscriber(
                self.keys.alive("monitor", "*"), on_token, history=True)
            wait_s = self.settings.await_monitor_s
            if bus.await_nodes(self.settings.run_id, ["monitor"], wait_s) or \
                    not bus.await_subscribers(self.keys.perceived_stream, wait_s):
                msg = (f"no monitor for run {self.settings.run_id!r} within {wait_s} s "
                       f"(start one: rlguard node monitor --partition P)")
                raise GuardError(msg)
            bus.announce(self.settings.run_id, "agent")
        except BaseException:
            self._close_bus(bus)
            raise
        self.bus = bus

    def close(self) -> None:
        if self.bus is not None:
            self._close_bus(self.bus)
            self.bus = None

    def _close_bus(self, bus: Bus) -> None:
        if self._liveliness is not None:
            self._liveliness.undeclare()
            self._liveliness = None
        bus.close()

    @property
    def monitor_alive(self) -> bool:
        return bool(self._monitors)

    def _bus(self) -> Bus:
        if self.bus is None:
            raise GuardError("the guard is not open: use it as a context manager")
        return self.bus

    # -- publishing --------------------------------------------------------------------------
    def start_episode(self, observation: list[float], domain: str) -> int:
        """Publish an episode start (the perceived s_0); returns the episode index."""
        self.episode += 1
        self.step = 0
        self._bus().publish(self.keys.perceived_stream, EpisodeStart(
            run_id=self.settings.run_id, episode=self.episode, global_step=self.global_step,
            domain=domain[:64], observation=observation))
        return self.episode

    def publish(self, s: list[float], a: int | list[float], s_next: list[float],
                r: float, terminated: bool, truncated: bool) -> int:
        """Publish the perceived transition of the current step; returns its global step."""
        if self.episode < 0:
            raise GuardError("start_episode() must come before the first transition")
        global_step = self.global_step
        self._bus().publish(self.keys.perceived_stream, Transition(
            run_id=self.settings.run_id, episode=self.episode, step=self.step,
            global_step=global_step, s=s, a=a, s_next=s_next, r=r,
            terminated=terminated, truncated=truncated))
        self.step += 1
        self.global_step += 1
        return global_step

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
        if isinstance(message, Score):
            self.scores[message.global_step] = message
        elif isinstance(message, ErrorReport):
            self.monitor_errors.append(message)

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
        wait_s = self.settings.score_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + wait_s
        while global_step not in self.scores:
            self._raise_monitor_errors()
            if not self.monitor_alive or time.monotonic() > deadline:
                return None
            self._take(_POLL_S)
        return self.scores.pop(global_step)

    def _raise_monitor_errors(self) -> None:
        if self.monitor_errors:
            report = self.monitor_errors.pop(0)
            msg = f"the monitor rejected this run's stream: {report.error}"
            raise GuardError(msg)


def check_partition_spaces(partition: str | Path, env: Any) -> None:
    """Raise unless `env`'s spaces are those the partition was fitted on."""
    from monitor.partition import Partition

    recorded = Partition.load(partition).meta.get(SPACES_KEY)
    if recorded is None:
        msg = f"{partition}: the partition records no spaces to check the env against"
        raise GuardError(msg)
    check_spaces(recorded, env, f"partition {partition}")


class MonitoredEnv(gym.Wrapper):
    """Any Box/Discrete-observation env with a Discrete or Box action, guarded by the monitor.

    `info["rlguard"]` of every step holds the score's fields (distance, threshold, alarm,
    rule, nearest cluster, ...) and `monitor_lost`. With `partition`, the env's spaces are
    checked against those the partition was fitted on before anything is published.
    """

    def __init__(self, env: gym.Env[Any, Any], *, run_id: str | None = None,
                 connect: list[str] | None = None, on_alarm: OnAlarm = "truncate",
                 gate: bool = True, partition: str | Path | None = None,
                 guard: Guard | None = None, **options: Any) -> None:
        super().__init__(env)
        if on_alarm not in ("truncate", "raise", "warn"):
            msg = f"on_alarm must be truncate, raise or warn, got {on_alarm!r}"
            raise GuardError(msg)
        if partition is not None:
            check_partition_spaces(partition, env)
        flat_observation(env.observation_space, env.observation_space.sample())
        action_value(env.action_space, env.action_space.sample())
        self.on_alarm = on_alarm
        self.gate = gate
        self.guard = guard or Guard(run_id=run_id, connect=connect, **options)
        self.guard.open()
        self._obs: list[float] = []
        self._alarmed = False
        self._domain = env.spec.id if env.spec is not None else type(env.unwrapped).__name__

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self.guard.poll()  # scores of the last episode are of no use any more
        self._obs = flat_observation(self.observation_space, obs).tolist()
        self._alarmed = False
        info["rlguard"] = {"episode": self.guard.start_episode(self._obs, self._domain)}
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        s_next = flat_observation(self.observation_space, obs).tolist()
        global_step = self.guard.publish(self._obs, action_value(self.action_space, action),
                                         s_next, float(reward), bool(terminated),
                                         bool(truncated))
        self._obs = s_next
        if self.gate:
            score = self.guard.verdict(global_step)
            scores = [] if score is None else [score]
            lost = score is None
        else:
            scores, lost = self.guard.poll(), False
        report: dict[str, Any] = {"global_step": global_step, "monitor_lost": lost}
        if scores:
            report.update(scores[-1].model_dump(exclude={"kind", "v", "run_id", "timestamp"}))
        alarm = next((s for s in scores if s.alarm and s.episode == self.guard.episode), None)
        report["alarm"] = alarm is not None
        info["rlguard"] = report
        if lost:
            why = ("its liveliness token is gone" if not self.guard.monitor_alive else
                   f"no score within {self.guard.settings.score_timeout_s} s")
            log.warning("guard: monitor lost at step %d (%s): %s", global_step, why,
                        self.guard.settings.on_monitor_loss)
            if self.guard.settings.on_monitor_loss == "halt":
                truncated = True
        if alarm is not None and not self._alarmed:
            self._alarmed = True
            if self.on_alarm == "raise":
                raise AttackDetected(alarm)
            if self.on_alarm == "warn":
                warnings.warn(str(AttackDetected(alarm)), stacklevel=2)
            else:
                truncated = True
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        self.guard.close()
        super().close()


class MonitoredVectorEnv(gym.vector.VectorWrapper):
    """A vector env guarded sub-env by sub-env: each step publishes one batch of transitions.

    Sub-env i is its own run, `<run_id>.<i>` (a monitor of `*` watches them all), so each keeps
    its own ordered stream and episodes; a step publishes the N messages first, then (gated)
    waits for the N scores. Needs the vector env's default autoreset mode (next step): the step
    after a sub-env's episode ends publishes that sub-env's new episode start. An alarm under
    `on_alarm="truncate"` resets that sub-env at once (its `truncated` is True and its
    observation is the new episode's first). `infos["rlguard"]` is one report per sub-env.
    """

    def __init__(self, env: gym.vector.VectorEnv, *, run_id: str | None = None,
                 connect: list[str] | None = None, on_alarm: OnAlarm = "truncate",
                 gate: bool = True, partition: str | Path | None = None,
                 **options: Any) -> None:
        super().__init__(env)
        mode = env.metadata.get("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP)
        if mode != gym.vector.AutoresetMode.NEXT_STEP:
            msg = f"MonitoredVectorEnv needs autoreset mode next-step, the env has {mode}"
            raise GuardError(msg)
        if on_alarm not in ("truncate", "raise", "warn"):
            msg = f"on_alarm must be truncate, raise or warn, got {on_alarm!r}"
            raise GuardError(msg)
        if partition is not None:
            check_partition_spaces(partition, _SingleSpaces(env))
        self.on_alarm = on_alarm
        self.gate = gate
        base = run_id if run_id is not None else GuardSettings(**options).run_id
        self.guards = [Guard(run_id=f"{base}.{i}", connect=connect, **options)
                       for i in range(env.num_envs)]
        try:
            for guard in self.guards:
                guard.open()
        except BaseException:
            for guard in self.guards:
                guard.close()
            raise
        self._obs: list[list[float]] = []
        self._restart = np.zeros(env.num_envs, dtype=bool)
        self._domain = env.spec.id if env.spec is not None else type(env).__name__

    def _flat(self, observations: Any, i: int) -> list[float]:
        return flat_observation(self.env.single_observation_space, observations[i]).tolist()

    def reset(self, *, seed: int | list[int] | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, infos = self.env.reset(seed=seed, options=options)
        self._obs = [self._flat(obs, i) for i in range(self.num_envs)]
        self._restart[:] = False
        for guard, first in zip(self.guards, self._obs, strict=True):
            guard.poll()
            guard.start_episode(first, self._domain)
        infos["rlguard"] = [{"episode": g.episode} for g in self.guards]
        return obs, infos

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        obs, rewards, terminated, truncated, infos = self.env.step(actions)
        truncated = np.array(truncated, dtype=bool)
        published: dict[int, int] = {}  # sub-env -> global step of its transition
        for i, guard in enumerate(self.guards):
            s_next = self._flat(obs, i)
            if self._restart[i]:  # the vector env reset this sub-env on this step
                guard.start_episode(s_next, self._domain)
            else:
                published[i] = guard.publish(
                    self._obs[i], action_value(self.env.single_action_space, actions[i]),
                    s_next, float(rewards[i]), bool(terminated[i]), bool(truncated[i]))
            self._obs[i] = s_next
        reports: list[dict[str, Any]] = []
        alarmed: list[int] = []
        for i, guard in enumerate(self.guards):
            report: dict[str, Any] = {"episode": guard.episode, "monitor_lost": False,
                                      "alarm": False}
            if i in published:
                report["global_step"] = published[i]
                if self.gate:
                    score = guard.verdict(published[i])
                    scores = [] if score is None else [score]
                    report["monitor_lost"] = score is None
                else:
                    scores = guard.poll()
                if scores:
                    report.update(scores[-1].model_dump(
                        exclude={"kind", "v", "run_id", "timestamp"}))
                alarm = next((s for s in scores if s.alarm and s.episode == guard.episode),
                             None)
                report["alarm"] = alarm is not None
                if alarm is not None:
                    if self.on_alarm == "raise":
                        raise AttackDetected(alarm)
                    if self.on_alarm == "warn":
                        warnings.warn(str(AttackDetected(alarm)), stacklevel=2)
                    elif not (terminated[i] or truncated[i]):
                        alarmed.append(i)
                if report["monitor_lost"] and guard.settings.on_monitor_loss == "halt" \
                        and not (terminated[i] or truncated[i]):
                    alarmed.append(i)
            reports.append(report)
        self._restart = np.logical_or(terminated, truncated)
        if alarmed:
            obs = self._restart_now(obs, alarmed)
            truncated[alarmed] = True
        infos["rlguard"] = reports
        return obs, rewards, terminated, truncated, infos

    def _restart_now(self, obs: Any, indices: list[int]) -> Any:
        """Reset the alarmed sub-envs now; their next episode starts on this step."""
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[indices] = True
        obs, _ = self.env.reset(options={"reset_mask": mask})
        for i in indices:
            self._obs[i] = self._flat(obs, i)
            self.guards[i].start_episode(self._obs[i], self._domain)
            self._restart[i] = False
        return obs

    def close(self, **kwargs: Any) -> None:
        for guard in self.guards:
            guard.close()
        super().close(**kwargs)


class _SingleSpaces:
    """A vector env's single-env spaces, for the space check."""

    def __init__(self, env: gym.vector.VectorEnv) -> None:
        self.observation_space = env.single_observation_space
        self.action_space = env.single_action_space
