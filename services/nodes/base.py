"""What every node shares: an event loop over its inbox, and counted, reported bad input."""

from __future__ import annotations

import gc
import logging
import queue
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

from pydantic import ValidationError

from rlguard.protocol import (
    Control,
    EpisodeStart,
    ErrorReport,
    Keys,
    Message,
    ProtocolError,
    RlguardError,
    Transition,
    TransitionBlock,
    decode,
    encode_fields,
    run_id_of,
)
from rlguard.protocol.codec import decode_as, digest, session_of
from rlguard.services.bus import Bus, Delivery
from rlguard.services.metrics import NodeMetrics

log = logging.getLogger(__name__)
_POLL_S = 0.02


def decode_stream(payload: bytes, state_dim: int, *, blocks: bool = False
                  ) -> EpisodeStart | Transition | TransitionBlock:
    """A message of an episode stream key: an episode start or a transition, nothing else
    (and a block of transitions, for a node that takes them: `blocks`)."""
    message = decode(payload, state_dim=state_dim)
    allowed = (EpisodeStart, Transition, TransitionBlock) if blocks else (EpisodeStart, Transition)
    if not isinstance(message, allowed):
        msg = f"a {message.kind} message on an episode stream"
        raise ProtocolError(msg)
    return message


@dataclass
class NodeStats:
    """Counters a node reports when it stops."""

    received: int = 0
    published: int = 0
    errors: int = 0
    errors_by_channel: dict[str, int] = field(default_factory=dict)
    #: Samples the bus reported missed and unrecoverable (counted, also reported as errors).
    lost: int = 0
    #: Controls stamped before the node started (a publisher's cache replayed them): ignored.
    stale_controls: int = 0


class SampleLossError(RlguardError):
    """Samples a subscription missed and could not recover from the publisher's cache."""


