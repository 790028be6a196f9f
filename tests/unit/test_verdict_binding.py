"""A verdict names what it judged, and no traffic erases a run's evidence (issue 18).

The monitor node is driven without a bus (`OfflineBus`) on a shipped partition.
"""

from __future__ import annotations

import time

import numpy as np

from rlguard.monitor.partition import Partition
from rlguard.protocol import (
    Alarm,
    EpisodeStart,
    Keys,
    RlguardError,
    Score,
    ScoreBlock,
    Transition,
    TransitionBlock,
    digest,
    encode,
)
from rlguard.services.bus import Delivery
from rlguard.services.demo import SHIPPED_PARTITIONS
from rlguard.services.nodes.monitor_node import MonitorNode
from rlguard.services.offline import OfflineBus
from rlguard.services.settings import MonitorNodeSettings

RUN = "bind"
KEYS = Keys(RUN)


def _monitor() -> tuple[MonitorNode, OfflineBus]:
    path = SHIPPED_PARTITIONS / "cartpole.npz"
    bus = OfflineBus()
    node = MonitorNode(MonitorNodeSettings(partition=path, detector="centroid/step"), bus,
                       Partition.load(path))  # type: ignore[arg-type]
    return node, bus


def _deliver(node: MonitorNode, payload: bytes) -> None:
    node.handle(Delivery("stream", KEYS.perceived_stream, payload))


def _transition(step: int, s_next: list[float]) -> Transition:
    return Transition(run_id=RUN, episode=0, step=step, global_step=step,
                      s=[0.0, 0.0, 0.01, 0.0], a=1, s_next=s_next, r=1.0, terminated=False,
                      truncated=False, session="s1")


def test_a_score_and_its_alarm_name_the_bytes_judged() -> None:
    node, bus = _monitor()
    _deliver(node, encode(EpisodeStart(run_id=RUN, episode=0, global_step=0, domain="cartpole",
                                       observation=[0.0, 0.0, 0.01, 0.0])))
    clean = encode(_transition(0, [0.0, 0.2, 0.01, -0.3]))
    far = encode(_transition(1, [9.0, 9.0, 9.0, 9.0]))  # far from every clean centroid
    _deliver(node, clean)
    _deliver(node, far)
    scores = [m for _, m in bus.published if isinstance(m, Score)]
    alarms = [m for _, m in bus.published if isinstance(m, Alarm)]
    assert [s.digest for s in scores] == [digest(clean), digest(far)]
    assert digest(clean) != digest(far)
    assert [a.digest for a in alarms] == [digest(far)]


def test_every_row_of_a_score_block_names_the_block() -> None:
    node, bus = _monitor()
    block = TransitionBlock.pack(
        RUN, lane=[0, 1], episode=[0, 0], step=[0, 0], global_step=[0, 1],
        s=np.zeros((2, 4)), a=[0, 1], s_next=np.full((2, 4), 0.01), r=[1.0, 1.0],
        terminated=[False, False], truncated=[False, False], session="s1")
    payload = encode(block)
    _deliver(node, payload)
    (reply,) = [m for _, m in bus.published if isinstance(m, ScoreBlock)]
    assert reply.digest == digest(payload)
    assert {s.digest for s in reply.scores()} == {digest(payload)}


# -- evidence no traffic can erase ----------------------------------------------------------
def _monitor_of(**settings: object) -> tuple[MonitorNode, OfflineBus]:
    path = SHIPPED_PARTITIONS / "cartpole.npz"
    bus = OfflineBus()
    node = MonitorNode(MonitorNodeSettings(partition=path, detector="dynamics/cusum-1",
                                           **settings), bus,  # type: ignore[arg-type]
                       Partition.load(path))
    return node, bus


def _stream_of(run: str, steps: int, seed: int = 0, session: str = "s1") -> list[bytes]:
    rng = np.random.default_rng(seed)
    s = [0.0, 0.0, 0.01, 0.0]
    out = [encode(EpisodeStart(run_id=run, episode=0, global_step=0, domain="cartpole",
                               observation=s, session=session))]
    for g in range(steps):
        s_next = (np.asarray(s) + rng.normal(0, 0.05, 4)).tolist()
        out.append(encode(Transition(run_id=run, episode=0, step=g, global_step=g, s=s,
                                     a=int(g % 2), s_next=s_next, r=1.0, terminated=False,
                                     truncated=False, session=session)))
        s = s_next
    return out


def _feed_all(node: MonitorNode, run: str, payloads: list[bytes]) -> int:
    """Deliver on `run`'s key as the node loop does: a refused input counts, nothing stops."""
    refused = 0
    for payload in payloads:
        try:
            node.handle(Delivery("stream", Keys(run).perceived_stream, payload))
        except RlguardError:
            refused += 1
    return refused


def _statistics(bus: OfflineBus, run: str) -> list[float | None]:
    return [m.statistic for _, m in bus.published if isinstance(m, Score) and m.run_id == run]


