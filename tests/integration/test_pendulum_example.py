"""examples/pendulum end to end, as a user runs it: collect -> fit -> guard -> noise caught."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[2]


def test_pendulum_example_guards_clean_and_catches_noise(tmp_path: Path) -> None:
    """Clean episodes run their 200 steps unhalted; every noisy episode ends at its alarm."""
    out = tmp_path / "summary.json"
    proc = subprocess.run(
        [sys.executable, "-m", "examples.pendulum.run", "--workdir", str(tmp_path),
         "--fit-episodes", "400", "--clean-episodes", "3", "--attack-episodes", "2",
         # No dynamics score: a default test trains no network.
         "--scores", "centroid,mahalanobis", "--json", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=240, check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads(out.read_text())
    assert summary["clean_false_alarms"] == 0
    assert [run["steps"] for run in summary["clean"]] == [200, 200, 200]
    assert summary["attack_detected"] == summary["attack_episodes"] == 2
    for run in summary["attacked"]:
        # MonitoredEnv truncates on the alarm: the episode ends at the alarming step.
        assert run["steps"] == run["first_alarm_step"] + 1 < 200
    leftover = subprocess.run(["pgrep", "-f", "--", str(tmp_path / "pendulum.npz")],
                              capture_output=True, text=True, check=False)
    assert leftover.stdout.strip() == ""
