"""Every zenoh key expression rlguard uses, built in one place.

Layout: `rlguard/<run_id>/<channel>`. The run id is inside the key, so one monitor can watch
many runs with `rlguard/*/perceived/stream`, and many monitors can share one bus.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from rlguard.protocol.errors import ProtocolError

ROOT = "rlguard"
ANY_RUN = "*"
#: What a run id may be: one key chunk, no wildcards or separators (also the messages' rule).
RUN_ID_PATTERN = r"^[A-Za-z0-9_.\-]{1,128}$"
_RUN_ID = re.compile(RUN_ID_PATTERN)
NodeName = Literal[
    "env", "victim", "proxy", "monitor", "demo", "recorder", "agent", "alarms", "watch", "router"
]


def check_run_id(run_id: str) -> str:
    """A run id is one key chunk: letters, digits, `_`, `-`, `.`; no wildcards or slashes."""
    if not _RUN_ID.match(run_id):
        msg = f"invalid run id {run_id!r}: use 1-128 of [A-Za-z0-9_.-]"
        raise ProtocolError(msg)
    return run_id


@dataclass(frozen=True)
class Keys:
    """The keys of one run (`run_id`), or of every run when `run_id` is `*`."""

    run_id: str

    def __post_init__(self) -> None:
        if self.run_id != ANY_RUN:
            check_run_id(self.run_id)

    @classmethod
    def any_run(cls) -> Keys:
        return cls(ANY_RUN)

    def _key(self, *parts: str) -> str:
        return "/".join((ROOT, self.run_id, *parts))

    @property
    def everything(self) -> str:
        """Every key of the run (what a recorder subscribes to)."""
        return self._key("**")

    # env -> proxy: what really happened. One key for episode starts and transitions, so
    # they arrive in the order they were published (zenoh orders per publisher, not across).
    @property
    def true_stream(self) -> str:
        return self._key("env", "stream")

    @property
    def episode_end(self) -> str:
        return self._key("env", "episode_end")

    @property
    def executed_action(self) -> str:
        """proxy -> env: the action the env executes (the victim's, unless an attack swaps it)."""
        return self._key("env", "action")

    # proxy (or a live agent, or a replay) -> victim, monitor: what the victim perceives
    @property
    def perceived_stream(self) -> str:
        return self._key("perceived", "stream")

    @property
    def ground_truth(self) -> str:
        return self._key("truth")

    # victim -> proxy
    @property
    def action(self) -> str:
        return self._key("agent", "action")

    # monitor -> anyone
    @property
    def score(self) -> str:
        return self._key("monitor", "score")

    @property
    def alarm(self) -> str:
        return self._key("monitor", "alarm")

    def control(self, node: NodeName | Literal["*"]) -> str:
        return self._key("control", node)

    def error(self, node: NodeName | Literal["*"]) -> str:
        return self._key("error", node)

    def alive(self, node: NodeName | Literal["*"], detail: str | None = None) -> str:
        """A node's liveliness token (a killed node's token vanishes at once).

        The monitor's token carries its partition id as `detail`
        (`alive/monitor/<partition_id>`), so a victim knows whose verdicts it will get.
        """
        if detail is None:
            return self._key("alive", node)
        return self._key("alive", node, detail)

    @property
    def alive_all(self) -> str:
        """Every liveliness token of the run, with or without a detail."""
        return self._key("alive", "**")

    def monitor_member(self, partition_id: str, pool: str, member: str) -> str:
        """The liveliness token of one member of a monitor pool sharing a wildcard's runs
        (`alive/monitor/<partition_id>/<pool>/<member>`): each member its own, so a victim
        sees the owner of its run go, not only the last member of the pool."""
        return self._key("alive", "monitor", partition_id, pool, member)

    @property
    def alive_monitors(self) -> str:
        """Every monitor token of the run: single monitors' and pool members'."""
        return self._key("alive", "monitor", "**")

    @property
    def run_state(self) -> str:
        """A pool member's evidence for the run (`RunState`), for its successor."""
        return self._key("monitor", "state")

    def recovery(self, node: NodeName | Literal["*"]) -> str:
        """What a node's agent acted on instead of a flagged observation (`Recovery`)."""
        return self._key("recovery", node)

    def state(self, node: NodeName | Literal["*"]) -> str:
        """A node's fail-safe state (`NodeState`), e.g. the victim going unguarded."""
        return self._key("state", node)


def run_id_of(key: str) -> str:
    """The run id inside a concrete rlguard key."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        msg = f"not an rlguard key: {key!r}"
        raise ProtocolError(msg)
    return check_run_id(parts[1])