class Node(ABC):
    """A node handles deliveries one at a time on its own thread and never dies of bad input.

    Handlers raise `RlguardError` subclasses for bad input; the loop counts the error, logs it,
    publishes an `ErrorReport` on the node's error key and goes on. Any other exception is a
    bug and propagates.
    """

    name: ClassVar[str]

    def __init__(self, bus: Bus, run_id: str, idle_timeout_s: float) -> None:
        self.bus = bus
        self.run_id = run_id
        self.idle_timeout_s = idle_timeout_s
        self.stats = NodeStats()
        self.finished = False
        #: Wall-clock start, before any subscription: older controls are not for this node.
        self.started_at = time.time()
        #: Prometheus metrics, when the node serves them (`serve_metrics`).
        self.metrics: NodeMetrics | None = None
        self._metrics_at: tuple[int, str] | None = None

    def serve_metrics(self, metrics: NodeMetrics, port: int, address: str) -> None:
        """Count into `metrics` and serve them on /metrics while the node runs."""
        self.metrics = metrics
        self._metrics_at = (port, address)

    def metrics_url(self) -> str | None:
        """Where /metrics is served (the port bound, once running), or None."""
        if self._metrics_at is None:
            return None
        return f"http://{self._metrics_at[1]}:{self._metrics_at[0]}/metrics"

    @abstractmethod
    def handle(self, delivery: Delivery) -> None:
        """Process one delivery from the inbox."""

    def on_tick(self) -> None:
        """Called between deliveries (timers, deadlines); the default does nothing."""

    def start(self) -> None:
        """Called once, after subscriptions, before the loop (e.g. announce, begin an episode)."""

    def describe(self) -> str:
        """One line saying what this node serves, printed by `rlguard node` once it started."""
        return f"{self.name} node: run {self.run_id}"

    def control_of(self, delivery: Delivery) -> Control | None:
        """The control a delivery carries, or None if it was sent before this node started.

        Controls are commands, not state: every publisher keeps a cache of recent samples
        (for recovery after a router outage), which a subscriber that joins late is offered,
        so an earlier `stop` or `halt` would otherwise reach a node started after it.
        """
        control = decode_as(delivery.payload, Control)
        if control.timestamp < self.started_at:
            self.stats.stale_controls += 1
            # Loud: a sender whose clock is behind this node's would lose real commands here.
            log.warning("%s: ignored a %s on %s stamped %.3f s before this node started (a "
                        "publisher's cached sample; or the sender's clock is behind)", self.name,
                        control.command, delivery.key, self.started_at - control.timestamp)
            return None
        return control

    def publish(self, key: str, message: Message) -> None:
        self.bus.publish(key, message)
        self.stats.published += 1

    def publish_fields(self, key: str, model: type[Message], **fields: Any) -> None:
        """Publish `model(**fields)` without building it (`rlguard.protocol.codec.encode_fields`):
        for hot-path output whose values this node's own code guarantees valid."""
        self.bus.publish_raw(key, encode_fields(model, **fields))
        self.stats.published += 1

    def run(self, stop: threading.Event | None = None,
            started: Callable[[Node], None] | None = None) -> NodeStats:
        """Loop until finished, `stop` is set, or nothing arrives for the idle timeout
        (`started` is told once the node announced itself)."""
        try:
            if self.metrics is not None and self._metrics_at is not None:
                self._metrics_at = (self.metrics.serve(*self._metrics_at), self._metrics_at[1])
            self.start()
            if started is not None:
                started(self)
            # What start-up built (modules, models, partitions) lives as long as the node:
            # moved out of the collector's generations, so no collection scans it again
            # (full collections of it took milliseconds, in the middle of a transition).
            gc.freeze()
            self._loop(stop)
        finally:
            self.stop()
            if self.metrics is not None:
                self.metrics.close()
            gc.unfreeze()  # a process that runs nodes one after another collects them again
        return self.stats

    def _report_losses(self) -> None:
        if self.bus.losses.empty():  # the usual case, without raising queue.Empty
            return
        while True:
            try:
                loss = self.bus.losses.get_nowait()
            except queue.Empty:
                return
            self.stats.lost += loss.count
            if self.metrics is not None:
                self.metrics.lost_samples(loss.count)
            error = SampleLossError(f"{loss.count} sample(s) from {loss.source} lost on "
                                    f"{loss.channel} ({self.stats.lost} so far)")
            self.report_error(loss.channel, f"{loss.channel}:{loss.source}", error)

    def _loop(self, stop: threading.Event | None) -> None:
        last_activity = time.monotonic()
        while not self.finished and not (stop is not None and stop.is_set()):
            self._report_losses()
            try:
                delivery = self.bus.inbox.get(timeout=_POLL_S)
            except queue.Empty:
                self.tick()
                if time.monotonic() - last_activity > self.idle_timeout_s:
                    log.info("%s: idle for %.0f s, stopping", self.name, self.idle_timeout_s)
                    break
                continue
            last_activity = time.monotonic()
            self.dispatch(delivery)

    def dispatch(self, delivery: Delivery) -> None:
        """Handle one delivery, then the tick; bad input is counted and reported, not raised."""
        self.stats.received += 1
        try:
            self.handle(delivery)
            self.on_tick()
        # A ValidationError here is an outgoing message the input made unbuildable.
        except (RlguardError, ValidationError) as exc:
            self.report_error(delivery.channel, delivery.key, exc, delivery.payload)

    def tick(self) -> None:
        """`on_tick` between deliveries, its errors reported."""
        try:
            self.on_tick()
        except (RlguardError, ValidationError) as exc:
            self.report_error("tick", "", exc)

    def stop(self) -> None:
        """Called once when the loop ends; the default does nothing."""

    def report_error(self, channel: str, key: str, exc: Exception,
                     payload: bytes | None = None) -> None:
        self.stats.errors += 1
        self.stats.errors_by_channel[channel] = self.stats.errors_by_channel.get(channel, 0) + 1
        if self.metrics is not None:
            self.metrics.rejected_input(channel, exc)
        log.warning("%s: rejected input on %s (%s): %s", self.name, channel, key, exc)
        run_id = self.run_id
        if run_id == "*":
            try:
                run_id = run_id_of(key)
            except ProtocolError:
                run_id = "unknown"
        report = ErrorReport(
            run_id=run_id,
            node=self.name,
            key=key[:512],
            error=str(exc)[:2048],
            error_count=self.stats.errors,
            session=session_of(payload or b""),
            digest=None if payload is None else digest(payload),  # no input (a tick, a loss)
        )
        if run_id == self.run_id:
            self.publish(Keys(run_id).error(self.name), report)
        else:  # a wildcard node's report on some run: no publisher kept per run id
            self.bus.publish_once(Keys(run_id).error(self.name), report)
            self.stats.published += 1
