"""MCAP recordings without a bus: channels, times, torn tails, batches and fitting from one."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from rlguard.monitor.partition import Partition
from rlguard.protocol import EpisodeStart, GroundTruth, Keys, RecordFileError, Transition, encode
from rlguard.services.cli import main as rlguard
from rlguard.services.mcap_log import McapLog, read_log

RUN = "logged"
KEYS = Keys(RUN)


def _write(path: Path, episodes: int = 3, steps: int = 40, attacked: int = 2,
           truth_from: int = 0) -> None:
    """Perceived episodes with a two-component action, and ground truth attacking one (from
    episode `truth_from` on: before it, the truth is not recorded)."""
    rng = np.random.default_rng(0)
    log = McapLog(path)
    g = 0
    for episode in range(episodes):
        log.write(KEYS.perceived_stream, encode(EpisodeStart(
            run_id=RUN, episode=episode, global_step=g, domain="toy", observation=[0.0, 0.0],
            timestamp=100.0 + g)), receive_time_s=100.0 + g + 0.001)
        for step in range(steps):
            s, s_next = rng.normal(size=2).tolist(), rng.normal(size=2).tolist()
            log.write(KEYS.perceived_stream, encode(Transition(
                run_id=RUN, episode=episode, step=step, global_step=g, s=s,
                a=rng.uniform(-1, 1, size=2).tolist(), s_next=s_next, r=float(step),
                terminated=False, truncated=step == steps - 1, timestamp=100.0 + g)),
                receive_time_s=100.0 + g + 0.002)
            if episode >= truth_from:
                log.write(KEYS.ground_truth, encode(GroundTruth(
                    run_id=RUN, episode=episode, step=step, global_step=g,
                    attacked=episode == attacked, index=1 if episode == attacked else 0,
                    delta=[0.0, 0.0], strategy="toy",
                    timestamp=100.0 + g)), receive_time_s=100.0 + g + 0.003)
            g += 1
    assert log.write(KEYS.perceived_stream, b"\xc1", 999.0) is None  # undecodable: left out
    assert log.rejected == 1
    log.close()


def test_channels_schemas_and_times(tmp_path: Path) -> None:
    """One channel per key and kind, schema named per kind; log = receive, publish = stamp."""
    path = tmp_path / "run.mcap"
    _write(path)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    counts = {(c.topic, summary.schemas[c.schema_id].name, c.message_encoding):
              summary.statistics.channel_message_counts[c.id]
              for c in summary.channels.values()}
    assert counts == {
        (KEYS.perceived_stream, "rlguard.episode_start", "msgpack"): 3,
        (KEYS.perceived_stream, "rlguard.transition", "msgpack"): 120,
        (KEYS.ground_truth, "rlguard.ground_truth", "msgpack"): 120,
    }
    recording = read_log(path)
    assert not recording.truncated and len(recording.messages) == 243
    first = recording.messages[1]
    assert first.publish_time_ns == 100 * 10**9
    assert first.log_time_ns == 100_002_000_000


def test_batch_from_recording_and_fit_on_it(tmp_path: Path) -> None:
    """A recorded run becomes a batch (actions as columns, truth as labels); fit takes MCAP."""
    path = tmp_path / "run.mcap"
    _write(path)
    batch = read_log(path).batch(RUN)
    assert len(batch) == 120 and batch.action_dim == 2 and batch.domain == "toy"
    assert batch.label.tolist() == [0] * 80 + [1] * 40
    # fit refuses the attacked episode, and fits on the clean ones
    clean = tmp_path / "clean.mcap"
    _write(clean, episodes=6, attacked=-1)
    out = tmp_path / "p.npz"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert rlguard(["fit", "--data", str(path), "--k", "4", "--out", str(out)]) == 2
        # No dynamics score: a default test trains no network.
        assert rlguard(["fit", "--data", str(clean), "--k", "4", "--holdout-fraction", "0.5",
                        "--scores", "centroid,mahalanobis", "--out", str(out)]) == 0
    partition = Partition.load(out)
    assert partition.layout.action_dim == 2 and partition.layout.width == 7
    assert partition.env_id == "toy"


def test_score_writes_no_label_where_the_truth_is_unknown(tmp_path: Path) -> None:
    """`rlguard score` labels only rows whose ground truth was recorded."""
    clean, path, out = tmp_path / "clean.mcap", tmp_path / "run.mcap", tmp_path / "p.npz"
    _write(clean, episodes=6, attacked=-1)
    _write(path, truth_from=1)  # episode 0: no ground truth (an agent's own run)
    scores = tmp_path / "scores.jsonl"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert rlguard(["fit", "--data", str(clean), "--k", "4", "--holdout-fraction", "0.5",
                        "--scores", "centroid,mahalanobis", "--out", str(out)]) == 0
        assert rlguard(["score", str(path), "--partition", str(out), "--out",
                        str(scores)]) == 0
    lines = [json.loads(line) for line in scores.read_text().splitlines()]
    assert len(lines) == 120
    assert not any("label" in line or "adversarial" in line for line in lines[:40])
    assert [line["label"] for line in lines[40:]] == [0] * 40 + [1] * 40
    assert [line["adversarial"] for line in lines[40:]] == [False] * 40 + [True] * 40


def test_torn_tail_and_foreign_files(tmp_path: Path) -> None:
    """A file cut anywhere reads up to its last complete message; a non-MCAP file is refused."""
    path = tmp_path / "run.mcap"
    _write(path)
    data = path.read_bytes()
    whole = read_log(path).messages
    footless = tmp_path / "footless.mcap"  # cut in the summary: every message is still there
    footless.write_bytes(data[:-40])
    assert read_log(footless).truncated
    assert [m.message for m in read_log(footless).messages] == [m.message for m in whole]
    for cut in (len(data) // 3, 2 * len(data) // 3):
        torn = tmp_path / f"torn-{cut}.mcap"
        torn.write_bytes(data[:cut])
        partial = read_log(torn)
        assert partial.truncated
        assert 0 < len(partial.messages) < len(whole)
        assert [m.message for m in partial.messages] == [m.message for m in
                                                         whole[: len(partial.messages)]]
    foreign = tmp_path / "foreign.mcap"
    foreign.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordFileError, match="not an MCAP recording"):
        read_log(foreign)
    with pytest.raises(RecordFileError, match=r"run 'other' is not in the recording .*'logged'"):
        read_log(path).run("other")
