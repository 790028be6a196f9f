"""Nodes that live together in one process, on one zenoh session: the env, proxy and victim of
a run on one host (`rlguard node colocated`).

Each node keeps its keys, messages and checks: it publishes and subscribes on the bus exactly
as it does alone (every put still goes to the bus, for the monitor, observers, recorders), and
the proxy still stands between the env and the victim (the attack is applied there, the ground
truth published). What changes is the path between them: what one of them publishes on a key
another subscribes to is handed over in the process, the same bytes on the same channel, so of
the five hops of a gated step (env -> proxy -> victim and monitor, monitor -> victim, victim ->
proxy -> env) only the two through the monitor cross the router.

One thread runs every node. In-process deliveries go on a local queue; the nodes' zenoh
subscriptions take only other sessions' samples (`Locality.REMOTE`: never a local sample
twice) and feed one shared queue, each delivery tagged with its node. The loop hands each
delivery to its node as `Node.run` would (then the node's tick; every node's tick at least
every poll interval), local ones first. Nothing runs concurrently, so the nodes need no locks,
and a hop between them costs no thread switch (zenoh hands even a session's own samples over
on one of its threads).

The run ends with its env: once the env has run its episodes (or is stopped), the loop stops
the proxy and the victim too, which serve only it. A node stopped alone (a `stop` control, its
idle timeout) leaves the others running.
"""

from __future__ import annotations

import gc
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, cast

import zenoh

from rlguard.protocol import Message, encode
from rlguard.services.bus import Bus, Delivery
from rlguard.services.nodes.base import _POLL_S, Node, NodeStats
from rlguard.services.settings import (
    BusSettings,
    EnvNodeSettings,
    ProxyNodeSettings,
    VictimNodeSettings,
)

log = logging.getLogger(__name__)

ColocatedSettings = EnvNodeSettings | ProxyNodeSettings | VictimNodeSettings


class _Tagged:
    """A subscription's inbox for one node: puts (node index, delivery) on the shared queue."""

    __slots__ = ("_put", "index")

    def __init__(self, index: int, shared: queue.SimpleQueue[tuple[int, Delivery]]) -> None:
        self.index = index
        self._put = shared.put

    def put(self, delivery: Delivery) -> None:
        self._put((self.index, delivery))


class LocalHub:
    """The nodes' subscriptions, for handing each other's puts over in the process."""

    def __init__(self) -> None:
        self.pending: deque[tuple[int, Delivery]] = deque()
        self._subscriptions: list[tuple[zenoh.KeyExpr, str, int]] = []
        self._routes: dict[str, list[tuple[str, int]]] = {}

    def subscribe(self, key_expr: str, channel: str, index: int) -> None:
        self._subscriptions.append((zenoh.KeyExpr(key_expr), channel, index))
        self._routes.clear()

    def deliver(self, key: str, payload: bytes) -> None:
        """Queue `payload` for every node subscribed to a key expression matching `key`."""
        routes = self._routes.get(key)
        if routes is None:  # matched once per key: a run's keys are few and fixed
            ke = zenoh.KeyExpr(key)
            routes = self._routes[key] = [(channel, index) for expr, channel, index
                                          in self._subscriptions if expr.intersects(ke)]
        for channel, index in routes:
            self.pending.append((index, Delivery(channel, key, payload)))


class BusView:
    """One node's view of a shared `Bus`: its subscriptions deliver into the shared queue
    (other sessions' samples) and the hub (the other nodes' puts), tagged with the node;
    publishers, tokens and queries are the session's."""

    def __init__(self, bus: Bus, index: int,
                 shared: queue.SimpleQueue[tuple[int, Delivery]], hub: LocalHub) -> None:
        self._bus = bus
        self._index = index
        self._hub = hub
        self._tagged = _Tagged(index, shared)
        #: This node's unrecoverable losses (reported by the loop as the node's own).
        self.losses: queue.SimpleQueue[Any] = queue.SimpleQueue()

    def subscribe(self, key_expr: str, channel: str) -> None:
        self._hub.subscribe(key_expr, channel, self._index)
        self._bus.subscribe(key_expr, channel, inbox=self._tagged, losses=self.losses,
                            remote_only=True)

    def publish(self, key: str, message: Message) -> None:
        self.publish_raw(key, encode(message))

    def publish_raw(self, key: str, payload: bytes) -> None:
        self._bus.publish_raw(key, payload)
        self._hub.deliver(key, payload)

    def publish_once(self, key: str, message: Message) -> None:
        self.publish_once_raw(key, encode(message))

    def publish_once_raw(self, key: str, payload: bytes) -> None:
        self._bus.publish_once_raw(key, payload)
        self._hub.deliver(key, payload)

    def watch_liveliness(self, key_expr: str, channel: str) -> None:
        self._bus.watch_liveliness(key_expr, channel, inbox=self._tagged)

    def close(self) -> None:
        """The session is the process's: closed once, by `run_colocated`."""

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)


