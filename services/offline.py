"""Scoring without a bus: the monitor node itself, fed from a recording, publishing to a list.

`score_stream` runs the very code the live monitor runs (`MonitorNode.handle`), so its scores
are the live ones, bit for bit, for the same partition, rule and stream.
"""

from __future__ import annotations

import queue
from collections.abc import Iterable
from dataclasses import dataclass, field

from pydantic import ValidationError

from rlguard.monitor.partition import Partition
from rlguard.protocol import (
    Alarm,
    Message,
    RlguardError,
    Score,
    decode,
    encode,
)
from rlguard.services.bus import Delivery
from rlguard.services.nodes.monitor_node import MonitorNode
from rlguard.services.recording import StreamMessage, scores_of
from rlguard.services.settings import MonitorNodeSettings


@dataclass
class OfflineBus:
    """Stands in for `rlguard.services.bus.Bus`: takes subscriptions, keeps what is published."""

    inbox: queue.SimpleQueue[Delivery] = field(default_factory=queue.SimpleQueue)
    published: list[tuple[str, Message]] = field(default_factory=list)
    #: Keys whose publishers were declared (`prepare`) and not released since.
    declared: set[str] = field(default_factory=set)

    def subscribe(self, key_expr: str, channel: str) -> None:
        """Nothing to subscribe to: deliveries are handed to the node directly."""

    def announce(self, run_id: str, node: str, detail: str | None = None) -> None:
        """No liveliness without a bus."""

    def prepare(self, *keys: str) -> None:
        """No publishers to declare: their keys are noted."""
        self.declared.update(keys)

    def release(self, *keys: str) -> None:
        """No publishers to undeclare: their keys are forgotten."""
        self.declared.difference_update(keys)

    def publish(self, key: str, message: Message) -> None:
        self.published.append((key, message))

    def publish_once(self, key: str, message: Message) -> None:
        self.published.append((key, message))

    def publish_once_raw(self, key: str, payload: bytes) -> None:
        """A plain put: nothing declared."""
        self.published.append((key, decode(payload)))

    def publish_raw(self, key: str, payload: bytes) -> None:
        """Bytes the node encoded itself (`Node.publish_fields`): kept as the message they
        decode to, validated as any receiver would; its publisher declared, as the bus does at
        a key's first put."""
        self.declared.add(key)
        self.published.append((key, decode(payload)))


@dataclass
class OfflineScores:
    """What the monitor published for the stream, and the inputs it rejected."""

    scores: list[Score]
    alarms: list[Alarm]
    errors: int


def score_stream(stream: Iterable[tuple[str, StreamMessage, bytes | None]],
                 partition: Partition, settings: MonitorNodeSettings) -> OfflineScores:
    """Score `(key, message, payload)` of perceived streams in order, as the monitor node does.

    `payload` is the message's bytes as they were sent (a recording's), so that each verdict's
    digest names what the live monitor judged; None encodes the message anew.

    A block's scores are its `ScoreBlock`'s rows (`ScoreBlock.scores`)."""
    bus = OfflineBus()
    node = MonitorNode(settings, bus, partition)  # type: ignore[arg-type]
    node.start()
    for key, message, payload in stream:
        delivery = Delivery("stream", key, encode(message) if payload is None else payload)
        try:
            node.handle(delivery)
        except (RlguardError, ValidationError) as exc:  # the node loop's rule: count, go on
            node.report_error(delivery.channel, delivery.key, exc)
    node.stop()
    return OfflineScores(
        scores=[s for _, m in bus.published for s in scores_of(m)],
        alarms=[m for _, m in bus.published if isinstance(m, Alarm)],
        errors=node.stats.errors,
    )

