"""Every performance figure in one run, each next to its baseline measured in the same run.

Scoring (the shipped Acrobot partition, k = 1024, width 14) against scikit-learn's
`KMeans.predict`; one row through every shipped partition's deployed detector, each -any
partition's also with its dynamics ensemble cut to the first member; k-means fitting
(k = 1024 on 25k x 14) against scikit-learn's float64 fit;
the bus on loopback: a raw echo (bytes republished undecoded, the bus's limit in Python), the
monitor one message per transition, the monitor on batches of transitions in one and two
processes; the gated demo (steps/s as the demo itself reports it: over its running loop). `lost`
is published minus scored over every throughput run. The raw echo and the monitor are measured
in turns.

Every figure is measured in `--rounds` rounds (3): a ratio is taken between the figure and its
baseline of the same round, and summarised over the rounds as its median (`value`, what the
target is judged on), `min`, `max` and `runs`.

Run: `.venv/bin/python benchmarks/run.py --json bench.json [--transitions 5000]`.
Writes a flat list of {name, value, unit[, min, max, runs]} measurements, then one {name,
value, unit, min, max, runs, target, met} per target (a ratio against its baseline, or the
figure itself), and prints both. The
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
import statistics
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


class Records(list[Record]):
    """The raw measurements of a run, each tagged with the round it belongs to (`round`): a
    ratio is taken between figures of one round, then summarised over the rounds."""

    round: int = 0


def record(records: list[Record], name: str, value: float, unit: str, **extra: Any) -> float:
    tag = {"round": records.round} if isinstance(records, Records) else {}
    records.append({"name": name, "value": float(value), "unit": unit, **tag, **extra})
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
    rows, the paper's whole fit. The episodes are collected once a run (not timed)."""
    data, out = workdir / "pendulum-clean.npz", workdir / "pendulum.npz"
    rlguard = [sys.executable, "-m", "rlguard"]
    if not data.exists():
        subprocess.run([*rlguard, "collect", "--env", "Pendulum-v1", "--policy", "random",
                        "--episodes", "200", "--seed", "0", "--out", str(data),
                        "--no-progress"], check=True, capture_output=True, timeout=600)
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


def bench_batched(records: Records, endpoint: str, bus: Bus, n: int, lanes: int,
                  rounds: int) -> int:
    """The monitor on blocks of `lanes` transitions: rows scored per second (one turn a
    round), rows lost."""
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
             for k in range(rounds)]
    lost = 0
    try:
        for k, payloads in enumerate(turns):
            records.round = k
            t0 = time.perf_counter()
            for payload in payloads:
                bus.publish_raw(keys.perceived_stream, payload)
            got = drain(bus, len(payloads) * lanes, timeout_s=10, channel="batched", rows=lanes)
            record(records, "monitor_batched_per_s", got / (time.perf_counter() - t0),
                   "transitions/s")
            lost += len(payloads) * lanes - got
    finally:
        node.stop(bus, run_id)
        bus.release(keys.perceived_stream)
    record(records, "monitor_batched_block_rows", lanes, "rows")
    return lost


def bench_scaleout(records: Records, endpoint: str, bus: Bus, n: int, lanes: int,
                   runs: int, rounds: int) -> int:
    """Sharing wildcard monitors (1, then 2 processes) behind a mesh of two routers: rows/s.

    Monitor i connects to router i % 2 (the second router connects to the first), the client
    to the first; `runs` runs send blocks in turn, each run scored by one monitor; one turn
    a round, each turn its own session.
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
            name = "monitor_2proc_batched_per_s" if procs == 2 else "monitor_mesh_batched_per_s"
            try:
                for k in range(rounds):
                    records.round = k
                    payloads = {r: block_payloads(partition, r, per_run, lanes,
                                                  session=f"turn-{k}") for r in run_ids}
                    sent = sum(len(p) for p in payloads.values()) * lanes
                    t0 = time.perf_counter()
                    for i in range(max(len(p) for p in payloads.values())):
                        for run_id in run_ids:
                            bus.publish_raw(Keys(run_id).perceived_stream, payloads[run_id][i])
                    got = drain(bus, sent, timeout_s=10, channel=f"fleet{procs}", rows=lanes)
                    record(records, name, got / (time.perf_counter() - t0), "transitions/s")
                    lost += sent - got
            finally:
                for node in nodes:
                    node.stop(bus, "*")
                bus.release(*(Keys(r).perceived_stream for r in run_ids))
    return lost


def bench_bus(records: Records, n: int, pings: int, batched: int, lanes: int,
              rounds: int) -> int:
    """The raw echo and the monitor up together, measured in turn once a round: each round's
    ratio compares two turns a few seconds apart (the machine is shared and its load moves
    within seconds)."""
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
                    for k in range(rounds)])
                bus.subscribe(keys.score, label)
                bus.prepare(keys.perceived_stream, keys.control("monitor"))
                if bus.await_nodes(run_id, ["monitor"], timeout_s=60):
                    msg = f"{label}: the node did not come up"
                    raise RuntimeError(msg)
                bus.await_subscribers(keys.perceived_stream, timeout_s=20)
            for k in range(rounds):
                records.round = k
                for label, (_, keys, turns) in served.items():
                    rate, rtts, lost = throughput_and_rtt(bus, keys.perceived_stream,
                                                          turns[k][:n], turns[k][n:], label)
                    lost_total += lost
                    record(records, f"{label}_per_s", rate, "transitions/s")
                    record(records, f"{label}_rtt_p50_us", float(np.median(rtts)), "us")
                    record(records, f"{label}_rtt_p99_us", float(np.percentile(rtts, 99)), "us")
        finally:
            for node, keys, _ in served.values():
                node.stop(bus, keys.run_id)
                bus.release(keys.perceived_stream)
        lost_total += bench_batched(records, endpoint, bus, batched, lanes, rounds)
        lost_total += bench_scaleout(records, endpoint, bus, batched, lanes, runs=8,
                                     rounds=rounds)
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
    # Issue #21's judged set.
    ("monitor_per_s", "raw_echo_per_s", ">=", 0.6),
    ("monitor_rtt_p99_us", "raw_echo_rtt_p99_us", "<=", 1.5),
    ("monitor_batched_per_s", "raw_echo_per_s", ">=", 6.0),
    ("monitor_2proc_batched_per_s", "monitor_mesh_batched_per_s", ">=", 1.0),
    ("score_batch_per_s", "sklearn_predict_batch_per_s", ">=", 2.2),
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


def spread(values: list[float]) -> dict[str, Any]:
    """The median of a figure's rounds (its `value`), and their min, max and count."""
    return {"value": float(statistics.median(values)), "min": float(min(values)),
            "max": float(max(values)), "runs": len(values)}


