"""Every performance figure in one run, each next to its baseline measured in the same run.

Scoring (the shipped Acrobot partition, k = 1024, width 14) against scikit-learn's
`KMeans.predict`; one row through every shipped partition's deployed detector, each -any
partition's also with its dynamics ensemble cut to the first member; k-means fitting
(k = 1024 on 25k x 14) against scikit-learn's float64 fit;
the bus on loopback: a raw echo (bytes republished undecoded, the bus's limit in Python), the
monitor one message per transition, the monitor on batches of transitions in one and two
processes; the gated demo (steps/s as the demo itself reports it: over its running loop). `lost`
is published minus scored over every throughput run. The raw echo and the monitor are measured
in turns, best of `--repeats` each.

Run: `.venv/bin/python benchmarks/run.py --json bench.json [--transitions 5000]`.
Writes a flat list of {name, value, unit} measurements, then one {name, value, unit, target,
met} per target (a ratio against its baseline, or the figure itself), and prints both. The
per-step target is judged on every shipped partition's deployed detector
(`deployed_step_us_<partition>`), the ensemble's ratio on each -any partition's deployed
detector against its first member alone (`one_member_step_us_<domain>-any`).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import queue
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rlguard.monitor.detector import Detector
from rlguard.monitor.nearest import exact_sq
from rlguard.monitor.partition import Partition, run_kmeans
from rlguard.monitor.scores import DynamicsScore
from rlguard.protocol import Control, Keys, Transition, TransitionBlock, encode
from rlguard.services.bus import Bus
from rlguard.services.demo import free_port, shipped_partition
from rlguard.services.settings import BusSettings, DemoSettings, MonitorNodeSettings

DOMAIN = "acrobot"
DOMAINS = ("acrobot", "cartpole", "mountaincar", "grid")
SHIPPED = (*DOMAINS, *(f"{d}-any" for d in DOMAINS))  # every file in monitor/partitions/
Record = dict[str, Any]


def record(records: list[Record], name: str, value: float, unit: str, **extra: Any) -> float:
    records.append({"name": name, "value": float(value), "unit": unit, **extra})
    return float(value)


def best_time(fn: Callable[[], object], repeats: int = 3) -> float:
    """The least disturbed of `repeats` runs (the machine is shared)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


_CLEAN: dict[str, np.ndarray] = {}


def clean_rows(partition: Partition, n: int, seed: int) -> np.ndarray:
    """`n` raw rows of real clean transitions: the domain's shipped victim, greedy.

    Collected once per domain (episodes from env seed 90000) and taken from offset `seed` x
    997 on, wrapping around, so the parts of a run get different rows. Real transitions, so
    nearest-centroid searches meet the distances and near ties they meet in service; the
    deployed detectors raise about as many alarms as on any clean stream (a handful).
    """
    from rlguard.simulators.collect import collect_clean
    from rlguard.simulators.victims import load_victim

    domain = partition.env_id  # our domain's name (rlguard.simulators.domains)
    if domain not in _CLEAN:
        victim = load_victim(domain)
        parts, total = [], 0
        while total < 25_600:  # the largest part (25k rows); blocks wrap around
            batch = collect_clean(victim, domain, 50, seed=90_000 + total, progress=False)
            parts.append(partition.layout.vectorize(batch.s, batch.a, batch.s_next, batch.r))
            total += len(parts[-1])
        _CLEAN[domain] = np.vstack(parts)
    X = _CLEAN[domain]
    take = (seed * 997 + np.arange(n)) % len(X)
    return X[take]


# -- scoring ----------------------------------------------------------------------------------

def bench_scoring(records: list[Record], rows: int, single: int) -> None:
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits

    # One thread for both, as the monitor node runs (threads only spin on a shared box): BLAS
    # for ours, and OpenMP too, which scikit-learn's predict otherwise spreads over every core.
    with threadpool_limits(limits=1):
        _bench_scoring(records, rows, single, KMeans)