def _order(settings: Sequence[ColocatedSettings]) -> list[ColocatedSettings]:
    """The env last: its start waits for the others' liveliness, so they announce first."""
    return sorted(settings, key=lambda s: isinstance(s, EnvNodeSettings))


def build_colocated(settings: Sequence[ColocatedSettings], bus: Bus,
                    shared: queue.SimpleQueue[tuple[int, Delivery]], hub: LocalHub
                    ) -> list[Node]:
    """The nodes `settings` describe, each subscribed through its own view of `bus`."""
    from rlguard.services.runner import build_node

    kinds = [type(s).__name__ for s in settings]
    if len(set(kinds)) != len(kinds):
        msg = f"one node of each kind in a process, got {kinds}"
        raise ValueError(msg)
    run_ids = {s.run_id for s in settings}
    if len(run_ids) != 1:
        msg = f"colocated nodes serve one run, got {sorted(run_ids)}"
        raise ValueError(msg)
    return [build_node(s, cast(Bus, BusView(bus, i, shared, hub)))
            for i, s in enumerate(_order(settings))]


def run_colocated(settings: Sequence[ColocatedSettings], bus_settings: BusSettings,
                  stop: threading.Event | None = None,
                  started: Callable[[Node], None] | None = None) -> dict[str, NodeStats]:
    """Open one session, run the nodes on it until the env finishes (or every node did, or
    `stop`), close it; each node's counters by its name (`started` is told of each node once
    it announced itself)."""
    shared: queue.SimpleQueue[tuple[int, Delivery]] = queue.SimpleQueue()
    hub = LocalHub()
    with Bus(bus_settings) as bus:
        nodes = build_colocated(settings, bus, shared, hub)
        run_nodes(nodes, shared, hub, stop, started)
    return {node.name: node.stats for node in nodes}


def run_nodes(nodes: Sequence[Node], shared: queue.SimpleQueue[tuple[int, Delivery]],
              hub: LocalHub, stop: threading.Event | None = None,
              started: Callable[[Node], None] | None = None) -> None:
    """`Node.run` for several nodes on one thread, over the queue their views feed."""
    live: list[Node] = []
    try:
        for node in nodes:
            if node.metrics is not None and node._metrics_at is not None:
                node._metrics_at = (node.metrics.serve(*node._metrics_at), node._metrics_at[1])
            live.append(node)
            node.start()
            if started is not None:
                started(node)
        gc.freeze()  # as `Node.run`: what start-up built is never scanned again
        _loop(nodes, shared, hub, stop)
    finally:
        for node in live:
            node.stop()
            if node.metrics is not None:
                node.metrics.close()
        gc.unfreeze()


def _next(shared: queue.SimpleQueue[tuple[int, Delivery]], hub: LocalHub
          ) -> tuple[int, Delivery] | None:
    """The next delivery: the nodes' own puts first, else another session's (waiting at most
    a poll interval), else None."""
    if hub.pending:
        return hub.pending.popleft()
    try:
        return shared.get(timeout=_POLL_S)
    except queue.Empty:
        return None


def _loop(nodes: Sequence[Node], shared: queue.SimpleQueue[tuple[int, Delivery]],
          hub: LocalHub, stop: threading.Event | None) -> None:
    env = next((n for n in nodes if n.name == "env"), None)
    now = time.monotonic()
    last_activity = {id(node): now for node in nodes}
    running = [n for n in nodes if not n.finished]
    next_tick = now + _POLL_S
    while running and not (stop is not None and stop.is_set()):
        if env is not None and env.finished:
            log.info("colocated: the env finished; stopping %s",
                     ", ".join(n.name for n in running if n is not env) or "nothing else")
            return
        for node in running:
            node._report_losses()
        item = _next(shared, hub)
        now = time.monotonic()
        index, delivery = item if item is not None else (-1, None)
        if delivery is not None:
            node = nodes[index]
            if not node.finished:  # a stopped node's subscriptions still deliver: dropped
                last_activity[id(node)] = now
                node.dispatch(delivery)
        if delivery is None or now >= next_tick:
            # Every node's timers (deadlines, timeouts) at least once a poll interval, however
            # busy the others keep the queue.
            next_tick = now + _POLL_S
            for node in running:
                if delivery is None or node is not nodes[index]:
                    node.tick()
                if now - last_activity[id(node)] > node.idle_timeout_s:
                    log.info("%s: idle for %.0f s, stopping", node.name, node.idle_timeout_s)
                    node.finished = True
        running = [n for n in running if not n.finished]
