"""Does zenoh's shared memory shorten a hop for our messages? A raw echo over loopback, as in
`benchmarks/run.py` (client -> router -> client, 160 B payloads), with zenoh's defaults
against every session (router included) sending each put through shared memory.

zenoh 1.x has shared memory on by default, but only for messages of at least
`transport/shared_memory/transport_optimization/message_size_threshold` bytes (3072): our
transitions (~160 B) never use it. The trial lowers the threshold to 0 for the second turn.

Run: `.venv/bin/python benchmarks/shm_trial.py [--pings 2000] [--burst 5000]` (prints
round-trip p50/p99 in us and burst messages/s of each, in alternating turns).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import queue
import sys
import time

import numpy as np
import zenoh


def _config(mode: str, endpoint: str, shm: bool) -> zenoh.Config:
    config = zenoh.Config()
    side = "listen" if mode == "router" else "connect"
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5(f"{side}/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    if shm:  # every put through shared memory, whatever its size
        config.insert_json5("transport/shared_memory/enabled", "true")
        config.insert_json5(
            "transport/shared_memory/transport_optimization/message_size_threshold", "0")
    return config


def _echo(endpoint: str, shm: bool, ready: multiprocessing.Event) -> None:
    session = zenoh.open(_config("client", endpoint, shm))
    pub = session.declare_publisher("trial/back", express=True,
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    done = multiprocessing.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if payload == b"stop":
            done.set()
            return
        pub.put(payload)

    session.declare_subscriber("trial/out", on_sample)
    ready.set()
    done.wait(timeout=300)
    session.close()


def turn(shm: bool, pings: int, burst: int, port: int) -> dict[str, float]:
    endpoint = f"tcp/127.0.0.1:{port}"
    router = zenoh.open(_config("router", endpoint, shm))
    ctx = multiprocessing.get_context("spawn")
    ready = ctx.Event()
    proc = ctx.Process(target=_echo, args=(endpoint, shm, ready), daemon=True)
    proc.start()
    session = zenoh.open(_config("client", endpoint, shm))
    inbox: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    session.declare_subscriber("trial/back", lambda s: inbox.put(s.payload.to_bytes()))
    pub = session.declare_publisher("trial/out", express=True,
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        if not ready.wait(timeout=60):
            raise RuntimeError("the echo did not come up")
        time.sleep(0.5)  # its subscription reached the router
        payload = bytes(range(160))
        rtts = []
        for i in range(pings + 100):
            t0 = time.perf_counter()
            pub.put(payload)
            inbox.get(timeout=10)
            if i >= 100:  # warm
                rtts.append((time.perf_counter() - t0) * 1e6)
        t0 = time.perf_counter()
        for _ in range(burst):
            pub.put(payload)
        for _ in range(burst):
            inbox.get(timeout=10)
        rate = burst / (time.perf_counter() - t0)
        pub.put(b"stop")
    finally:
        proc.join(timeout=10)
        if proc.is_alive():
            proc.terminate()
        session.close()
        router.close()
    return {"rtt_p50_us": float(np.median(rtts)), "rtt_p99_us": float(np.percentile(rtts, 99)),
            "per_s": rate}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pings", type=int, default=2000)
    parser.add_argument("--burst", type=int, default=5000)
    parser.add_argument("--turns", type=int, default=3)
    args = parser.parse_args()
    from rlguard.services.demo import free_port

    for k in range(args.turns):
        for shm in (False, True):
            r = turn(shm, args.pings, args.burst, free_port())
            print(f"turn {k} {'shm    ' if shm else 'default'}: rtt p50 {r['rtt_p50_us']:6.1f} us"
                  f"  p99 {r['rtt_p99_us']:6.1f} us  burst {r['per_s']:8,.0f} msg/s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
