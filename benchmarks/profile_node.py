"""The monitor node's `handle` in a hot loop, without a bus: where a message's time goes.

Feeds the node the benchmark's payloads (real clean transitions, `benchmarks/run.py`), one
message per transition and blocks of 64, through a bus that drops what it is given. It prints
microseconds per message and rows per second, then the `cProfile` of 1000 messages of each kind
(top functions by own time).

Run: `.venv/bin/python benchmarks/profile_node.py [--domain acrobot] [--top 14]`.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from run import block_payloads, stream_payloads

from rlguard.monitor.partition import Partition
from rlguard.protocol import Keys
from rlguard.services.bus import Delivery
from rlguard.services.demo import shipped_partition
from rlguard.services.nodes.monitor_node import MonitorNode
from rlguard.services.settings import MonitorNodeSettings


class DroppingBus:
    """What a node needs of a bus, keeping nothing: the node's own work is what is timed."""

    def prepare(self, *keys: str) -> None: ...
    def subscribe(self, key: str, channel: str) -> None: ...
    def watch_liveliness(self, key: str, channel: str) -> None: ...
    def announce(self, *args: Any) -> None: ...
    def publish(self, key: str, message: Any) -> None: ...
    def publish_raw(self, key: str, payload: bytes) -> None: ...


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domain", default="acrobot", help="a shipped partition's name")
    parser.add_argument("--top", type=int, default=14, help="profile lines to print")
    args = parser.parse_args()
    path = shipped_partition(args.domain)
    partition = Partition.load(path)
    node = MonitorNode(MonitorNodeSettings(run_id="bench", partition=path),
                       DroppingBus(), partition)  # type: ignore[arg-type]
    key = Keys("bench").perceived_stream

    def deliveries(kind: str, session: str) -> list[Delivery]:
        # A monitor scores a (session, step) once: each pass sends its own session.
        payloads = (stream_payloads(partition, "bench", 5000, session=session)
                    if kind == "per-step" else
                    block_payloads(partition, "bench", 64_000, 64, session=session))
        return [Delivery("stream", key, b) for b in payloads]

    for name, rows in (("per-step", 1), ("block of 64", 64)):
        for d in deliveries(name, f"{name}-warm")[:50]:  # warm: kernels loaded, caches filled
            node.handle(d)
        timed = deliveries(name, f"{name}-timed")
        t0 = time.perf_counter()
        for d in timed:
            node.handle(d)
        dt = time.perf_counter() - t0
        print(f"{name}: {dt / len(timed) * 1e6:.1f} us a message, "
              f"{len(timed) * rows / dt:,.0f} rows/s")
        profiled = deliveries(name, f"{name}-profiled")[:1000]
        profile = cProfile.Profile()
        profile.enable()
        for d in profiled:
            node.handle(d)
        profile.disable()
        pstats.Stats(profile).sort_stats("tottime").print_stats(args.top)
    return 0


if __name__ == "__main__":
    sys.exit(main())
