"""The zenoh bus: session config, reliable publishers, and one inbox per node.

Subscriber callbacks run on zenoh's own threads, so they only copy the payload into the
node's inbox queue; all decoding and work happen on the node's thread.
"""

from __future__ import annotations

import json
import logging
import queue
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from types import TracebackType

import zenoh

from protocol import Keys, Message, RlguardError, encode
from services.settings import BusSettings

log = logging.getLogger(__name__)


class BusError(RlguardError):
    """The bus cannot be joined (no router at the endpoint, an endpoint in use)."""


def zenoh_config(settings: BusSettings) -> zenoh.Config:
    """A zenoh config from bus settings (multicast scouting off unless asked for)."""
    config = {
        "mode": settings.mode,
        "scouting": {"multicast": {"enabled": settings.multicast_scouting}},
        "listen": {"endpoints": list(settings.listen)},
        "connect": {"endpoints": list(settings.connect)},
    }
    return zenoh.Config.from_json5(json.dumps(config))


@dataclass(frozen=True)
class Delivery:
    """One received sample: which subscription it came from, its key and raw payload."""

    channel: str
    key: str
    payload: bytes
    #: Wall-clock seconds when zenoh handed the sample over (a recording's log time).
    received_at: float = field(default_factory=time.time)


class Bus:
    """One zenoh session of one node: publishers, subscriptions into an inbox, liveliness."""

    def __init__(self, settings: BusSettings) -> None:
        try:
            self.session = zenoh.open(zenoh_config(settings))
        except zenoh.ZError as exc:
            where = ", ".join(settings.connect or settings.listen) or "(no endpoint)"
            msg = (f"cannot open a {settings.mode} session on {where}: {exc}. "
                   "Is a router running (`rlguard router`)?")
            raise BusError(msg) from exc
        self.inbox: queue.SimpleQueue[Delivery] = queue.SimpleQueue()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: list[zenoh.Subscriber] = []
        self._tokens: list[zenoh.LivelinessToken] = []

    def __enter__(self) -> Bus:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        for token in self._tokens:
            token.undeclare()
        for subscriber in self._subscribers:
            subscriber.undeclare()
        for publisher in self._publishers.values():
            publisher.undeclare()
        self._tokens.clear()
        self._subscribers.clear()
        self._publishers.clear()
        if not self.session.is_closed():
            self.session.close()

    def subscribe(self, key_expr: str, channel: str) -> None:
        """Deliver every sample matching `key_expr` into the inbox, tagged with `channel`."""
        inbox = self.inbox

        def on_sample(sample: zenoh.Sample) -> None:
            inbox.put(Delivery(channel, str(sample.key_expr), sample.payload.to_bytes()))

        self._subscribers.append(self.session.declare_subscriber(key_expr, on_sample))

    def publish(self, key: str, message: Message) -> None:
        """Send reliably, blocking under congestion: nothing is dropped silently."""
        self.publish_raw(key, encode(message))

    def publish_raw(self, key: str, payload: bytes) -> None:
        self._publisher(key).put(payload)

    def _publisher(self, key: str) -> zenoh.Publisher:
        publisher = self._publishers.get(key)
        if publisher is None:
            publisher = self.session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
                express=True,
            )
            self._publishers[key] = publisher
        return publisher

    def await_subscribers(self, key: str, timeout_s: float) -> bool:
        """Wait until some subscriber matches `key` (zenoh drops what nobody subscribes to)."""
        publisher = self._publisher(key)
        deadline = time.monotonic() + timeout_s
        while not publisher.matching_status.matching:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def announce(self, run_id: str, node: str) -> None:
        """Declare this node alive for `run_id` (`*`: for every run); gone when it dies."""
        self._tokens.append(self.session.liveliness().declare_token(Keys(run_id).alive(node)))

    def alive_nodes(self, run_id: str, timeout_s: float = 1.0) -> set[str]:
        """The nodes whose liveliness token for `run_id` is visible now."""
        replies = self.session.liveliness().get(Keys(run_id).alive("*"), timeout=timeout_s)
        alive = set()
        for reply in replies:
            if reply.ok is not None:
                alive.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        return alive

    def await_nodes(self, run_id: str, nodes: Iterable[str], timeout_s: float) -> set[str]:
        """Wait until every node in `nodes` is alive for `run_id`; returns those still missing."""
        wanted = set(nodes)
        deadline = time.monotonic() + timeout_s
        missing = wanted
        while missing and time.monotonic() < deadline:
            missing = wanted - self.alive_nodes(run_id, timeout_s=0.5)
            if missing:
                time.sleep(0.05)
        return missing
