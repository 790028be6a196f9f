"""Argument types shared by several `rlguard` sub-commands."""

from __future__ import annotations

import argparse


def positive_ints(text: str) -> tuple[int, ...]:
    """`"64,256,1024"` -> (64, 256, 1024); anything else is an argparse error."""
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError as exc:
        msg = f"expected comma-separated integers, got {text!r}"
        raise argparse.ArgumentTypeError(msg) from exc
    if not values or min(values) < 1:
        msg = f"expected positive integers, got {text!r}"
        raise argparse.ArgumentTypeError(msg)
    return values
