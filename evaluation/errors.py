"""Errors of the offline evaluation harness."""

from __future__ import annotations

from rlguard.protocol.errors import RlguardError


class PaperDataError(RlguardError):
    """A file in the authors' text format that cannot be read (the message names file and line)."""
