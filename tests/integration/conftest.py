"""A real zenoh bus on loopback: one router session per test, nodes as client sessions."""

from __future__ import annotations

import contextlib
import io
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from rlguard.protocol import Message, ProtocolError, decode
from rlguard.services.bus import Bus, Delivery
from rlguard.services.demo import free_port
from rlguard.services.nodes.base import NodeStats
from rlguard.services.runner import NodeSettings, run_node
from rlguard.services.settings import BusSettings, MonitorNodeSettings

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


@contextlib.contextmanager
def wildcard_monitor(hub: Hub, partition: Path, idle_timeout_s: float = 60
                     ) -> Iterator[threading.Event]:
    """A monitor node for every run (`run_id="*"`), in a thread, as a long-lived deployment
    would run one. Setting the yielded event stops it (the monitor is lost)."""
    stop = threading.Event()
    settings = MonitorNodeSettings(run_id="*", partition=partition, bus=hub.client(),
                                   idle_timeout_s=idle_timeout_s)
    thread = threading.Thread(target=run_node, args=(settings, stop), daemon=True)
    thread.start()
    try:
        yield stop
    finally:
        stop.set()
        thread.join(timeout=10)
    assert not thread.is_alive()


@pytest.fixture
def hub() -> Iterator[Hub]:
    with running_hub() as h:
        yield h


SHIPPED = Path(__file__).resolve().parents[2] / "monitor" / "partitions"


@pytest.fixture(scope="session")
def cartpole_partition() -> Path:
    """The shipped CartPole partition, served with the thresholds it was calibrated with."""
    path = SHIPPED / "cartpole.npz"
    assert path.exists(), "run `make partitions` to fit the shipped partitions"
    return path


@pytest.fixture(scope="session")
def pendulum_partition(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`rlguard collect` + `rlguard fit` on random Pendulum episodes, its calibrated rule."""
    from rlguard.services.cli import main as rlguard

    out = tmp_path_factory.mktemp("pendulum")
    clean, partition = out / "clean.npz", out / "pendulum.npz"
    with contextlib.redirect_stdout(io.StringIO()):
        assert rlguard(["collect", "--env", "Pendulum-v1", "--policy", "random",
                        "--episodes", "100", "--seed", "1", "--out", str(clean),
                        "--no-progress"]) == 0
        assert rlguard(["fit", "--data", str(clean), "--k", "128", "--scaling", "standard",
                        "--holdout-fraction", "0.5", "--target-rate", "0.01",
                        # No dynamics score: a default test trains no network.
                        "--scores", "centroid,mahalanobis", "--out", str(partition)]) == 0
    return partition
