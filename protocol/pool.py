"""Which monitor of a pool owns a run: one function, read by the monitors, victims and clients.

A pool's members each hold a liveliness token `rlguard/*/alive/monitor/<partition>/<pool>/
<member>`; a run belongs to the member with the highest rendezvous hash with its run id among
those alive. Everyone who sees the same tokens computes the same owner, so a victim or a client
knows at once when the owner of its run goes and which member takes the run over.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import dataclass

from rlguard.protocol.errors import ProtocolError
from rlguard.protocol.keys import ROOT


def rendezvous(member: str, run_id: str) -> int:
    """The member's weight for the run (highest wins)."""
    return int.from_bytes(hashlib.blake2b(f"{member}/{run_id}".encode(), digest_size=8).digest(),
                          "big")


def owner_of(run_id: str, members: Iterable[str]) -> str | None:
    """The member that scores `run_id` among `members` (None if there are none)."""
    return max(members, key=lambda m: (rendezvous(m, run_id), m), default=None)


@dataclass(frozen=True)
class MonitorToken:
    """A monitor's liveliness token: its partition, and its pool and member id if pooled."""

    key: str
    partition_id: str
    pool: str | None = None
    member: str | None = None


def parse_monitor_token(key: str) -> MonitorToken:
    """`rlguard/<run>/alive/monitor/<partition>[/<pool>/<member>]`."""
    parts = key.split("/")
    if parts[:1] != [ROOT] or parts[2:4] != ["alive", "monitor"] or len(parts) not in (5, 7):
        msg = f"not a monitor liveliness token: {key!r}"
        raise ProtocolError(msg)
    if len(parts) == 5:
        return MonitorToken(key, parts[4])
    return MonitorToken(key, parts[4], parts[5], parts[6])


class MonitorWatch:
    """The monitor tokens one run's guard sees, and who serves the run.

    A single monitor serves every run it watches; a pool serves each run by its owner. The run
    is guarded while some monitor of the trusted partition serves it.
    """

    def __init__(self, run_id: str) -> None:
        self.run_id = run_id
        self.tokens: dict[str, MonitorToken] = {}

    def put(self, token: MonitorToken) -> None:
        self.tokens[token.key] = token

    def remove(self, key: str) -> MonitorToken | None:
        return self.tokens.pop(key, None)

    def serving(self, partition_id: str | None) -> bool:
        return any(partition_id is None or t.partition_id == partition_id
                   for t in self.tokens.values())

    def owners(self, partition_id: str | None) -> dict[str, str]:
        """Pool name -> the member of it that owns the run, for the partition's pools."""
        pools: dict[str, list[str]] = {}
        for t in self.tokens.values():
            if t.pool is not None and t.member is not None and (
                    partition_id is None or t.partition_id == partition_id):
                pools.setdefault(t.pool, []).append(t.member)
        return {pool: owner_of(self.run_id, members) or "" for pool, members in pools.items()}

    def owner(self, partition_id: str | None) -> str | None:
        """`pool/member` owning the run (pools sorted; None if no pool serves it)."""
        owners = self.owners(partition_id)
        return ",".join(f"{p}/{m}" for p, m in sorted(owners.items())) or None
