"""Recorded streams replayed onto a real bus, and the demo end to end as a user runs it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from monitor.partition import Partition
from protocol.batch import TransitionBatch
from services.recording import record, replay
from services.settings import MonitorNodeSettings
from tests.integration.conftest import Hub

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[2]


def _attacked_batch(partition: Partition) -> TransitionBatch:
    """One clean episode of the shipped victim (first 40 steps), then its s' shifted by +5 from
    step 35 on, as a perceived stream would show it (the shift carries into the next s)."""
    from simulators.collect import collect_clean
    from simulators.victims import load_victim

    clean = collect_clean(load_victim("cartpole"), "cartpole", 1, seed=777, progress=False)
    keep = np.arange(40)
    s, s_next = clean.s[keep].copy(), clean.s_next[keep].copy()
    label = np.zeros(40, dtype=np.int64)
    s_next[35:] += 5.0
    s[36:] += 5.0
    label[35:] = 1
    return TransitionBatch(
        domain="cartpole", s=s, a=clean.a[keep], s_next=s_next, r=clean.r[keep],
        episode=np.zeros(40, dtype=np.int64), step=np.arange(40),
        terminated=np.zeros(40, dtype=bool), truncated=np.zeros(40, dtype=bool), label=label,
    )


def test_replayed_stream_is_scored_completely(hub: Hub, cartpole_partition: Path) -> None:
    """Every replayed row is scored; the shifted rows alarm and the others do not."""
    partition = Partition.load(cartpole_partition)
    hub.start("monitor", MonitorNodeSettings(run_id="*", partition=cartpole_partition,
                                             bus=hub.client(), idle_timeout_s=30))
    batch = _attacked_batch(partition)
    report = replay(batch, hub.client(), "replay-1", wait_s=20, progress=False)
    assert report.sent == report.scores == 40
    assert report.missing_scores == 0
    assert report.first_alarm_step == 35
    assert report.as_dict()["tpr"] == 1.0
    assert report.as_dict()["fpr"] == 0.0


def test_record_then_replay_round_trip(hub: Hub, cartpole_partition: Path) -> None:
    """A stream recorded off the bus equals the stream that was published."""
    partition = Partition.load(cartpole_partition)
    batch = _attacked_batch(partition)
    hub.start("monitor", MonitorNodeSettings(run_id="*", partition=cartpole_partition,
                                             bus=hub.client(), idle_timeout_s=30))
    recorded: list[TransitionBatch] = []
    ready = threading.Event()
    recorder = threading.Thread(
        target=lambda: recorded.append(
            record(hub.client(), "rec", "cartpole", duration_s=6.0, ready=ready)
        )
    )
    recorder.start()
    assert ready.wait(20)
    assert not hub.bus.await_nodes("rec", ["recorder"], timeout_s=20)
    report = replay(batch, hub.client(), "rec", wait_s=20, progress=False)
    recorder.join(timeout=20)
    assert report.scores == 40
    (got,) = recorded
    assert len(got) == 40
    np.testing.assert_array_equal(got.s_next, batch.s_next)
    np.testing.assert_array_equal(got.a, batch.a)


def test_demo_detects_attack_halts_agent_and_leaves_no_process(tmp_path: Path) -> None:
    """`rlguard demo --json` reports the attack detected, the agent halted, no clean halts."""
    out = tmp_path / "summary.json"
    run_id = f"demo-test-{os.getpid()}"
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "demo", "--clean-episodes", "3",
         "--attack-episodes", "2", "--timeout", "90", "--run-id", run_id, "--json", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=150, check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads(out.read_text())
    assert summary["clean_episodes"] == 3
    assert summary["clean_false_alarms"] == 0
    assert summary["clean_false_alarms_paper_rule"] >= 1  # eq. 6 cries wolf on clean episodes
    assert summary["halted"] is True
    assert summary["first_alarm_step"] >= summary["attack_start_step"]
    assert summary["transitions_sent"] == summary["scores_received"]
    assert not summary["errors"]
    leftover = subprocess.run(["pgrep", "-f", "--", f"--run-id {run_id} "],
                              capture_output=True, text=True, check=False)
    assert leftover.stdout.strip() == ""
