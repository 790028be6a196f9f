"""Monitor node throughput and per-step latency over a real zenoh bus on loopback.

Baseline, measured in the same run: an echo node that decodes each transition and republishes
it without scoring. The ratio shows what scoring costs on top of the bus and codec.
Run: `.venv/bin/python benchmarks/bench_bus.py [--transitions 5000]`.
"""

from __future__ import annotations

import argparse
import queue
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from monitor.features import TransitionLayout
from monitor.partition import fit_partition
from protocol import Keys, Transition
from protocol.codec import decode_as
from services.bus import Bus, Delivery
from services.demo import free_port
from services.nodes.base import Node
from services.runner import run_node
from services.settings import BusSettings, MonitorNodeSettings


class EchoNode(Node):
    """Decodes each perceived transition and republishes it on the score key (no scoring)."""

    name = "monitor"

    def __init__(self, bus: Bus, run_id: str) -> None:
        super().__init__(bus, run_id, idle_timeout_s=30)
        self.keys = Keys(run_id)
        bus.subscribe(self.keys.perceived_stream, "transition")

    def start(self) -> None:
        self.bus.announce(self.run_id, self.name)

    def handle(self, delivery: Delivery) -> None:
        message = decode_as(delivery.payload, Transition, state_dim=4)
        self.publish(self.keys.score, message)


def transitions(n: int, run_id: str) -> list[Transition]:
    rng = np.random.default_rng(0)
    return [
        Transition(run_id=run_id, episode=0, step=i, global_step=i,
                   s=rng.normal(size=4).tolist(), a=i % 2, s_next=rng.normal(size=4).tolist(),
                   r=1.0, terminated=False, truncated=False)
        for i in range(n)
    ]


def measure(client: BusSettings, run_id: str, n: int, pings: int) -> tuple[float, np.ndarray]:
    """(throughput in transitions/s, round-trip latencies in microseconds)."""
    keys = Keys(run_id)
    messages = transitions(n, run_id)
    with Bus(client) as bus:
        bus.subscribe(keys.score, "score")
        if bus.await_nodes(run_id, ["monitor"], timeout_s=20):
            raise RuntimeError("node did not come up")
        if not bus.await_subscribers(keys.perceived_stream, timeout_s=20):
            raise RuntimeError("nobody subscribes to the perceived stream")
        t0 = time.perf_counter()
        for message in messages:
            bus.publish(keys.perceived_stream, message)
        for _ in range(n):
            bus.inbox.get(timeout=30)
        throughput = n / (time.perf_counter() - t0)
        latencies = []
        for message in messages[:pings]:
            t1 = time.perf_counter()
            bus.publish(keys.perceived_stream, message)
            bus.inbox.get(timeout=30)
            latencies.append((time.perf_counter() - t1) * 1e6)
    return throughput, np.asarray(latencies)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--transitions", type=int, default=5000)
    parser.add_argument("--pings", type=int, default=500)
    parser.add_argument("--k", type=int, default=1024)
    args = parser.parse_args()

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = BusSettings(mode="client", connect=[endpoint])
    rng = np.random.default_rng(1)
    layout = TransitionLayout(4)
    partition = fit_partition(rng.normal(size=(20_000, layout.width)), args.k, seed=0,
                              env_id="bench", layout=layout, max_iter=30)
    partition = partition.with_calibration(rng.normal(size=(2000, layout.width)), 0.01)
    with tempfile.TemporaryDirectory() as tmp, \
            Bus(BusSettings(mode="router", listen=[endpoint], connect=[])):
        path = Path(tmp) / "bench.npz"
        partition.save(path)
        results = {}
        for label in ("echo (baseline)", f"monitor k={partition.k}"):
            stop = threading.Event()
            if label.startswith("echo"):
                def serve(stop: threading.Event = stop) -> None:
                    with Bus(client) as bus:
                        EchoNode(bus, "bench-echo").run(stop)
                run_id = "bench-echo"
            else:
                settings = MonitorNodeSettings(run_id="bench-mon", partition=path, bus=client)
                def serve(stop: threading.Event = stop,
                          settings: MonitorNodeSettings = settings) -> None:
                    run_node(settings, stop)
                run_id = "bench-mon"
            thread = threading.Thread(target=serve, daemon=True)
            thread.start()
            try:
                results[label] = measure(client, run_id, args.transitions, args.pings)
            except queue.Empty as exc:
                raise RuntimeError(f"{label}: replies stopped arriving") from exc
            finally:
                stop.set()
                thread.join(timeout=10)
    base_rate, base_lat = results["echo (baseline)"]
    for label, (rate, lat) in results.items():
        print(f"{label:18s} {rate:10,.0f} transitions/s ({rate / base_rate:4.2f}x baseline)   "
              f"round trip median {np.median(lat):7.0f} us  p99 {np.percentile(lat, 99):7.0f} us"
              f"  ({np.median(lat) / np.median(base_lat):4.2f}x baseline)")


if __name__ == "__main__":
    main()
