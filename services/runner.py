"""Build and run one node on its own bus session: the same path for the CLI, demo and tests."""

from __future__ import annotations

import threading
from collections.abc import Callable

from rlguard.monitor.partition import Partition
from rlguard.services.bus import Bus
from rlguard.services.nodes.base import Node, NodeStats
from rlguard.services.nodes.env_node import EnvNode
from rlguard.services.nodes.monitor_node import MonitorNode
from rlguard.services.nodes.proxy_node import ProxyNode
from rlguard.services.nodes.victim_node import VictimNode
from rlguard.services.settings import (
    EnvNodeSettings,
    MonitorNodeSettings,
    ProxyNodeSettings,
    VictimNodeSettings,
)

NodeSettings = EnvNodeSettings | ProxyNodeSettings | VictimNodeSettings | MonitorNodeSettings


def build_node(settings: NodeSettings, bus: Bus, partition: Partition | None = None) -> Node:
    """The node a settings object describes, subscribed on `bus`."""
    if isinstance(settings, EnvNodeSettings):
        return EnvNode(settings, bus)
    if isinstance(settings, ProxyNodeSettings):
        return ProxyNode(settings, bus)
    if isinstance(settings, VictimNodeSettings):
        return VictimNode(settings, bus)
    return MonitorNode(settings, bus, partition or Partition.load(settings.partition))


def run_node(settings: NodeSettings, stop: threading.Event | None = None,
             started: Callable[[Node], None] | None = None) -> NodeStats:
    """Open a session, run the node until it finishes (or `stop`), close the session
    (`started` is told once the node announced itself)."""
    # A bad partition file fails before any session opens.
    partition = (Partition.load(settings.partition)
                 if isinstance(settings, MonitorNodeSettings) else None)
    with Bus(settings.bus) as bus:
        node = build_node(settings, bus, partition)
        return node.run(stop, started)
