"""`rlguard control`, `alarms` and `watch` as processes, against a real loopback bus."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rlguard.protocol import (
    Alarm,
    Control,
    EpisodeEnd,
    EpisodeStart,
    Keys,
    Score,
    Transition,
)
from rlguard.services.settings import VictimNodeSettings

from .conftest import Hub

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[2]


def _rlguard(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "rlguard", *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _transition(run: str, step: int) -> Transition:
    return Transition(run_id=run, episode=0, step=step, global_step=step, s=[0.0] * 4, a=0,
                      s_next=[0.0, 0.0, 0.01, 0.0], r=1.0, terminated=False, truncated=False)


def _score(run: str, step: int, distance: float) -> Score:
    return Score(run_id=run, episode=0, step=step, global_step=step, distance=distance,
                 nearest_cluster=3, threshold=0.5, alarm=distance > 0.5, rule="calibrated",
                 paper_threshold=0.05, paper_alarm=True, partition_id="p")


def test_control_halts_the_victims_episode(hub: Hub) -> None:
    """`rlguard control RUN halt --episode 0` reaches the victim, which halts the episode."""
    run = "ctl"
    keys = Keys(run)
    hub.bus.subscribe(keys.control("env"), "env-control")
    # No monitor in this run: the victim must not suspend itself for want of one.
    hub.start("victim", VictimNodeSettings(run_id=run, bus=hub.client(), idle_timeout_s=30,
                                           on_monitor_loss="continue"))
    assert not hub.bus.await_nodes(run, ["victim"], timeout_s=30)
    hub.bus.publish(keys.perceived_stream, EpisodeStart(
        run_id=run, episode=0, global_step=0, domain="cartpole",
        observation=[0.0, 0.0, 0.01, 0.0]))
    proc = _rlguard("control", run, "halt", "--episode", "0", "--reason", "test",
                    "--connect", hub.endpoint)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert out.strip() == f"sent halt to {keys.control('victim')}"
    seen = hub.collect(lambda s: any(isinstance(m, Control) for _, m in s), timeout_s=20)
    (halt,) = [m for _, m in seen if isinstance(m, Control)]
    assert halt.command == "halt" and halt.episode == 0 and "test" in halt.reason

    nobody = _rlguard("control", "nobody", "attack-on", "--wait", "0.5",
                      "--connect", hub.endpoint)
    _, err = nobody.communicate(timeout=60)
    assert nobody.returncode == 2
    assert "no proxy node of run 'nobody' listens on rlguard/nobody/control/proxy" in err


def test_alarms_prints_json_lines(hub: Hub) -> None:
    """`rlguard alarms --json` prints each alarm of any run as one JSON object; bad input is
    counted, not fatal."""
    proc = _rlguard("alarms", "--run-id", "*", "--json", "--count", "2", "--duration", "60",
                    "--connect", hub.endpoint)
    try:
        assert not hub.bus.await_nodes("a1", ["alarms"], timeout_s=30)
        alarms = [Alarm(run_id=run, episode=1, step=4, global_step=9, distance=0.9,
                        threshold=0.5, rule="calibrated", partition_id="p")
                  for run in ("a1", "a2")]
        hub.bus.publish_raw(Keys("a1").alarm, b"\xc1")
        for alarm in alarms:
            hub.bus.publish(Keys(alarm.run_id).alarm, alarm)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    lines = [json.loads(line) for line in out.splitlines()]
    assert lines == [a.model_dump(exclude={"v"}) for a in alarms]
    assert "1 messages rejected" in err


def test_alarms_skips_an_earlier_sessions_cached_alarm(hub: Hub) -> None:
    """An alarm raised a minute before the subscriber started reaches it from the
    publisher's cache; it is counted on stderr, not printed as a live alarm."""
    old = Alarm(run_id="r1", episode=0, step=1, global_step=1, distance=0.9, threshold=0.5,
                rule="calibrated", partition_id="p", timestamp=time.time() - 60.0)
    hub.bus.publish(Keys("r1").alarm, old)  # before the subscriber: in the publisher's cache
    proc = _rlguard("alarms", "--run-id", "r1", "--json", "--count", "1", "--duration", "60",
                    "--connect", hub.endpoint)
    try:
        assert not hub.bus.await_nodes("r1", ["alarms"], timeout_s=30)
        time.sleep(1.0)  # the cache is offered when the subscriber meets the publisher
        live = Alarm(run_id="r1", episode=3, step=2, global_step=40, distance=0.8,
                     threshold=0.5, rule="calibrated", partition_id="p")
        hub.bus.publish(Keys("r1").alarm, live)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert [json.loads(line) for line in out.splitlines()] == [live.model_dump(exclude={"v"})]
    assert "1 alarms raised before this subscriber started were not printed" in err


def test_watch_shows_the_run(hub: Hub) -> None:
    """`rlguard watch RUN` (not on a terminal) ends with the run's state and last score."""
    run = "watched"
    keys = Keys(run)
    proc = _rlguard("watch", run, "--duration", "4", "--interval", "0.5",
                    "--connect", hub.endpoint)
    try:
        assert not hub.bus.await_nodes(run, ["watch"], timeout_s=30)
        hub.bus.publish(keys.perceived_stream, EpisodeStart(
            run_id=run, episode=0, global_step=0, domain="cartpole", observation=[0.0] * 4))
        for step, distance in enumerate((0.1, 0.2, 0.75)):
            hub.bus.publish(keys.perceived_stream, _transition(run, step))
            hub.bus.publish(keys.score, _score(run, step, distance))
        hub.bus.publish(keys.alarm, Alarm(run_id=run, episode=0, step=2, global_step=2,
                                          distance=0.75, threshold=0.5, rule="calibrated",
                                          partition_id="p"))
        hub.bus.publish(keys.episode_end, EpisodeEnd(run_id=run, episode=0, steps=3,
                                                     global_step=3, episode_return=3.0,
                                                     outcome="halted"))
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    last_two = out.splitlines()[-2:]
    assert last_two[0] == (f"run {run}: episode 0, step 3, 3 transitions, 3 scores, 1 alarms, "
                           "0 rejected inputs")
    assert last_two[1].startswith("  last score: step 2 0.75 / threshold 0.5 [")
    assert last_two[1].endswith("] ALARM (calibrated)")
