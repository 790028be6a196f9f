"""Recorded streams replayed onto a real bus, and the demo end to end as a user runs it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace as dc_replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from rlguard.monitor.partition import Partition
from rlguard.protocol import GroundTruth, Keys, Score, encode
from rlguard.protocol.batch import TransitionBatch
from rlguard.services.mcap_log import McapLog, Recording, read_log
from rlguard.services.recording import batch_steps, recording_steps, replay, score_line
from rlguard.services.settings import (
    EnvNodeSettings,
    MonitorNodeSettings,
    ProxyNodeSettings,
    VictimNodeSettings,
)
from tests.integration.conftest import Hub

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[2]
SHIPPED = REPO / "monitor" / "partitions" / "cartpole.npz"


def _attacked_batch(partition: Partition) -> TransitionBatch:
    """One clean episode of the shipped victim (first 40 steps), then its s' shifted by +5 from
    step 35 on, as a perceived stream would show it (the shift carries into the next s)."""
    from rlguard.simulators.collect import collect_clean
    from rlguard.simulators.victims import load_victim

    clean = collect_clean(load_victim(partition.env_id), partition.env_id, 1, seed=777,
                          progress=False)
    keep = np.arange(40)
    s, s_next = clean.s[keep].copy(), clean.s_next[keep].copy()
    label = np.zeros(40, dtype=np.int64)
    s_next[35:] += 5.0
    s[36:] += 5.0
    label[35:] = 1
    return TransitionBatch(
        domain=partition.env_id, s=s, a=clean.a[keep], s_next=s_next, r=clean.r[keep],
        episode=np.zeros(40, dtype=np.int64), step=np.arange(40),
        terminated=np.zeros(40, dtype=bool), truncated=np.zeros(40, dtype=bool), label=label,
    )


def test_replayed_stream_is_scored_completely(hub: Hub) -> None:
    """Every replayed row is scored; the shifted rows alarm and the others do not."""
    partition = Partition.load(SHIPPED)
    hub.start("monitor", MonitorNodeSettings(run_id="*", partition=SHIPPED,
                                             bus=hub.client(), idle_timeout_s=30))
    batch = _attacked_batch(partition)
    report = replay(batch_steps(batch, "replay-1"), hub.client(), "replay-1", wait_s=20)
    assert report.sent == report.scores == 40
    assert report.missing_scores == 0
    assert report.first_alarm_step == 35
    assert report.as_dict()["tpr"] == 1.0
    assert report.as_dict()["fpr"] == 0.0


def test_a_second_replay_under_the_same_run_id_gets_its_own_scores(hub: Hub) -> None:
    """The monitor scored run "again" before (an attacked replay); a clean replay under the
    same run id is offered those cached scores for the same global steps, and ignores them."""
    partition = Partition.load(SHIPPED)
    hub.start("monitor", MonitorNodeSettings(run_id="*", partition=SHIPPED,
                                             bus=hub.client(), idle_timeout_s=30))
    attacked = _attacked_batch(partition)
    first = replay(batch_steps(attacked, "again"), hub.client(), "again", wait_s=20)
    assert first.first_alarm_step == 35
    time.sleep(2.5)  # a later replay, as a user starts one: the cache is offered by then
    clean = dc_replace(attacked, s=attacked.s.copy(), s_next=attacked.s_next.copy(),
                    label=np.zeros(40, dtype=np.int64))
    clean.s_next[35:] -= 5.0
    clean.s[36:] -= 5.0
    # Paced as recorded, 20 ms a step: the cache's offer (within a heartbeat, 100 ms) comes
    # before the later steps' own scores, as it does for any replay longer than that.
    paced = [dc_replace(step, log_time_ns=i * 20_000_000)
             for i, step in enumerate(batch_steps(clean, "again"))]
    distances: dict[int, float] = {}
    second = replay(paced, hub.client(), "again", speed=1.0, wait_s=20,
                    on_score=lambda score, _step: distances.setdefault(score.global_step,
                                                                       score.distance))
    assert second.sent == second.scores == 40
    assert second.alarms == 0 and second.first_alarm_step is None
    want, _ = partition.score_batch(partition.layout.from_batch(clean))
    np.testing.assert_array_equal([distances[g] for g in range(40)], want)


def test_replay_keeps_the_recorded_timing(hub: Hub, tmp_path: Path) -> None:
    """`speed=1.0` spreads a recording made over 1 s over at least that long; 2.0 over half."""
    partition = Partition.load(SHIPPED)
    hub.start("monitor", MonitorNodeSettings(run_id="*", partition=SHIPPED,
                                             bus=hub.client(), idle_timeout_s=30))
    batch = _attacked_batch(partition)
    path = tmp_path / "paced.mcap"
    log = McapLog(path)
    for i, step in enumerate(batch_steps(batch, "paced")[:11]):  # a start, ten transitions
        log.write(Keys("paced").perceived_stream, encode(step.message), 50.0 + 0.1 * i)
    log.close()
    steps = recording_steps(read_log(path), "paced")
    for speed, at_least in ((1.0, 0.95), (2.0, 0.47)):
        started = time.monotonic()
        report = replay(steps, hub.client(), f"paced-{int(speed)}", speed=speed, wait_s=20)
        assert time.monotonic() - started >= at_least
        assert report.sent == report.scores == 10


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "rlguard", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout, check=False)


def _live_lines(recording: Recording, run_id: str) -> dict[int, dict[str, object]]:
    """The live monitor's scores in the recording, as score lines, by global step."""
    return {m.message.global_step: score_line(m.message)
            for m in recording.of_kind(run_id, Score) if isinstance(m.message, Score)}


