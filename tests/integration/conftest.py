"""A real zenoh bus on loopback: one router session per test, nodes as client sessions."""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pytest

from monitor.features import TransitionLayout
from monitor.partition import fit_partition
from protocol import Message, ProtocolError, decode
from services.bus import Bus, Delivery
from services.demo import free_port
from services.nodes.base import NodeStats
from services.runner import NodeSettings, run_node
from services.settings import BusSettings
from simulators.domains import make_env
from simulators.victims import load_victim

TEST_TIMEOUT_S = 60.0


@dataclass
class Hub:
    """The test's router session; also an observer of everything on the bus."""

    bus: Bus
    endpoint: str
    threads: list[threading.Thread] = field(default_factory=list)
    results: dict[str, NodeStats] = field(default_factory=dict)
    stop: threading.Event = field(default_factory=threading.Event)
    undecodable: int = 0

    def client(self) -> BusSettings:
        return BusSettings(mode="client", connect=[self.endpoint])

    def start(self, name: str, settings: NodeSettings) -> None:
        def target() -> None:
            self.results[name] = run_node(settings, self.stop)

        thread = threading.Thread(target=target, name=f"node-{name}", daemon=True)
        thread.start()
        self.threads.append(thread)

    def collect(self, until: Callable[[list[tuple[str, Message]]], bool],
                timeout_s: float = TEST_TIMEOUT_S) -> list[tuple[str, Message]]:
        """Messages seen by the hub (channel, message) until `until` holds or the timeout."""
        seen: list[tuple[str, Message]] = []
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not until(seen):
            try:
                delivery: Delivery = self.bus.inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                seen.append((delivery.channel, decode(delivery.payload)))
            except ProtocolError:
                self.undecodable += 1  # the tests' own garbage, seen by the observer too
        return seen


@contextlib.contextmanager
def running_hub(**router: object) -> Iterator[Hub]:
    """A router session on a free loopback port (extra router settings from `router`)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus(BusSettings(mode="router", listen=[endpoint], connect=[], **router))
    h = Hub(bus, endpoint)
    try:
        yield h
    finally:
        h.stop.set()
        for thread in h.threads:
            thread.join(timeout=10)
        bus.close()
    assert not any(t.is_alive() for t in h.threads), "a node thread did not stop"


@pytest.fixture
def hub() -> Iterator[Hub]:
    with running_hub() as h:
        yield h


@pytest.fixture(scope="session")
def cartpole_partition(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small partition of clean CartPole transitions, calibrated to the clean maximum."""
    victim = load_victim("cartpole")
    env = make_env("cartpole", seed=500)
    rows, episodes = [], []
    for episode in range(12):
        obs, _ = env.reset(seed=500 + episode)
        done = False
        while not done:
            action = victim.act(obs)
            nxt, reward, terminated, truncated, _ = env.step(action)
            rows.append(np.concatenate([obs, [action], nxt, [reward]]))
            episodes.append(episode)
            obs, done = nxt, terminated or truncated
    X = np.asarray(rows)
    partition = fit_partition(X, 32, seed=0, env_id="cartpole", layout=TransitionLayout(4))
    # Threshold well above the clean maximum: clean test episodes must not be halted.
    partition = partition.with_calibration(X, 0.0).with_sequential(X, np.array(episodes), 0.0)
    cal = partition.calibration
    assert cal is not None
    path = tmp_path_factory.mktemp("partition") / "cartpole.npz"
    replace(partition, calibration=replace(cal, threshold=3.0 * cal.threshold)).save(path)
    return path
