"""Errors raised by the simulators package; all are `RlguardError`s so services can report them."""

from __future__ import annotations

from rlguard.protocol.errors import RlguardError


class DomainError(RlguardError):
    """An unknown domain name or an inconsistent domain configuration."""


class CheckpointError(RlguardError):
    """A victim checkpoint that is missing, corrupt, or made for another domain or victim kind."""
