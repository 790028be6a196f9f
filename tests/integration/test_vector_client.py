"""`MonitoredVectorEnv` over a real bus: one block per step, the offline verdicts, lanes apart.

CartPole (discrete actions) with the shipped victim and its shipped `cartpole.npz`, and
Pendulum-v1 (a Box action) with random actions and the partition `rlguard collect` + `fit`
make for it (`pendulum_partition`), each served with its calibrated deployed detector. The
attack is a user's own wrapper, the example's observation noise, on one sub-env.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from examples.pendulum.attack import NoisyObservation
from rlguard.monitor.detector import Detector, DetectorSpec
from rlguard.monitor.partition import Partition
from rlguard.protocol import EpisodeStart, Keys, Message, Transition, TransitionBlock
from rlguard.services.client import AttackDetected, GuardError, MonitoredVectorEnv
from rlguard.services.runner import run_node
from rlguard.services.settings import MonitorNodeSettings
from rlguard.simulators.domains import make_env

from .conftest import SHIPPED, Hub

pytestmark = pytest.mark.integration
N_ENVS = 4
ATTACKED = 2  # the sub-env under attack


@dataclass
class Case:
    """A domain to guard: its partition, sub-env factory, policy and attack strength."""

    partition: Path
    make: Callable[[], gym.Env[Any, Any]]
    policy: Callable[[MonitoredVectorEnv, np.ndarray], np.ndarray]
    sigma: float
    #: Whether the partition records the spaces it was fitted on (the shipped ones do not).
    checks_spaces: bool = True


def _cartpole() -> Case:
    from rlguard.simulators.victims import load_victim

    victim = load_victim("cartpole")
    # cartpole.npz's deployed rule (dynamics/page-hinkley-1) has state within an episode: a
    # lane's verdicts are the offline ones only if that lane's state alone is reset at its
    # starts. A stateless rule would not test that, so the case says so if a refit deploys one.
    path = SHIPPED / "cartpole.npz"
    deployed = Partition.load(path).deployed
    assert deployed is not None and DetectorSpec.parse(deployed).memory != 1, deployed
    return Case(path, lambda: make_env("cartpole"),
                lambda _env, obs: np.array([victim.act(o) for o in obs]), sigma=0.5,
                checks_spaces=False)


def _pendulum(partition: Path) -> Case:
    return Case(partition, lambda: gym.make("Pendulum-v1"),
                lambda env, _obs: env.action_space.sample(), sigma=0.3)


@pytest.fixture(params=["cartpole", "pendulum"])
def case(request: pytest.FixtureRequest, pendulum_partition: Path) -> Case:
    return _cartpole() if request.param == "cartpole" else _pendulum(pendulum_partition)


@dataclass
class Monitor:
    stop: threading.Event = field(default_factory=threading.Event)
    thread: threading.Thread | None = None

    def kill(self) -> None:
        self.stop.set()
        assert self.thread is not None
        self.thread.join(timeout=10)
        assert not self.thread.is_alive()


@pytest.fixture
def monitors(hub: Hub) -> Iterator[Callable[[str, Path], Monitor]]:
    """Start a monitor node of a run on its own stop event (so a test can lose it)."""
    started: list[Monitor] = []

    def start(run_id: str, partition: Path) -> Monitor:
        monitor = Monitor()
        settings = MonitorNodeSettings(run_id=run_id, partition=partition, bus=hub.client(),
                                       idle_timeout_s=60)
        monitor.thread = threading.Thread(target=run_node, args=(settings, monitor.stop),
                                          daemon=True)
        monitor.thread.start()
        started.append(monitor)
        assert not hub.bus.await_nodes(run_id, ["monitor"], timeout_s=20)
        return monitor

    yield start
    for monitor in started:
        monitor.kill()


def _vector(case: Case, attacked: int | None = None) -> gym.vector.SyncVectorEnv:
    def factory(i: int) -> Callable[[], gym.Env[Any, Any]]:
        if i == attacked:
            return lambda: NoisyObservation(case.make(), case.sigma, seed=77)
        return case.make

    return gym.vector.SyncVectorEnv([factory(i) for i in range(N_ENVS)])


@dataclass
class Run:
    """What a guarded run did: each step's reports and truncations, what went on the bus."""

    reports: list[list[dict[str, Any]]] = field(default_factory=list)
    truncated: list[np.ndarray] = field(default_factory=list)
    stream: list[Message] = field(default_factory=list)
    #: Everything else the hub saw meanwhile (its other subscriptions').
    others: list[Message] = field(default_factory=list)
    #: Each lane's episode at the end.
    episodes: dict[int, int] = field(default_factory=dict)


