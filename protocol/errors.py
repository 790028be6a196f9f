"""The project's own errors: every bad input is one of these, with a message that says what."""

from __future__ import annotations


class RlguardError(Exception):
    """Base of every error rlguard raises on bad input; services count and report these."""


class ProtocolError(RlguardError):
    """A message or record that cannot be decoded or fails validation."""


class RecordFileError(RlguardError):
    """A transition-batch file that is missing, corrupt or inconsistent."""
