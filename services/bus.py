"""The zenoh bus: session config, reliable publishers, and one inbox per node.

Subscriber callbacks run on zenoh's own threads, so they only copy the payload into the
node's inbox queue; all decoding and work happen on the node's thread.

Every publisher is a zenoh advanced publisher (a cache of recent samples, sequence numbers,
heartbeats) and every subscriber an advanced subscriber with heartbeat recovery: what a router
outage drops is fetched again from the publisher's cache when the link is back, and what cannot
be recovered is reported as a `Miss` (counted by the node, never silent).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol

import zenoh
import zenoh.ext

from rlguard.protocol import Keys, Message, RlguardError, encode
from rlguard.services.settings import BusSettings

log = logging.getLogger(__name__)


class BusError(RlguardError):
    """The bus cannot be joined (no router at the endpoint, an endpoint in use)."""


#: How often an advanced publisher sends its last sequence number (a lost last sample is seen).
HEARTBEAT_S = 0.1
#: The longest a node's shutdown waits for the zenoh session to close.
CLOSE_TIMEOUT_S = 10.0


def _read_secret(path: Path, what: str) -> str:
    try:
        secret = path.read_text().strip()
    except OSError as exc:
        msg = f"cannot read the {what} file {path}: {exc}"
        raise BusError(msg) from exc
    if not secret:
        msg = f"the {what} file {path} is empty"
        raise BusError(msg)
    return secret


def zenoh_config(settings: BusSettings) -> zenoh.Config:
    """A zenoh config: the settings' json5 file (if any) with the settings merged over it.

    Endpoints, scouting, lease, connection retry and credentials come from the settings; access
    control, the usrpwd dictionary and the router's own certificates stay in the file.
    """
    if settings.zenoh_config is None:
        config = zenoh.Config()
    else:
        try:
            config = zenoh.Config.from_file(str(settings.zenoh_config))
        except (zenoh.ZError, OSError) as exc:
            msg = f"cannot load the zenoh config {settings.zenoh_config}: {exc}"
            raise BusError(msg) from exc
    entries: dict[str, object] = {
        "mode": settings.mode,
        "scouting/multicast/enabled": settings.multicast_scouting,
        "transport/link/tx/lease": settings.lease_ms,
    }
    if settings.listen or settings.zenoh_config is None:
        entries["listen/endpoints"] = list(settings.listen)
    if settings.connect or settings.zenoh_config is None:
        entries["connect/endpoints"] = list(settings.connect)
    if settings.mode == "client":
        # Wait (bounded) for a router that is not up yet, then keep reconnecting to it.
        entries["connect/timeout_ms"] = int(settings.connect_timeout_s * 1000)
        entries["connect/exit_on_failure"] = True
        entries["connect/retry"] = {
            "period_init_ms": settings.retry_period_ms,
            "period_max_ms": max(settings.retry_period_ms, 1000),
            "period_increase_factor": 2,
        }
    elif settings.mode == "router" and settings.connect:
        # A mesh: start without the other routers if they are down, and keep trying them.
        entries["connect/timeout_ms"] = 0
        entries["connect/exit_on_failure"] = False
        entries["connect/retry"] = {
            "period_init_ms": settings.retry_period_ms,
            "period_max_ms": max(settings.retry_period_ms, 1000),
            "period_increase_factor": 2,
        }
    if settings.username is not None and settings.password_file is not None:
        entries["transport/auth/usrpwd/user"] = settings.username
        entries["transport/auth/usrpwd/password"] = _read_secret(settings.password_file,
                                                                  "password")
    if settings.usrpwd_dictionary is not None:
        entries["transport/auth/usrpwd/dictionary_file"] = str(settings.usrpwd_dictionary)
    if settings.tls_root_ca is not None:
        side = "listen" if settings.mode == "router" else "connect"
        entries["transport/link/tls/root_ca_certificate"] = str(settings.tls_root_ca)
        entries[f"transport/link/tls/{side}_certificate"] = str(settings.tls_certificate)
        entries[f"transport/link/tls/{side}_private_key"] = str(settings.tls_private_key)
        entries["transport/link/tls/enable_mtls"] = True
    try:
        for key, value in entries.items():
            config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        shown = "***" if key.endswith("password") else repr(value)  # never log a secret
        msg = f"invalid zenoh setting {key}={shown}: {exc}"
        raise BusError(msg) from exc
    return config


@dataclass(frozen=True)
class Delivery:
    """One received sample: which subscription it came from, its key and raw payload.

    A liveliness subscription delivers an empty payload, with `gone` set when the token left.
    """

    channel: str
    key: str
    payload: bytes
    gone: bool = False
    #: Wall-clock seconds when zenoh handed the sample over (a recording's log time).
    received_at: float = field(default_factory=time.time)


@dataclass(frozen=True)
class SampleLoss:
    """Samples of one publisher that a subscription missed and could not recover."""

    channel: str
    source: str
    count: int


class Inbox(Protocol):
    """Where a subscription puts what it receives (a queue, or a tagging stand-in)."""

    def put(self, item: Any, /) -> None: ...


class Bus:
    """One zenoh session of one node: publishers, subscriptions into an inbox, liveliness."""

    def __init__(self, settings: BusSettings) -> None:
        self.settings = settings
        config = zenoh_config(settings)
        try:
            self.session = zenoh.open(config)
        except zenoh.ZError as exc:
            where = ", ".join(settings.connect or settings.listen) or "(no endpoint)"
            waited = (f" within {settings.connect_timeout_s:g} s"
                      if settings.mode == "client" else "")
            msg = (f"cannot open a {settings.mode} session on {where}{waited}: {exc}. "
                   "Is a router running (`rlguard router`), and are the credentials right?")
            raise BusError(msg) from exc
        self.inbox: queue.SimpleQueue[Delivery] = queue.SimpleQueue()
        #: Unrecoverable sample losses, drained and reported by the node's loop.
        self.losses: queue.SimpleQueue[SampleLoss] = queue.SimpleQueue()
        self._publishers: dict[str, zenoh.ext.AdvancedPublisher] = {}
        self._subscribers: list[
            zenoh.Subscriber | zenoh.ext.AdvancedSubscriber | zenoh.Queryable] = []
        self._listeners: list[zenoh.ext.SampleMissListener] = []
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
        """Undeclare everything and close the session, waiting at most `CLOSE_TIMEOUT_S`: a
        node's shutdown stays bounded even if the bus stalls (then it says so and goes on)."""
        closer = threading.Thread(target=self._close, name="bus-close", daemon=True)
        closer.start()
        closer.join(CLOSE_TIMEOUT_S)
        if closer.is_alive():
            log.warning("bus: closing the zenoh session took more than %g s; left to finish "
                        "on its own", CLOSE_TIMEOUT_S)

    def _close(self) -> None:
        for token in self._tokens:
            token.undeclare()
        for listener in self._listeners:
            listener.undeclare()
        for subscriber in self._subscribers:
            subscriber.undeclare()
        for publisher in self._publishers.values():
            publisher.undeclare()
        self._tokens.clear()
        self._listeners.clear()
        self._subscribers.clear()
        self._publishers.clear()
        if not self.session.is_closed():
            self.session.close()

    def subscribe(self, key_expr: str, channel: str, inbox: Inbox | None = None,
                  losses: Inbox | None = None, remote_only: bool = False) -> None:
        """Deliver every sample matching `key_expr` into the inbox, tagged with `channel`.

        Samples a router outage dropped are recovered from the publishers' caches; those that
        cannot be are put on `losses`. `inbox` and `losses` stand in for the bus's own, and
        `remote_only` leaves out this session's own puts (nodes sharing one session, which
        hand those to each other themselves: `rlguard.services.colocated`).
        """
        inbox = self.inbox if inbox is None else inbox
        losses = self.losses if losses is None else losses

        def on_sample(sample: zenoh.Sample) -> None:
            inbox.put(Delivery(channel, str(sample.key_expr), sample.payload.to_bytes()))

        def on_miss(miss: zenoh.ext.Miss) -> None:
            losses.put(SampleLoss(channel, str(miss.source), int(miss.nb)))

        subscriber = zenoh.ext.declare_advanced_subscriber(
            self.session, key_expr, on_sample,
            recovery=zenoh.ext.RecoveryConfig(heartbeat=True), subscriber_detection=True,
            allowed_origin=zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY,
        )
        self._subscribers.append(subscriber)
        self._listeners.append(subscriber.sample_miss_listener(on_miss))

    def watch_liveliness(self, key_expr: str, channel: str, inbox: Inbox | None = None) -> None:
        """Deliver each token matching `key_expr` appearing (and already there) or going."""
        inbox = self.inbox if inbox is None else inbox

        def on_sample(sample: zenoh.Sample) -> None:
            gone = sample.kind == zenoh.SampleKind.DELETE
            inbox.put(Delivery(channel, str(sample.key_expr), b"", gone=gone))

        self._subscribers.append(
            self.session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
        )

    def publish(self, key: str, message: Message) -> None:
        """Send reliably, blocking under congestion: nothing is dropped silently."""
        self.publish_raw(key, encode(message))

    def publish_raw(self, key: str, payload: bytes) -> None:
        self._publisher(key).put(payload)

    def publish_once(self, key: str, message: Message) -> None:
        """Send on a key this node keeps no publisher for (a report on some run's input):
        a plain put, so no cache or heartbeat outlives it; a declared publisher if any."""
        self.publish_once_raw(key, encode(message))

    def publish_once_raw(self, key: str, payload: bytes) -> None:
        """`publish_once` of encoded bytes."""
        publisher = self._publishers.get(key)
        if publisher is not None:
            publisher.put(payload)
            return
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK,
                         express=True)

    def prepare(self, *keys: str) -> None:
        """Declare the publishers of `keys` now, not at their first put.

        A publisher first declared while the router is down is unknown to the subscribers, so
        what it puts then cannot be recovered; one declared beforehand is.
        """
        for key in keys:
            self._publisher(key)

    def release(self, *keys: str) -> None:
        """Undeclare the publishers of `keys` (a run that is over): their caches go with them."""
        for key in keys:
            publisher = self._publishers.pop(key, None)
            if publisher is not None:
                publisher.undeclare()

    def release_all(self) -> None:
        """Undeclare every publisher (their caches go); each is declared again at its next put."""
        self.release(*list(self._publishers))

    def _publisher(self, key: str) -> zenoh.ext.AdvancedPublisher:
        publisher = self._publishers.get(key)
        if publisher is None:
            publisher = zenoh.ext.declare_advanced_publisher(
                self.session,
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
                express=True,
                cache=zenoh.ext.CacheConfig(max_samples=self.settings.stream_cache_samples),
                sample_miss_detection=zenoh.ext.MissDetectionConfig(
                    heartbeat=HEARTBEAT_S, sporadic_heartbeat=None),
                publisher_detection=True,
            )
            self._publishers[key] = publisher
        return publisher

    def await_subscribers(self, key: str, timeout_s: float) -> bool:
        """Wait until some subscriber matches `key` (zenoh drops what nobody subscribes to)."""
        probe = self.session.declare_publisher(key)
        try:
            deadline = time.monotonic() + timeout_s
            while not probe.matching_status.matching:
                if time.monotonic() > deadline:
                    return False
                time.sleep(0.02)
            return True
        finally:
            probe.undeclare()

    def announce(self, run_id: str, node: str, detail: str | None = None) -> None:
        """Declare this node alive for `run_id` (`*`: for every run); gone when it dies."""
        key = Keys(run_id).alive(node, detail)  # type: ignore[arg-type]
        self._tokens.append(self.session.liveliness().declare_token(key))

    def declare_token(self, key: str) -> None:
        """A liveliness token on `key`, gone when this session ends."""
        self._tokens.append(self.session.liveliness().declare_token(key))

    def tokens(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        """The keys of the liveliness tokens matching `key_expr` alive now."""
        replies = self.session.liveliness().get(key_expr, timeout=timeout_s)
        return [str(r.ok.key_expr) for r in replies if r.ok is not None]

    def connected_routers(self) -> int:
        """Routers this session is connected to now (0: cut off from the bus)."""
        return len(list(self.session.info.routers_zid()))

    def declare_queryable(self, key_expr: str, answer: Callable[[zenoh.Query], None]) -> None:
        """Answer queries on `key_expr` (on zenoh's threads: `answer` must only read)."""
        self._subscribers.append(self.session.declare_queryable(key_expr, answer))

    def query(self, selector: str, timeout_s: float = 1.0) -> list[tuple[str, bytes]]:
        """(key, payload) of every reply to a query on `selector`."""
        return [(str(r.ok.key_expr), r.ok.payload.to_bytes())
                for r in self.session.get(selector, timeout=timeout_s) if r.ok is not None]

    def alive_nodes(self, run_id: str, timeout_s: float = 1.0) -> set[str]:
        """The nodes whose liveliness token for `run_id` is visible now."""
        replies = self.session.liveliness().get(Keys(run_id).alive_all, timeout=timeout_s)
        alive = set()
        for reply in replies:
            if reply.ok is not None:
                # rlguard/<run>/alive/<node>[/<detail>]
                alive.add(str(reply.ok.key_expr).split("/")[3])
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