def by_round(raw: list[Record]) -> dict[str, dict[int, float]]:
    """name -> round -> value of the raw, round-tagged measurements."""
    out: dict[str, dict[int, float]] = {}
    for r in raw:
        out.setdefault(r["name"], {})[r.get("round", 0)] = r["value"]
    return out


def summarize(raw: list[Record]) -> list[Record]:
    """One record per figure, in the order first measured: the median over its rounds as
    `value`, with `min`, `max` and `runs` (a figure measured once has only its value)."""
    rounds = by_round(raw)
    out: list[Record] = []
    for r in raw:
        if any(o["name"] == r["name"] for o in out):
            continue
        extra = {k: v for k, v in r.items() if k not in ("value", "round")}
        values = list(rounds[r["name"]].values())
        out.append({**extra, **(spread(values) if len(values) > 1 else {"value": r["value"]})})
    return out


def _at(rounds: dict[str, dict[int, float]], name: str, k: int) -> float | None:
    """The figure of round `k`, or the figure itself when it was measured once a run."""
    values = rounds.get(name, {})
    return values.get(k, next(iter(values.values())) if len(values) == 1 else None)


def judge(raw: list[Record]) -> list[Record]:
    """One record per target whose figures were measured: each round's value (a ratio against
    its baseline of the same round, or the figure itself), summarised as `spread` (median,
    min, max); the target is judged on the median."""
    rounds = by_round(raw)
    ks = sorted({k for values in rounds.values() for k in values})
    out: list[Record] = []

    def verdict(name: str, values: list[float], unit: str, op: str, target: float) -> None:
        if not values:
            return
        s = spread(values) if len(values) > 1 else {"value": values[0]}
        met = s["value"] >= target if op == ">=" else s["value"] <= target
        out.append({"name": name, "unit": unit, **s, "target": f"{op} {target:g}",
                    "met": bool(met)})

    for name, base, op, target in RATIOS:
        pairs = [(_at(rounds, name, k), _at(rounds, base, k)) for k in ks]
        ratios = [a / b for a, b in pairs if a is not None and b]
        verdict(f"{name}/{base}", ratios, "ratio", op, target)
    for name, op, target in ABSOLUTE:
        if name in rounds:
            unit = next(r["unit"] for r in raw if r["name"] == name)
            verdict(name, list(rounds[name].values()), unit, op, target)
    return out


def report(records: list[Record]) -> None:
    def shown(r: Record) -> str:
        return f"  [{r['min']:,.2f} .. {r['max']:,.2f}]" if "min" in r else ""

    for r in records:
        if "target" not in r:
            print(f"{r['name']:44s} {r['value']:14,.2f} {r['unit']}{shown(r)}")
    print()
    for r in records:
        if "target" in r:
            print(f"{r['name']} = {r['value']:,.2f}{shown(r)}  (target {r['target']})  "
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
    parser.add_argument("--rounds", type=int, default=3,
                        help="rounds of every figure: each ratio is taken within a round, the "
                             "median judged, min and max reported")
    parser.add_argument("--rows", type=int, default=25_000)
    parser.add_argument("--single", type=int, default=2000)
    parser.add_argument("--fit-iter", type=int, default=100)
    parser.add_argument("--skip", nargs="*", default=[],
                        choices=["scoring", "fit", "bus", "vector", "demo"])
    args = parser.parse_args()
    os.environ.setdefault("RUST_LOG", "error")
    raw = Records()
    record(raw, "cpu_count", os.cpu_count() or 0, "cores")

    def rounds(bench: Callable[[], object]) -> None:
        """`bench` once a round, each round's figures tagged with it (the load beside them)."""
        for k in range(args.rounds):
            raw.round = k
            record(raw, "load_average_1min", os.getloadavg()[0], "")
            bench()

    if "scoring" not in args.skip:
        rounds(lambda: bench_scoring(raw, args.rows, args.single))
    if "fit" not in args.skip:
        with tempfile.TemporaryDirectory() as tmp:
            rounds(lambda: (bench_fit(raw, args.rows, 1024, args.fit_iter),
                            bench_fit_pendulum(raw, Path(tmp))))
    if "bus" not in args.skip:
        lost = bench_bus(raw, args.transitions, args.pings, args.batched, args.block_rows,
                         args.rounds)
        raw.round = 0
        record(raw, "lost", lost, "transitions")  # over every round: one figure
    if "vector" not in args.skip:
        rounds(lambda: bench_vector_env(raw, args.vector_steps, args.block_rows))
    if "demo" not in args.skip:
        rounds(lambda: bench_demo(raw))
    record(raw, "rounds", args.rounds, "runs")
    records = summarize(raw) + judge(raw)
    report(records)
    if args.json is not None:
        args.json.write_text(json.dumps(records, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
