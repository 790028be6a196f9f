"""A verdict names what it judged: the digest of the transition's bytes as the monitor got them.

The monitor node is driven without a bus (`OfflineBus`) on a shipped partition.
"""

from __future__ import annotations

import numpy as np

from monitor.partition import Partition
from protocol import (
    Alarm,
    EpisodeStart,
    Keys,
    Score,
    ScoreBlock,
    Transition,
    TransitionBlock,
    digest,
    encode,
)
from services.bus import Delivery
from services.demo import SHIPPED_PARTITIONS
from services.nodes.monitor_node import MonitorNode
from services.offline import OfflineBus
from services.settings import MonitorNodeSettings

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