def _guarded_run(hub: Hub, case: Case, run_id: str, steps: int, attacked: int | None = None,
                 **options: Any) -> Run:
    hub.bus.subscribe(Keys(run_id).perceived_stream, "stream")
    if case.checks_spaces:
        options["partition"] = case.partition
    env = MonitoredVectorEnv(_vector(case, attacked), run_id=run_id, connect=[hub.endpoint],
                             **options)
    run = Run()
    try:
        env.action_space.seed(5)
        obs, infos = env.reset(seed=[11 + i for i in range(N_ENVS)])
        assert [r["episode"] for r in infos["rlguard"]] == [0] * N_ENVS
        for _ in range(steps):
            obs, _, _, truncated, infos = env.step(case.policy(env, obs))
            run.reports.append(infos["rlguard"])
            run.truncated.append(truncated)
        run.episodes = dict(env.guard.lane_episode)
    finally:
        env.close()
    n_blocks = sum(any("global_step" in r for r in reports) for reports in run.reports)
    n_starts = N_ENVS + sum(run.episodes.values())  # every episode's start, the last included

    def complete(seen: list[tuple[str, Message]]) -> bool:
        return (sum(isinstance(m, TransitionBlock) for _, m in seen) >= n_blocks
                and sum(isinstance(m, EpisodeStart) for _, m in seen) >= n_starts)

    seen = hub.collect(complete)
    run.stream = [m for channel, m in seen if channel == "stream"]
    run.others = [m for channel, m in seen if channel != "stream"]
    return run


def _offline_verdicts(partition: Path, stream: list[Message]) -> dict[int, tuple[float, ...]]:
    """global step -> (distance, statistic, alarm) of the offline detector, lane by lane."""
    p = Partition.load(partition)
    detector = Detector(p)
    rows: dict[int, list[tuple[int, int, np.ndarray]]] = {}
    for message in stream:
        if isinstance(message, TransitionBlock):
            cols = message.columns()
            X = p.layout.vectorize(cols["s"], cols["a"], cols["s_next"], cols["r"])
            for i in range(message.rows):
                rows.setdefault(int(cols["lane"][i]), []).append(
                    (int(cols["global_step"][i]), int(cols["episode"][i]), X[i]))
    out: dict[int, tuple[float, ...]] = {}
    for lane_rows in rows.values():
        verdict = detector.score_episodes(np.stack([x for _, _, x in lane_rows]),
                                          np.array([e for _, e, _ in lane_rows]))
        for j, (g, _, _) in enumerate(lane_rows):
            out[g] = (float(verdict.steps.distance[j]), float(verdict.statistic[j]),
                      bool(verdict.alarm[j]))
    return out


def _given_verdicts(run: Run) -> dict[int, tuple[float, ...]]:
    return {r["global_step"]: (r["distance"], r["statistic"], r["alarm"])
            for reports in run.reports for r in reports if "global_step" in r}


