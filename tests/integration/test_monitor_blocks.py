"""Blocks of transitions over a real bus: one call, one reply, the verdicts of single steps."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from rlguard.monitor.detector import Detector
from rlguard.monitor.partition import Partition
from rlguard.protocol import (
    Alarm,
    Control,
    ErrorReport,
    Keys,
    Score,
    ScoreBlock,
    Transition,
    TransitionBlock,
)
from rlguard.services.runner import run_node
from rlguard.services.settings import MonitorNodeSettings

from .conftest import SHIPPED, Hub

pytestmark = pytest.mark.integration
LANES, STEPS = 4, 40


def _lane_rows(p: Partition, rng: np.random.Generator) -> np.ndarray:
    """(LANES, STEPS, width) rows of real clean episodes of the shipped victim (its first
    STEPS steps); lane 3's perceived s' is perturbed from step 20 on."""
    from rlguard.simulators.collect import collect_clean
    from rlguard.simulators.victims import load_victim

    clean = collect_clean(load_victim(p.env_id), p.env_id, 3 * LANES, seed=4242, progress=False)
    X_all = p.layout.from_batch(clean)
    long = [e for e in np.unique(clean.episode) if np.sum(clean.episode == e) >= STEPS][:LANES]
    assert len(long) == LANES
    X = np.stack([X_all[clean.episode == e][:STEPS] for e in long])
    sd = p.layout.state_dim
    X[3, 20:, sd + 1 : 2 * sd + 1] += rng.uniform(-0.3, 0.3, size=(STEPS - 20, sd))
    return X


def _start(hub: Hub, run_id: str, partition: Path) -> Keys:
    keys = Keys(run_id)
    for channel, key in (("score", keys.score), ("alarm", keys.alarm),
                         ("error", keys.error("*"))):
        hub.bus.subscribe(key, channel)
    hub.start("monitor", MonitorNodeSettings(run_id=run_id, partition=partition,
                                             bus=hub.client(), idle_timeout_s=30))
    assert not hub.bus.await_nodes(run_id, ["monitor"], timeout_s=20)
    assert hub.bus.await_subscribers(keys.perceived_stream, timeout_s=20)
    return keys


def test_blocks_get_the_verdicts_of_single_steps_and_one_reply_each(hub: Hub) -> None:
    path = SHIPPED / "acrobot.npz"
    p = Partition.load(path)
    X = _lane_rows(p, np.random.default_rng(0))
    keys = _start(hub, "blocks", path)
    sd = p.layout.state_dim
    for t in range(STEPS):  # one block per vector step: every lane's row of step t
        x = X[:, t]
        episode = np.where(np.arange(LANES) == 1, t // 20, 0)  # lane 1 starts a new episode
        hub.bus.publish(keys.perceived_stream, TransitionBlock.pack(
            "blocks", lane=np.arange(LANES), episode=episode, step=np.full(LANES, t % 20),
            global_step=np.full(LANES, t), s=x[:, :sd], a=x[:, sd],
            s_next=x[:, sd + 1 : 2 * sd + 1], r=x[:, 2 * sd + 1],
            terminated=np.zeros(LANES), truncated=np.zeros(LANES)))
    seen = hub.collect(lambda s: sum(isinstance(m, ScoreBlock) for _, m in s) >= STEPS)
    blocks = [m for _, m in seen if isinstance(m, ScoreBlock)]
    assert len(blocks) == STEPS
    assert [int(b.columns()["global_step"][0]) for b in blocks] == list(range(STEPS))
    cols = {name: np.stack([b.columns()[name] for b in blocks], axis=1)
            for name in ("distance", "nearest_cluster", "statistic", "score", "p_value",
                         "alarm")}  # (LANES, STEPS)
    detector = Detector(p)
    assert blocks[0].rule == detector.name and blocks[0].partition_id == p.partition_id
    alarmed = 0
    for lane in range(LANES):
        episodes = np.where(lane == 1, np.arange(STEPS) // 20, 0)
        want = detector.score_episodes(X[lane], episodes)
        np.testing.assert_array_equal(cols["distance"][lane], want.steps.distance)
        np.testing.assert_array_equal(cols["nearest_cluster"][lane], want.steps.nearest)
        np.testing.assert_array_equal(cols["score"][lane], want.steps.score)
        np.testing.assert_array_equal(cols["p_value"][lane], want.steps.p_value)
        np.testing.assert_array_equal(cols["statistic"][lane], want.statistic)
        np.testing.assert_array_equal(cols["alarm"][lane].astype(bool), want.alarm)
        alarmed += int(want.alarm.sum())
    assert cols["alarm"][3].any() and not cols["alarm"][0].any()  # the perturbed lane fires
    seen += hub.collect(lambda s: len(s) >= alarmed, timeout_s=5)
    assert sum(isinstance(m, Alarm) for _, m in seen) == alarmed
    hub.bus.publish(keys.control("monitor"), Control(run_id="blocks", command="stop"))


def test_a_bad_block_is_reported_and_leaves_the_lanes_alone(hub: Hub) -> None:
    path = SHIPPED / "acrobot.npz"
    p = Partition.load(path)
    X = _lane_rows(p, np.random.default_rng(1))[:, :2]
    keys = _start(hub, "badblock", path)
    sd = p.layout.state_dim

    def block(t: int, width: int = sd) -> TransitionBlock:
        x = X[:, t]
        return TransitionBlock.pack(
            "badblock", lane=np.arange(LANES), episode=np.zeros(LANES), step=np.full(LANES, t),
            global_step=np.full(LANES, t), s=x[:, :width], a=x[:, sd],
            s_next=x[:, sd + 1 : sd + 1 + width], r=x[:, 2 * sd + 1],
            terminated=np.zeros(LANES), truncated=np.zeros(LANES))

    hub.bus.publish(keys.perceived_stream, block(0))
    hub.bus.publish(keys.perceived_stream, block(1, width=sd - 1))  # wrong state width
    hub.bus.publish(keys.perceived_stream, block(1))
    seen = hub.collect(lambda s: sum(isinstance(m, ScoreBlock) for _, m in s) >= 2
                       and any(isinstance(m, ErrorReport) for _, m in s))
    errors = [m for _, m in seen if isinstance(m, ErrorReport)]
    assert len(errors) == 1 and "expected 6" in errors[0].error
    got = [m for _, m in seen if isinstance(m, ScoreBlock)]
    want = Detector(p).score_episodes(X[0], np.zeros(2))
    assert [float(b.columns()["statistic"][0]) for b in got] == want.statistic.tolist()
    hub.bus.publish(keys.control("monitor"), Control(run_id="badblock", command="stop"))


def test_sharing_monitors_score_each_run_once_and_take_over_a_dead_ones_runs(hub: Hub) -> None:
    path = SHIPPED / "acrobot.npz"
    p = Partition.load(path)
    runs = [f"fleet-{i}" for i in range(8)]
    hub.bus.subscribe(Keys.any_run().score, "score")
    sharing = {"run_id": "*", "partition": path, "bus": hub.client(), "idle_timeout_s": 30,
               "share_runs": True}
    hub.start("monitor-a", MonitorNodeSettings(**sharing))
    stop_b = threading.Event()
    b = threading.Thread(target=run_node, args=(MonitorNodeSettings(**sharing), stop_b),
                         daemon=True)
    b.start()
    member_key = Keys.any_run().monitor_member(p.partition_id, "default", "*")
    deadline = time.monotonic() + 20
    while len(list(hub.bus.session.liveliness().get(member_key, timeout=1))) < 2:
        assert time.monotonic() < deadline, "the two sharing monitors did not come up"
    time.sleep(0.5)  # each has seen the other's token
    X = _lane_rows(p, np.random.default_rng(2))
    sd = p.layout.state_dim

    def send(step: int) -> None:
        for i, run in enumerate(runs):
            x = X[i % LANES, step]
            hub.bus.publish(Keys(run).perceived_stream, Transition(
                run_id=run, episode=0, step=step, global_step=step, s=x[:sd].tolist(),
                a=int(x[sd]), s_next=x[sd + 1 : 2 * sd + 1].tolist(), r=float(x[2 * sd + 1]),
                terminated=False, truncated=False))

    def scores_per_run(seen: list) -> dict[str, int]:  # type: ignore[type-arg]
        out: dict[str, int] = {}
        for _, m in seen:
            if isinstance(m, Score):
                out[m.run_id] = out.get(m.run_id, 0) + 1
        return out

    for step in range(5):
        send(step)
    seen = hub.collect(lambda s: sum(scores_per_run(s).values()) >= 5 * len(runs))
    time.sleep(0.5)
    seen += hub.collect(lambda s: False, timeout_s=0.5)  # anything scored twice shows up
    assert scores_per_run(seen) == dict.fromkeys(runs, 5)
    stop_b.set()  # monitor b leaves: its runs fall to a
    b.join(timeout=10)
    deadline = time.monotonic() + 20
    while len(list(hub.bus.session.liveliness().get(member_key, timeout=1))) > 1:
        assert time.monotonic() < deadline, "monitor b's member token did not go"
    time.sleep(0.5)
    for step in range(5, 10):
        send(step)
    seen = hub.collect(lambda s: sum(scores_per_run(s).values()) >= 5 * len(runs))
    time.sleep(0.5)
    seen += hub.collect(lambda s: False, timeout_s=0.5)
    assert scores_per_run(seen) == dict.fromkeys(runs, 5)
    hub.bus.publish(Keys.any_run().control("monitor"), Control(run_id="fleet-0", command="stop"))