def test_record_score_replay_round_trip(hub: Hub, tmp_path: Path) -> None:
    """A live attacked run recorded to MCAP by `rlguard record`; `rlguard score` reproduces its
    live scores bit for bit; `rlguard replay` of the file gets the same scores and labels back;
    a torn copy reads up to its last complete message."""
    run, out = "recorded", tmp_path / "run.mcap"
    recorder = subprocess.Popen(
        [sys.executable, "-m", "rlguard", "record", "--run-id", run, "--out", str(out),
         "--connect", hub.endpoint, "--duration", "120"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert not hub.bus.await_nodes(run, ["recorder"], timeout_s=30)
        hub.bus.subscribe(Keys(run).episode_end, "end")
        bus = hub.client()
        hub.start("monitor", MonitorNodeSettings(run_id=run, partition=SHIPPED, bus=bus,
                                                 idle_timeout_s=30))
        hub.start("proxy", ProxyNodeSettings(run_id=run, attack="uniform", bus=bus,
                                             attack_from_episode=1, idle_timeout_s=30))
        hub.start("victim", VictimNodeSettings(run_id=run, bus=bus, idle_timeout_s=30))
        hub.start("env", EnvNodeSettings(run_id=run, episodes=2, seed=3, bus=bus,
                                         await_nodes=["proxy", "victim", "monitor"],
                                         idle_timeout_s=30))
        ends = hub.collect(lambda seen: len(seen) == 2)
        assert [m.episode for _, m in ends] == [0, 1]
        time.sleep(1.0)  # the last scores reach the recorder too
    finally:
        recorder.send_signal(signal.SIGTERM)
        stdout, stderr = recorder.communicate(timeout=30)
    assert recorder.returncode == 0, stderr[-2000:]
    assert f"-> {out}" in stdout

    # A standard MCAP reader lists the channels and their message counts.
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    counts = {(c.topic, summary.schemas[c.schema_id].name):
              summary.statistics.channel_message_counts[c.id]
              for c in summary.channels.values()}
    keys = Keys(run)
    n_steps = counts[(keys.perceived_stream, "rlguard.transition")]
    assert n_steps > 20
    assert counts[(keys.perceived_stream, "rlguard.episode_start")] == 2
    assert counts[(keys.true_stream, "rlguard.transition")] == n_steps
    assert counts[(keys.ground_truth, "rlguard.ground_truth")] == n_steps
    assert counts[(keys.score, "rlguard.score")] == n_steps
    assert counts[(keys.alarm, "rlguard.alarm")] >= 1  # the attacked episode was caught
    assert counts[(keys.episode_end, "rlguard.episode_end")] == 2

    recording = read_log(out)
    assert not recording.truncated
    live = _live_lines(recording, run)
    assert sorted(live) == list(range(n_steps))
    for logged in recording.messages:  # publish time is the message's own timestamp
        assert logged.publish_time_ns == round(logged.message.timestamp * 1e9)
        assert logged.log_time_ns >= logged.publish_time_ns - 5_000_000  # same clock, loopback

    # Offline scoring reproduces the live scores bit for bit, with the ground-truth labels.
    scores_path = tmp_path / "scores.jsonl"
    proc = _cli("score", str(out), "--partition", str(SHIPPED), "--out", str(scores_path))
    assert proc.returncode == 0, proc.stderr[-2000:]
    offline = [json.loads(line) for line in scores_path.read_text().splitlines()]
    assert len(offline) == n_steps
    truth = {m.message.global_step: m.message for m in recording.of_kind(run, GroundTruth)}
    attacked_steps = 0
    for line in offline:
        step = line["global_step"]
        expected = dict(live[step])
        assert {k: line[k] for k in expected} == expected
        assert line["label"] == (truth[step].index if truth[step].attacked else 0)
        attacked_steps += int(line["label"] != 0)
    assert attacked_steps > 0

    # The file replayed through the CLI, its own router and monitor: the same verdicts.
    proc = _cli("replay", str(out), "--partition", str(SHIPPED), "--as-run", "again")
    assert proc.returncode == 0, proc.stderr[-2000:]
    replayed = [json.loads(line) for line in proc.stdout.splitlines()]
    assert sorted(r["global_step"] for r in replayed) == list(range(n_steps))
    # The replay is a session of its own: one session on every score, not the recorded one.
    (replay_session,) = {line["session"] for line in replayed}
    assert replay_session not in {line["session"] for line in live.values()}
    for line in replayed:
        # Another run id and session are other bytes: the digest is of the replayed ones.
        expected = dict(live[line["global_step"]], run_id="again", session=replay_session,
                        digest=line["digest"])
        assert line["digest"] != live[line["global_step"]]["digest"]
        assert {k: line[k] for k in expected} == expected
        assert line["label"] == offline[line["global_step"]]["label"]

    # The recorder killed mid-write: everything up to the last complete message is readable.
    torn = tmp_path / "torn.mcap"
    data = out.read_bytes()
    torn.write_bytes(data[: len(data) // 2])
    partial = read_log(torn)
    assert partial.truncated
    assert 0 < len(partial.messages) < len(recording.messages)
    assert [m.message for m in partial.messages] == \
        [m.message for m in recording.messages[: len(partial.messages)]]
    # ... and a clean-data fit refuses the attacked rows it carries (the labels came along).
    proc = _cli("fit", "--data", str(out), "--k", "8", "--out", str(tmp_path / "p.npz"))
    assert proc.returncode == 2 and "nonzero label" in proc.stderr


def test_demo_detects_attack_halts_agent_and_leaves_no_process(tmp_path: Path) -> None:
    """`rlguard demo --json` reports the attack detected, the agent halted, no clean halts;
    the env, proxy and victim in one process (the default) or each in its own (`--separate`)
    run the same episodes, step for step."""
    colocated = _demo(tmp_path, [])
    separate = _demo(tmp_path, ["--separate"])
    assert colocated["episodes"] == separate["episodes"]
    assert colocated["first_alarm_step"] == separate["first_alarm_step"]


def _demo(tmp_path: Path, flags: list[str]) -> dict[str, Any]:
    out = tmp_path / "summary.json"
    run_id = f"demo-test-{os.getpid()}"
    proc = subprocess.run(
        [sys.executable, "-m", "rlguard", "demo", "--clean-episodes", "3",
         "--attack-episodes", "2", "--timeout", "90", "--run-id", run_id, "--json", str(out),
         *flags],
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
    # The stepping rate is over the run's own loop: node and env start-up are outside it.
    t = summary["timings_s"]
    assert 0 < t["stepping"] < t["run"]
    rate = (summary["scores_received"] - 1) / t["stepping"]
    assert abs(t["steps_per_s"] - rate) <= 0.01 * rate
    assert not summary["errors"]
    leftover = subprocess.run(["pgrep", "-f", "--", f"--run-id {run_id} "],
                              capture_output=True, text=True, check=False)
    assert leftover.stdout.strip() == ""
    return summary


def test_killed_recorder_leaves_a_readable_file(hub: Hub, tmp_path: Path) -> None:
    """`rlguard record` SIGKILLed mid-run: its file reads back every message it had received."""
    run, out = "killed", tmp_path / "killed.mcap"
    recorder = subprocess.Popen(
        [sys.executable, "-m", "rlguard", "record", "--run-id", run, "--out", str(out),
         "--connect", hub.endpoint], cwd=REPO, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    try:
        assert not hub.bus.await_nodes(run, ["recorder"], timeout_s=30)
        batch = _attacked_batch(Partition.load(SHIPPED))
        sent = [step.message for step in batch_steps(batch, run)]
        for message in sent:
            hub.bus.publish(Keys(run).perceived_stream, message)
        time.sleep(2.0)  # received and flushed: the recorder flushes whenever it is idle
    finally:
        recorder.kill()
        recorder.communicate(timeout=30)
    recording = read_log(out)
    assert recording.truncated  # no summary, no footer: the writer never finished
    assert [m.message for m in recording.messages] == sent