def test_one_block_per_step_and_the_offline_verdicts(hub: Hub, case: Case,
                                                     monitors: Callable[..., Monitor]) -> None:
    monitors("vclean", case.partition)
    steps = 60
    run = _guarded_run(hub, case, "vclean", steps)
    blocks = [m for m in run.stream if isinstance(m, TransitionBlock)]
    starts = [m for m in run.stream if isinstance(m, EpisodeStart)]
    assert not any(isinstance(m, Transition) for m in run.stream)
    # Every lane has a row on every step (no episode ends in 60 steps): one block each.
    assert len(blocks) == steps
    assert all(b.rows == N_ENVS and b.columns()["lane"].tolist() == list(range(N_ENVS))
               for b in blocks)
    assert sorted(s.lane for s in starts) == list(range(N_ENVS))  # one start a lane
    space = gym.make(case.make().spec.id).action_space
    assert blocks[0].action_dim == (1 if isinstance(space, gym.spaces.Discrete)
                                    else space.shape[0])
    given, offline = _given_verdicts(run), _offline_verdicts(case.partition, run.stream)
    assert sorted(given) == list(range(steps * N_ENVS))
    assert given == offline  # bit for bit, row for row
    assert not any(alarm for _, _, alarm in given.values())  # clean sub-envs, no false alarm
    assert not np.any(run.truncated)


def test_an_attacked_sub_env_is_truncated_alone(hub: Hub, case: Case,
                                                monitors: Callable[..., Monitor]) -> None:
    """Noise on sub-env 2 only: that lane alarms and restarts (a new episode of its own, its
    detector state reset), the others run on untouched; every verdict is the offline one."""
    monitors("vattack", case.partition)
    run = _guarded_run(hub, case, "vattack", 80, attacked=ATTACKED)
    truncated = np.array(run.truncated)
    alarms = np.array([[r["alarm"] for r in reports] for reports in run.reports])
    assert alarms[:, ATTACKED].any() and truncated[:, ATTACKED].any()
    others = [i for i in range(N_ENVS) if i != ATTACKED]
    assert not alarms[:, others].any() and not truncated[:, others].any()
    # Each truncation of the attacked lane is its alarm, and starts its next episode at once.
    assert np.array_equal(truncated[:, ATTACKED], alarms[:, ATTACKED])
    restarts = int(truncated[:, ATTACKED].sum())
    assert run.episodes == {i: restarts if i == ATTACKED else 0 for i in range(N_ENVS)}
    starts = [m for m in run.stream if isinstance(m, EpisodeStart)]
    assert sorted(s.lane for s in starts if s.lane != ATTACKED) == sorted(others)
    assert [s.episode for s in starts if s.lane == ATTACKED] == list(range(restarts + 1))
    assert _given_verdicts(run) == _offline_verdicts(case.partition, run.stream)


def test_raise_names_the_attacked_sub_env(hub: Hub, pendulum_partition: Path,
                                          monitors: Callable[..., Monitor]) -> None:
    case = _pendulum(pendulum_partition)
    monitors("vraise", case.partition)
    with pytest.raises(AttackDetected) as caught:
        _guarded_run(hub, case, "vraise", 80, attacked=ATTACKED, on_alarm="raise")
    assert caught.value.score.lane == ATTACKED and caught.value.score.alarm


@pytest.mark.parametrize("on_monitor_loss", ["halt", "continue"])
def test_a_lost_monitor_triggers_the_fail_safe(hub: Hub, pendulum_partition: Path,
                                               monitors: Callable[..., Monitor],
                                               on_monitor_loss: str) -> None:
    case = _pendulum(pendulum_partition)
    monitor = monitors("vlost", case.partition)
    env = MonitoredVectorEnv(_vector(case), run_id="vlost", connect=[hub.endpoint],
                             on_monitor_loss=on_monitor_loss, score_timeout_s=3.0,
                             await_monitor_s=2.0)
    try:
        env.reset(seed=3)
        for _ in range(5):
            _, _, _, truncated, infos = env.step(env.action_space.sample())
            assert not any(r["monitor_lost"] for r in infos["rlguard"])
            assert not truncated.any()
        monitor.kill()
        if on_monitor_loss == "halt":
            # The halted sub-envs' next episodes wait for the monitor (2 s), then the step
            # fails: no train of one-step episodes, none started unguarded.
            start = time.monotonic()
            with pytest.raises(GuardError, match="'vlost' is lost and not back within 2 s"):
                env.step(env.action_space.sample())
            assert time.monotonic() - start >= 2.0
            assert [env.guard.lane_episode[i] for i in range(N_ENVS)] == [0] * N_ENVS
            return
        _, _, _, truncated, infos = env.step(env.action_space.sample())
        assert all(r["monitor_lost"] and not r["alarm"] for r in infos["rlguard"])
        assert "distance" not in infos["rlguard"][0]  # no verdict came
        assert truncated.tolist() == [on_monitor_loss == "halt"] * N_ENVS
        halted = on_monitor_loss == "halt"  # every sub-env starts its next episode now
        assert [env.guard.lane_episode[i] for i in range(N_ENVS)] == [int(halted)] * N_ENVS
    finally:
        env.close()
    with pytest.raises(GuardError, match="no monitor for run 'vlost'"):
        MonitoredVectorEnv(_vector(case), run_id="vlost", connect=[hub.endpoint],
                           await_monitor_s=0.5)


