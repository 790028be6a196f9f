"""A node's shutdown is bounded even when the bus stalls while closing."""

from __future__ import annotations

import logging
import threading
import time

import pytest

from rlguard.services import bus as bus_module
from rlguard.services.bus import Bus


def test_a_stalled_close_returns_after_the_bound_and_says_so(
        monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(bus_module, "CLOSE_TIMEOUT_S", 0.2)
    released = threading.Event()
    stalled = object.__new__(Bus)  # no session: only the bound is under test
    monkeypatch.setattr(stalled, "_close", lambda: released.wait(5.0), raising=False)
    t0 = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="rlguard.services.bus"):
        stalled.close()
    assert time.monotonic() - t0 < 2.0
    assert "took more than 0.2 s" in caplog.text
    released.set()


def test_a_close_that_finishes_says_nothing(
        monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    done = object.__new__(Bus)
    calls: list[int] = []
    monkeypatch.setattr(done, "_close", lambda: calls.append(1), raising=False)
    with caplog.at_level(logging.WARNING, logger="rlguard.services.bus"):
        done.close()
    assert calls == [1] and "took more than" not in caplog.text