def test_a_flood_of_new_run_ids_erases_no_active_runs_evidence() -> None:
    """The red team's `--max-runs 8`, 16 junk run ids at step 10 and every 8 steps after."""
    alone, bus_alone = _monitor_of(max_runs=8)
    _feed_all(alone, RUN, _stream_of(RUN, 40))
    node, bus = _monitor_of(max_runs=8)
    real = _stream_of(RUN, 40)
    refused = _feed_all(node, RUN, real[:11])
    junk = 0
    for g in range(11, len(real)):
        if (g - 11) % 8 == 0:
            for j in range(16):
                junk += 1
                refused += _feed_all(node, f"junk-{junk}", _stream_of(f"junk-{junk}", 1, j))
        refused += _feed_all(node, RUN, [real[g]])
    assert _statistics(bus, RUN) == _statistics(bus_alone, RUN)
    assert len(_statistics(bus, RUN)) == 40
    assert node.runs.refused == refused == 2 * (junk - 7)  # each start and transition


def test_a_block_of_many_lanes_is_refused_and_erases_nothing() -> None:
    alone, bus_alone = _monitor_of()
    _feed_all(alone, RUN, _stream_of(RUN, 20))
    node, bus = _monitor_of()
    real = _stream_of(RUN, 20)
    _feed_all(node, RUN, real[:10])
    rows = 4096
    wide = TransitionBlock.pack(
        RUN, lane=np.arange(rows), episode=np.zeros(rows), step=np.zeros(rows),
        global_step=np.full(rows, 100), s=np.zeros((rows, 4)), a=np.zeros(rows),
        s_next=np.zeros((rows, 4)), r=np.ones(rows), terminated=np.zeros(rows, bool),
        truncated=np.zeros(rows, bool), session="s1")
    assert _feed_all(node, RUN, [encode(wide)]) == 1
    _feed_all(node, RUN, real[10:])
    assert _statistics(bus, RUN) == _statistics(bus_alone, RUN)
    assert len(node.runs.get(RUN).lanes) == node.settings.max_lanes  # type: ignore[union-attr]


def test_an_episode_start_repeating_the_episode_or_a_second_transition_is_refused() -> None:
    alone, bus_alone = _monitor_of()
    _feed_all(alone, RUN, _stream_of(RUN, 20))
    node, bus = _monitor_of()
    real = _stream_of(RUN, 20)
    _feed_all(node, RUN, real[:10])
    assert _feed_all(node, RUN, [real[0]]) == 1  # the episode start again
    assert _feed_all(node, RUN, [real[9]]) == 1  # step 8's transition again
    other = _stream_of(RUN, 20, seed=9)
    assert _feed_all(node, RUN, [other[9]]) == 1  # other bytes for step 8
    _feed_all(node, RUN, real[10:])
    assert _statistics(bus, RUN) == _statistics(bus_alone, RUN)
    assert node.refused_steps == 3


def test_a_new_runs_first_rows_declare_no_publisher_and_every_verdict_is_sent() -> None:
    """A flood of short-lived run ids must not declare publishers (each declaration costs the
    router and every wildcard subscriber): a run's first `publisher_after_rows` verdicts go
    as plain puts, then its publishers are declared; no verdict is missing either way."""
    node, bus = _monitor_of(publisher_after_rows=8)
    for i in range(50):
        _feed_all(node, f"junk-{i}", _stream_of(f"junk-{i}", 1))
    assert bus.declared == set()
    assert sum(isinstance(m, Score) for _, m in bus.published) == 50
    _feed_all(node, RUN, _stream_of(RUN, 8))
    assert bus.declared == set()  # 8 rows scored, the 9th declares
    _feed_all(node, RUN, _stream_of(RUN, 9)[-1:])
    assert bus.declared == {Keys(RUN).score, Keys(RUN).alarm}
    assert sorted(m.global_step for _, m in bus.published
                  if isinstance(m, Score) and m.run_id == RUN) == list(range(9))


def test_a_run_idle_for_run_idle_s_makes_room_and_releases_its_publishers() -> None:
    node, bus = _monitor_of(max_runs=1, run_idle_s=0.5, publisher_idle_s=0.5,
                            publisher_after_rows=1)
    _feed_all(node, "first", _stream_of("first", 2))
    assert _feed_all(node, "second", _stream_of("second", 2)) == 3  # first is active
    run = node.runs.get("first")
    assert run is not None and run.publishing
    assert Keys("first").score in bus.declared
    time.sleep(0.6)
    node._swept_at = 0.0  # the next tick sweeps
    node.on_tick()
    assert not run.publishing
    assert _feed_all(node, "second", _stream_of("second", 2)) == 0
    assert "first" not in node.runs


def test_a_wildcard_runs_publishers_go_after_publisher_idle_s_and_its_evidence_stays() -> None:
    """Junk run ids cost no heartbeats for `run_idle_s`: a run idle for `publisher_idle_s`
    releases its publishers, keeps its detector state, and declares them again when it goes on."""
    alone, bus_alone = _monitor_of()
    _feed_all(alone, RUN, _stream_of(RUN, 20))
    node, bus = _monitor_of(run_idle_s=60, publisher_idle_s=0.3)
    real = _stream_of(RUN, 20)
    _feed_all(node, RUN, real[:10])
    run = node.runs.get(RUN)
    assert run is not None and run.publishing and Keys(RUN).score in bus.declared
    time.sleep(0.4)
    node._swept_at = 0.0
    node.on_tick()
    assert not run.publishing and RUN in node.runs and not bus.declared
    assert _feed_all(node, RUN, real[10:]) == 0
    assert run.publishing
    assert _statistics(bus, RUN) == _statistics(bus_alone, RUN)