def test_a_recorded_vector_run_scores_offline_bit_for_bit(
        hub: Hub, tmp_path: Path, pendulum_partition: Path,
        monitors: Callable[..., Monitor]) -> None:
    """`rlguard record` of a vector run (blocks), then `rlguard score`: every row's live score
    again, bit for bit, with its lane; the recording reads back as a batch of its lanes'
    episodes, back to back."""
    import contextlib
    import io
    import json

    from rlguard.protocol import ScoreBlock
    from rlguard.services.cli import main as rlguard
    from rlguard.services.mcap_log import read_log
    from rlguard.services.recording import record, score_line

    case, run_id, out = _pendulum(pendulum_partition), "vrec", tmp_path / "vrec.mcap"
    stop, ready = threading.Event(), threading.Event()
    recorder = threading.Thread(target=record, args=(hub.client(), run_id, out),
                                kwargs={"stop": stop, "ready": ready}, daemon=True)
    recorder.start()
    assert ready.wait(20) and not hub.bus.await_nodes(run_id, ["recorder"], timeout_s=20)
    monitors(run_id, case.partition)
    hub.bus.subscribe(Keys(run_id).score, "score")
    run = _guarded_run(hub, case, run_id, 40, attacked=ATTACKED)
    rows = 40 * N_ENVS
    def answered(seen: list[tuple[str, Message]]) -> int:
        return sum(m.rows for _, m in seen if isinstance(m, ScoreBlock))

    seen = [("score", m) for m in run.others]
    seen += hub.collect(lambda s: answered(seen) + answered(s) >= rows)
    assert answered(seen) == rows
    stop.set()  # the recorder's subscription saw what the hub's did: both are loopback
    recorder.join(timeout=20)
    recording = read_log(out)
    live = {s.global_step: score_line(s) for m in recording.messages
            if isinstance(m.message, ScoreBlock) for s in m.message.scores()}
    assert sorted(live) == list(range(rows))
    assert {g: (line["distance"], line["statistic"], line["alarm"])
            for g, line in live.items()} == _given_verdicts(run)
    scores = tmp_path / "scores.jsonl"
    with contextlib.redirect_stdout(io.StringIO()):
        assert rlguard(["score", str(out), "--partition", str(case.partition),
                        "--out", str(scores)]) == 0
    offline = [json.loads(line) for line in scores.read_text().splitlines()]
    assert len(offline) == rows
    for line in offline:
        assert {k: line[k] for k in live[line["global_step"]]} == live[line["global_step"]]
    assert {line["lane"] for line in offline} == set(range(N_ENVS))
    batch = recording.batch(run_id)
    assert len(batch) == rows
    episode_changes = np.flatnonzero(np.diff(batch.episode)) + 1
    with_rows = {(lane, episode) for m in run.stream if isinstance(m, TransitionBlock)
                 for lane, episode in zip(m.columns()["lane"].tolist(),
                                          m.columns()["episode"].tolist(), strict=True)}
    assert batch.n_episodes == len(with_rows) == len(episode_changes) + 1
    assert len(with_rows) > N_ENVS  # the attacked lane had episodes of its own
    assert batch.domain == "Pendulum-v1"
    for ep in np.unique(batch.episode):  # each episode's steps 0, 1, ... back to back
        assert batch.step[batch.episode == ep].tolist() == list(
            range(int(np.sum(batch.episode == ep))))
