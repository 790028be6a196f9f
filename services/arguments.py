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


def detector_name(text: str) -> str:
    """A detector `<score>/<rule>` checked against the score and rule registries."""
    from rlguard.monitor.detector import DetectorSpec
    from rlguard.monitor.errors import MonitorError

    try:
        return DetectorSpec.parse(text).name
    except MonitorError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def detector_help() -> str:
    from rlguard.monitor.rules import RULES
    from rlguard.monitor.scores import SCORE_NAMES

    return (f"detector <score>/<rule>: scores {', '.join(SCORE_NAMES)}; rules "
            f"{', '.join(RULES)} (window-<steps>, cusum-<allowance>, page-hinkley-<allowance>);"
            " default: the one the partition deploys")
