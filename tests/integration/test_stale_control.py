"""Controls are commands, not state: a node that starts after a `stop` was sent does not get it.

Every publisher keeps a cache of its recent samples, for recovery after a router outage
(rlguard.services.bus). A control sent before a node subscribed must not reach that node when it
joins: a monitor started after an earlier `rlguard control RUN stop`, whose publisher is
still alive with its cache, must keep running.
"""

from __future__ import annotations

import threading
import time

import pytest

from rlguard.monitor.partition import Partition
from rlguard.protocol import Control, Keys, Score, Transition
from rlguard.services.nodes.base import NodeStats
from rlguard.services.runner import run_node
from rlguard.services.settings import MonitorNodeSettings

from .conftest import Hub

pytestmark = pytest.mark.integration


def _transition(run_id: str, p: Partition, step: int) -> Transition:
    sd = p.layout.state_dim
    return Transition(run_id=run_id, episode=0, step=step, global_step=step, s=[0.0] * sd,
                      a=0, s_next=[0.0] * sd, r=1.0, terminated=False, truncated=False)


def test_a_stop_sent_before_a_monitor_started_does_not_stop_it(
        hub: Hub, cartpole_partition: object) -> None:
    run_id, keys = "stale", Keys("stale")
    p = Partition.load(cartpole_partition)  # type: ignore[arg-type]
    # An earlier stop, its publisher (the hub's session) alive with its cache.
    hub.bus.publish(keys.control("monitor"), Control(run_id=run_id, command="stop"))
    hub.bus.subscribe(keys.score, "score")
    stop = threading.Event()
    settings = MonitorNodeSettings(run_id=run_id, partition=cartpole_partition,
                                   bus=hub.client(), idle_timeout_s=30)
    stats: list[NodeStats] = []
    node = threading.Thread(target=lambda: stats.append(run_node(settings, stop)), daemon=True)
    node.start()
    try:
        assert not hub.bus.await_nodes(run_id, ["monitor"], timeout_s=20)
        assert hub.bus.await_subscribers(keys.perceived_stream, timeout_s=20)
        time.sleep(1.0)  # ten heartbeats of the control publisher: its cache was offered
        assert node.is_alive(), "the monitor took a stop sent before it started"
        hub.bus.publish(keys.perceived_stream, _transition(run_id, p, 0))
        seen = hub.collect(lambda s: any(isinstance(m, Score) for _, m in s), timeout_s=10)
        assert [m.global_step for _, m in seen if isinstance(m, Score)] == [0]
        # A stop sent now, to the node that listens, still stops it.
        hub.bus.publish(keys.control("monitor"), Control(run_id=run_id, command="stop"))
        node.join(timeout=10)
        assert not node.is_alive(), "a stop sent to a running monitor did not stop it"
    finally:
        stop.set()
        node.join(timeout=10)
    assert [(s.stale_controls, s.errors) for s in stats] == [(1, 0)]  # offered once, ignored
