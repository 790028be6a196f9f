"""Errors of the monitor package: every bad input it sees is one of these."""

from __future__ import annotations

from rlguard.protocol.errors import RlguardError


class MonitorError(RlguardError):
    """Base of the monitor's own errors."""


class PartitionError(MonitorError):
    """A partition file or partition argument that is missing, corrupt or inconsistent."""


class DetectorInputError(MonitorError):
    """A transition handed to a detector with the wrong width, NaN or inf."""