def _bench_scoring(records: list[Record], rows: int, single: int, KMeans: type) -> None:
    partition = Partition.load(shipped_partition(DOMAIN))
    X = clean_rows(partition, rows, seed=0)
    Z = partition.transform(X)
    kmeans = KMeans(n_clusters=partition.k, n_init=1, max_iter=1).fit(partition.centroids)
    kmeans.cluster_centers_ = partition.centroids.copy()

    t_sk = best_time(lambda: kmeans.predict(Z))
    t_ours = best_time(lambda: partition.nearest(Z))
    record(records, "sklearn_predict_batch_per_s", rows / t_sk, "rows/s")
    record(records, "score_batch_per_s", rows / t_ours, "rows/s")
    # Exactness: the brute-force argmin of the direct distance, lowest index on ties.
    check = Z[:2000]
    d2 = np.stack([exact_sq(check, np.broadcast_to(c, check.shape)) for c in
                   partition.centroids], axis=1)
    brute = d2.argmin(axis=1)
    dist, nearest = partition.nearest(check)
    mismatched = int(np.sum(nearest != brute)) + int(np.sum(dist != np.sqrt(d2.min(axis=1))))
    record(records, "score_batch_mismatches_vs_brute_force", mismatched, "rows")
    one_by_one = np.array([partition.nearest(z[None, :])[1][0] for z in check[:500]])
    record(records, "score_one_mismatches_vs_batch", int(np.sum(one_by_one != nearest[:500])),
           "rows")

    few_z = Z[:single]
    t_sk_one = best_time(lambda: [kmeans.predict(z[None, :]) for z in few_z])
    record(records, "sklearn_predict_one_us", t_sk_one / single * 1e6, "us")
    paper = Detector(partition, "centroid/paper").stream()
    paper.reset(0)
    few_x = X[:single]
    t_one = best_time(lambda: [paper.score_one(x) for x in few_x])
    record(records, "paper_rule_step_us", t_one / single * 1e6, "us")
    # What a monitor serving each shipped partition pays per step: its deployed detector, one
    # row at a time, as the node runs it. The per-step target is judged on these.
    for name in SHIPPED:
        part = partition if name == DOMAIN else Partition.load(shipped_partition(name))
        stream = Detector(part).stream()
        stream.reset(0)
        xs = clean_rows(part, single, seed=1)
        t_det = best_time(lambda s=stream, xs=xs: [s.score_one(x) for x in xs])
        record(records, f"deployed_step_us_{name}", t_det / single * 1e6, "us",
               detector=part.deployed)
        if name.endswith("-any"):  # the ensemble against its first member alone
            stream = Detector(first_member(part)).stream()
            stream.reset(0)
            t_one = best_time(lambda s=stream, xs=xs: [s.score_one(x) for x in xs])
            record(records, f"one_member_step_us_{name}", t_one / single * 1e6, "us",
                   detector=part.deployed)
        else:
            det = Detector(part)
            batch = clean_rows(part, rows, seed=2)
            episodes = np.repeat(np.arange(rows // 500 + 1), 500)[:rows]
            t_batch = best_time(lambda d=det, b=batch, e=episodes: d.score_episodes(b, e),
                                repeats=2)
            record(records, f"deployed_batch_per_s_{name}", rows / t_batch, "rows/s",
                   detector=part.deployed)


def first_member(partition: Partition) -> Partition:
    """The partition with its dynamics model cut to the ensemble's first member and one
    global residual scale: the single network an ensemble's cost is compared with."""
    dyn = partition.score_models["dynamics"]
    if not isinstance(dyn, DynamicsScore):
        msg = f"partition {partition.partition_id} has no dynamics model"
        raise TypeError(msg)
    one = replace(dyn, weights=[w[0] for w in dyn.weights], biases=[b[0, 0] for b in dyn.biases],
                  cluster_scale=None, candidates=1)
    return replace(partition, score_models={**partition.score_models, "dynamics": one})


def bench_fit(records: list[Record], rows: int, k: int, max_iter: int) -> None:
    """Our fit (`run_kmeans`: scikit-learn's KMeans on the distinct rows in float32) against
    scikit-learn's float64 fit: as each runs by default (OpenMP threads), then both held to
    one thread (OpenMP and BLAS)."""
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(3)
    X = rng.normal(size=(rows, 14))
    for suffix, threads in (("", None), ("_1thread", 1)):
        with threadpool_limits(limits=threads):
            t0 = time.perf_counter()
            km = KMeans(n_clusters=k, n_init=1, max_iter=max_iter, random_state=0,
                        algorithm="lloyd").fit(X)
            record(records, f"sklearn_fit{suffix}_s", time.perf_counter() - t0, "s")
            t0 = time.perf_counter()
            _, _, inertia = run_kmeans(X, k, seed=0, max_iter=max_iter)
            record(records, f"fit{suffix}_s", time.perf_counter() - t0, "s")
        if not suffix:
            record(records, "sklearn_fit_inertia", km.inertia_, "")
            record(records, "fit_inertia", inertia, "")



def bench_fit_pendulum(records: list[Record], workdir: Path) -> None:
    """The README's fit as a user runs it (issue #23): `rlguard collect` of 200 random
    Pendulum-v1 episodes, then `rlguard fit --k 128 --scaling standard --holdout-fraction 0.5`
    (20,000 fit transitions), timed as a whole process; beside it the k-means alone on the same
    rows, the paper's whole fit."""
    data, out = workdir / "pendulum-clean.npz", workdir / "pendulum.npz"
    rlguard = [sys.executable, "-m", "rlguard"]
    subprocess.run([*rlguard, "collect", "--env", "Pendulum-v1", "--policy", "random",
                    "--episodes", "200", "--seed", "0", "--out", str(data), "--no-progress"],
                   check=True, capture_output=True, timeout=600)
    t0 = time.perf_counter()
    subprocess.run([*rlguard, "fit", "--data", str(data), "--k", "128", "--scaling", "standard",
                    "--holdout-fraction", "0.5", "--target-rate", "0.01", "--out", str(out)],
                   check=True, capture_output=True, timeout=1800)
    record(records, "fit_pendulum_s", time.perf_counter() - t0, "s")
    with np.load(data) as z:
        fit_eps = np.unique(z["episode"])[:100]
        keep = np.isin(z["episode"], fit_eps)
        X = np.column_stack([z["s"], z["a"].reshape(len(z["episode"]), -1), z["s_next"],
                             z["r"]])[keep]
    X = (X - X.mean(axis=0)) / X.std(axis=0)
    t0 = time.perf_counter()
    run_kmeans(X, 128, seed=0)
    record(records, "fit_pendulum_kmeans_s", time.perf_counter() - t0, "s", rows=len(X))


# -- the bus ----------------------------------------------------------------------------------

def _raw_echo(endpoint: str, run_id: str) -> None:
    """Republish every perceived payload on the score key, undecoded (the bus's own cost)."""
    keys = Keys(run_id)
    with Bus(BusSettings(mode="client", connect=[endpoint])) as bus:
        bus.prepare(keys.score)
        bus.subscribe(keys.perceived_stream, "stream")
        bus.subscribe(keys.control("monitor"), "control")
        bus.announce(run_id, "monitor")
        while True:
            delivery = bus.inbox.get()
            if delivery.channel == "control":
                return
            bus.publish_raw(keys.score, delivery.payload)


def _monitor(endpoint: str, run_id: str, partition: str, share: str = "") -> None:
    from rlguard.services.runner import run_node

    run_node(MonitorNodeSettings(run_id=run_id, partition=Path(partition),
                                 bus=BusSettings(mode="client", connect=[endpoint]),
                                 idle_timeout_s=120, share_runs=bool(share)))


class Served:
    """A node in its own process (as deployed), stopped through the bus."""

    def __init__(self, target: Callable[..., None], *args: str) -> None:
        ctx = multiprocessing.get_context("spawn")
        self.process = ctx.Process(target=target, args=args, daemon=True)
        self.process.start()

    def stop(self, bus: Bus, run_id: str) -> None:
        key = Keys(run_id).control("monitor")
        bus.publish(key, Control(run_id=_concrete(run_id), command="stop"))
        self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout=5)
        # A subscriber that joins later fetches a publisher's cache (heartbeat recovery of a
        # publisher it has never seen): the next monitor would replay this stop.
        bus.release(key)


def _concrete(run_id: str) -> str:
    return "bench" if run_id == "*" else run_id


def stream_payloads(partition: Partition, run_id: str, n: int,
                    session: str | None = None) -> list[bytes]:
    """`n` transitions of one stream. A monitor scores a (session, step) once and refuses it
    again: each turn of a benchmark sends its own session."""
    X = clean_rows(partition, n, seed=4)
    sd = partition.layout.state_dim
    return [encode(Transition(run_id=run_id, episode=0, step=i, global_step=i,
                              s=x[:sd].tolist(), a=round(x[sd]),
                              s_next=x[sd + 1 : 2 * sd + 1].tolist(), r=-1.0,
                              terminated=False, truncated=False, session=session))
            for i, x in enumerate(X)]


def block_payloads(partition: Partition, run_id: str, n: int, lanes: int,
                   session: str | None = None) -> list[bytes]:
    """Blocks of `lanes` rows, one per lane: a vectorised env's steps, `n` rows in all."""
    X = clean_rows(partition, n, seed=5)
    sd = partition.layout.state_dim
    out = []
    for start in range(0, n - lanes + 1, lanes):
        x = X[start : start + lanes]
        step = start // lanes
        out.append(encode(TransitionBlock.pack(
            run_id, lane=np.arange(lanes), episode=np.zeros(lanes), step=np.full(lanes, step),
            global_step=np.full(lanes, step), s=x[:, :sd], a=x[:, sd],
            s_next=x[:, sd + 1 : 2 * sd + 1], r=x[:, 2 * sd + 1],
            terminated=np.zeros(lanes), truncated=np.zeros(lanes), session=session)))
    return out


def drain(bus: Bus, expected: int, timeout_s: float, channel: str, rows: int = 1) -> int:
    """Rows answered on `channel` (`rows` per reply), waiting at most `timeout_s` after the
    last reply. Replies on the bench's other subscriptions are not counted: a monitor that
    joins late replays publishers' caches (see the report), and scores them again."""
    got = 0
    while got < expected:
        try:
            delivery = bus.inbox.get(timeout=timeout_s)
        except queue.Empty:
            break
        if delivery.channel == channel:
            got += rows
    return got


def throughput_and_rtt(bus: Bus, key: str, payloads: list[bytes], pings: list[bytes],
                       channel: str) -> tuple[float, np.ndarray, int]:
    """(replies/s over a burst, round trips in us one at a time, lost); `pings` are the
    stream's next steps."""
    t0 = time.perf_counter()
    for payload in payloads:
        bus.publish_raw(key, payload)
    got = drain(bus, len(payloads), timeout_s=10, channel=channel)
    rate = got / (time.perf_counter() - t0)
    lost = len(payloads) - got
    rtts = []
    for payload in pings:
        t1 = time.perf_counter()
        bus.publish_raw(key, payload)
        if drain(bus, 1, timeout_s=10, channel=channel) != 1:
            lost += 1
            continue
        rtts.append((time.perf_counter() - t1) * 1e6)
    return rate, np.asarray(rtts), lost


def bench_batched(records: list[Record], endpoint: str, bus: Bus, n: int, lanes: int,
                  repeats: int) -> int:
    """The monitor on blocks of `lanes` transitions: rows scored per second (the best of
    `repeats` turns), rows lost."""
    partition = Partition.load(shipped_partition(DOMAIN))
    run_id = "bench-batched"
    keys = Keys(run_id)
    node = Served(_monitor, endpoint, run_id, str(shipped_partition(DOMAIN)))
    bus.subscribe(keys.score, "batched")
    bus.prepare(keys.perceived_stream, keys.control("monitor"))
    if bus.await_nodes(run_id, ["monitor"], timeout_s=60):
        raise RuntimeError("batched: the monitor did not come up")
    bus.await_subscribers(keys.perceived_stream, timeout_s=20)
    turns = [block_payloads(partition, run_id, n, lanes, session=f"turn-{k}")
             for k in range(repeats)]
    rate, lost = 0.0, 0
    try:
        for payloads in turns:  # the best turn, as for its raw echo baseline
            t0 = time.perf_counter()
            for payload in payloads:
                bus.publish_raw(keys.perceived_stream, payload)
            got = drain(bus, len(payloads) * lanes, timeout_s=10, channel="batched", rows=lanes)
            rate = max(rate, got / (time.perf_counter() - t0))
            lost += len(payloads) * lanes - got
    finally:
        node.stop(bus, run_id)
        bus.release(keys.perceived_stream)
    record(records, "monitor_batched_per_s", rate, "transitions/s")
    record(records, "monitor_batched_block_rows", lanes, "rows")
    return lost


def bench_scaleout(records: list[Record], endpoint: str, bus: Bus, n: int, lanes: int,
                   runs: int) -> int:
    """Sharing wildcard monitors (1, then 2 processes) behind a mesh of two routers: rows/s.

    Monitor i connects to router i % 2 (the second router connects to the first), the client
    to the first; `runs` runs send blocks in turn, each run scored by one monitor.
    """
    partition = Partition.load(shipped_partition(DOMAIN))
    path = str(shipped_partition(DOMAIN))
    second = f"tcp/127.0.0.1:{free_port()}"
    lost = 0
    with Bus(BusSettings(mode="router", listen=[second], connect=[endpoint])):
        for procs in (1, 2):
            run_ids = [f"fleet{procs}-{i}" for i in range(runs)]
            nodes = [Served(_monitor, (endpoint, second)[i % 2], "*", path, "share")
                     for i in range(procs)]
            member_key = Keys.any_run().monitor_member("*", "*", "*")
            deadline = time.monotonic() + 60
            # Exactly these members: a stopped one still counted would keep its runs unscored.
            while len(list(bus.session.liveliness().get(member_key, timeout=1))) != procs:
                if time.monotonic() > deadline:
                    codes = [node.process.exitcode for node in nodes]
                    msg = f"scale-out: the monitors did not come up (exit codes {codes})"
                    raise RuntimeError(msg)
            for run_id in run_ids:
                bus.subscribe(Keys(run_id).score, f"fleet{procs}")
                bus.prepare(Keys(run_id).perceived_stream)
                bus.await_subscribers(Keys(run_id).perceived_stream, timeout_s=20)
            time.sleep(1.0)  # every member has seen the others' tokens
            per_run = max(lanes, n // runs)
            payloads = {r: block_payloads(partition, r, per_run, lanes) for r in run_ids}
            sent = sum(len(p) for p in payloads.values()) * lanes
            try:
                t0 = time.perf_counter()
                for i in range(max(len(p) for p in payloads.values())):
                    for run_id in run_ids:
                        bus.publish_raw(Keys(run_id).perceived_stream, payloads[run_id][i])
                got = drain(bus, sent, timeout_s=10, channel=f"fleet{procs}", rows=lanes)
                rate = got / (time.perf_counter() - t0)
            finally:
                for node in nodes:
                    node.stop(bus, "*")
                bus.release(*(Keys(r).perceived_stream for r in run_ids))
            lost += sent - got
            name = "monitor_2proc_batched_per_s" if procs == 2 else "monitor_mesh_batched_per_s"
            record(records, name, rate, "transitions/s")
    return lost


def bench_bus(records: list[Record], n: int, pings: int, batched: int, lanes: int,
              repeats: int) -> int:
    """The raw echo and the monitor up together, measured in turn `repeats` times: each
    figure is the best of its runs (the least disturbed, as `best_time`; the machine is
    shared and its load moves within seconds)."""
    partition = Partition.load(shipped_partition(DOMAIN))
    path = str(shipped_partition(DOMAIN))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = BusSettings(mode="client", connect=[endpoint])
    lost_total = 0
    with Bus(BusSettings(mode="router", listen=[endpoint], connect=[])), Bus(client) as bus:
        served: dict[str, tuple[Served, Keys, list[bytes]]] = {}
        try:
            for label, target in (("raw_echo", _raw_echo), ("monitor", _monitor)):
                run_id = f"bench-{label.replace('_', '-')}"
                keys = Keys(run_id)
                args = (endpoint, run_id) if target is _raw_echo else (endpoint, run_id, path)
                served[label] = (Served(target, *args), keys, [
                    stream_payloads(partition, run_id, n + pings, session=f"turn-{k}")
                    for k in range(repeats)])
                bus.subscribe(keys.score, label)
                bus.prepare(keys.perceived_stream, keys.control("monitor"))
                if bus.await_nodes(run_id, ["monitor"], timeout_s=60):
                    msg = f"{label}: the node did not come up"
                    raise RuntimeError(msg)
                bus.await_subscribers(keys.perceived_stream, timeout_s=20)
            best: dict[str, list[float]] = {}
            for k in range(repeats):
                for label, (_, keys, turns) in served.items():
                    rate, rtts, lost = throughput_and_rtt(bus, keys.perceived_stream,
                                                          turns[k][:n], turns[k][n:], label)
                    lost_total += lost
                    figures = [rate, float(np.median(rtts)), float(np.percentile(rtts, 99))]
                    old = best.get(label)
                    best[label] = figures if old is None else [
                        max(figures[0], old[0]), min(figures[1], old[1]),
                        min(figures[2], old[2])]
        finally:
            for node, keys, _ in served.values():
                node.stop(bus, keys.run_id)
                bus.release(keys.perceived_stream)
        for label, (rate, p50, p99) in best.items():
            record(records, f"{label}_per_s", rate, "transitions/s")
            record(records, f"{label}_rtt_p50_us", p50, "us")
            record(records, f"{label}_rtt_p99_us", p99, "us")
        record(records, "bus_repeats", repeats, "runs")
        lost_total += bench_batched(records, endpoint, bus, batched, lanes, repeats)
        lost_total += bench_scaleout(records, endpoint, bus, batched, lanes, runs=8)
    return lost_total


def bench_vector_env(records: list[Record], steps: int, lanes: int) -> None:
    """Gated `MonitoredEnv` against gated `MonitoredVectorEnv` (one block per step), rows/s."""
    import gymnasium as gym

    from rlguard.services.client import MonitoredEnv, MonitoredVectorEnv
    from rlguard.simulators.domains import make_env

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = BusSettings(mode="client", connect=[endpoint])
    with Bus(BusSettings(mode="router", listen=[endpoint], connect=[])), Bus(client) as bus:
        node = Served(_monitor, endpoint, "*", str(shipped_partition(DOMAIN)))
        try:
            env = MonitoredEnv(make_env(DOMAIN), run_id="bench-env", connect=[endpoint])
            env.reset(seed=0)
            t0 = time.perf_counter()
            for _ in range(steps):
                _, _, terminated, truncated, _ = env.step(env.action_space.sample())
                if terminated or truncated:
                    env.reset()
            record(records, "guarded_env_per_s", steps / (time.perf_counter() - t0),
                   "transitions/s")
            env.close()
            vector = MonitoredVectorEnv(
                gym.vector.SyncVectorEnv([lambda: make_env(DOMAIN)] * lanes),
                run_id="bench-vector", connect=[endpoint])
            vector.reset(seed=0)
            rows, t0 = 0, time.perf_counter()
            for _ in range(steps):
                _, _, _, _, infos = vector.step(vector.action_space.sample())
                rows += sum("global_step" in r for r in infos["rlguard"])
            record(records, "guarded_vector_env_per_s", rows / (time.perf_counter() - t0),
                   "transitions/s")
            record(records, "guarded_vector_env_lanes", lanes, "sub-envs")
            vector.close()
        finally:
            node.stop(bus, "*")


def bench_demo(records: list[Record]) -> None:
    import io

    from rlguard.services.demo import run_demo

    summary = run_demo(DemoSettings(domain=DOMAIN, clean_episodes=6, attack_episodes=1),
                       out=io.StringIO())
    # The demo's own figure: scores after the first over the time from the first to the last.
    record(records, "demo_steps_per_s", summary["timings_s"]["steps_per_s"], "steps/s")
    record(records, "demo_steps", summary["scores_received"], "steps")
    record(records, "demo_startup_s", summary["timings_s"]["startup"], "s")


# -- report -----------------------------------------------------------------------------------

RATIOS = (
    ("monitor_per_s", "raw_echo_per_s", ">=", 0.5),
    ("monitor_rtt_p99_us", "raw_echo_rtt_p99_us", "<=", 1.5),
    ("monitor_batched_per_s", "raw_echo_per_s", ">=", 5.0),
    ("monitor_2proc_batched_per_s", "monitor_mesh_batched_per_s", ">=", 1.0),
    ("score_batch_per_s", "sklearn_predict_batch_per_s", ">=", 2.0),
    ("fit_s", "sklearn_fit_s", "<=", 1.0),
    ("fit_1thread_s", "sklearn_fit_1thread_s", "<=", 1.0),
    ("fit_inertia", "sklearn_fit_inertia", "<=", 1.01),
    ("guarded_vector_env_per_s", "guarded_env_per_s", ">=", 5.0),
    *((f"deployed_step_us_{d}-any", f"one_member_step_us_{d}-any", "<=", 2.0) for d in DOMAINS),
)
# The per-step target holds for what a monitor serves: every shipped partition's deployed
# detector (the paper rule's `paper_rule_step_us` is recorded, not judged: nothing deploys it).
ABSOLUTE = (
    *((f"deployed_step_us_{name}", "<=", 15.0) for name in SHIPPED),
    ("demo_steps_per_s", ">=", 1000.0),
    ("lost", "<=", 0),
)


def judge(records: list[Record]) -> list[Record]:
    """One record per target whose figures were measured: the value (a ratio against its
    baseline of the same run, or the figure itself), the target and whether it is met."""
    values = {r["name"]: r["value"] for r in records if "target" not in r}
    out: list[Record] = []
    for name, base, op, target in RATIOS:
        if name in values and base in values and values[base]:
            ratio = values[name] / values[base]
            met = ratio >= target if op == ">=" else ratio <= target
            out.append({"name": f"{name}/{base}", "value": ratio, "unit": "ratio",
                        "target": f"{op} {target:g}", "met": bool(met)})
    for name, op, target in ABSOLUTE:
        if name in values:
            met = values[name] >= target if op == ">=" else values[name] <= target
            unit = next(r["unit"] for r in records if r["name"] == name)
            out.append({"name": name, "value": values[name], "unit": unit,
                        "target": f"{op} {target:g}", "met": bool(met)})
    return out


def report(records: list[Record]) -> None:
    for r in records:
        if "target" not in r:
            print(f"{r['name']:44s} {r['value']:14,.2f} {r['unit']}")
    print()
    for r in records:
        if "target" in r:
            print(f"{r['name']} = {r['value']:,.2f}  (target {r['target']})  "
                  f"{'met' if r['met'] else 'MISSED'}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, help="write the records here")
    parser.add_argument("--transitions", type=int, default=5000)
    parser.add_argument("--pings", type=int, default=500)
    parser.add_argument("--batched", type=int, default=64_000, help="rows sent in blocks")
    parser.add_argument("--block-rows", type=int, default=64,
                        help="rows a block carries (and sub-envs of the guarded vector env)")
    parser.add_argument("--vector-steps", type=int, default=300,
                        help="steps of the guarded env and vector env")
    parser.add_argument("--repeats", type=int, default=3,
                        help="turns of the raw echo and the monitor; the best of each is kept")
    parser.add_argument("--rows", type=int, default=25_000)
    parser.add_argument("--single", type=int, default=2000)
    parser.add_argument("--fit-iter", type=int, default=100)
    parser.add_argument("--skip", nargs="*", default=[],
                        choices=["scoring", "fit", "bus", "vector", "demo"])
    args = parser.parse_args()
    os.environ.setdefault("RUST_LOG", "error")
    records: list[Record] = []
    record(records, "cpu_count", os.cpu_count() or 0, "cores")
    record(records, "load_average_1min", os.getloadavg()[0], "")
    if "scoring" not in args.skip:
        bench_scoring(records, args.rows, args.single)
    if "fit" not in args.skip:
        bench_fit(records, args.rows, 1024, args.fit_iter)
        with tempfile.TemporaryDirectory() as tmp:
            bench_fit_pendulum(records, Path(tmp))
    if "bus" not in args.skip:
        lost = bench_bus(records, args.transitions, args.pings, args.batched, args.block_rows,
                         args.repeats)
        record(records, "lost", lost, "transitions")
    if "vector" not in args.skip:
        bench_vector_env(records, args.vector_steps, args.block_rows)
    if "demo" not in args.skip:
        bench_demo(records)
    records += judge(records)
    report(records)
    if args.json is not None:
        args.json.write_text(json.dumps(records, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
