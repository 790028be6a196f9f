"""Shared fixtures: the authors' data folder (optional) and small helpers."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PAPER_DATA = REPO.parent / "shared" / "paper-data"


@pytest.fixture
def paper_data() -> Path:
    """The authors' published transitions in ../shared; the test is skipped when absent."""
    if not PAPER_DATA.is_dir():
        pytest.skip(f"authors' data not found at {PAPER_DATA}")
    return PAPER_DATA
