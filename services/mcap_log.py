"""Bus recordings as MCAP files: every message of a run, as it was on the wire.

One MCAP channel per (key, message kind), its topic the zenoh key, its schema named after the
kind (`rlguard.transition`, ...), its message encoding `msgpack` (the bytes are exactly the
payload that was received). Log time is the receive time, publish time the message's own
timestamp, both in nanoseconds since the epoch.

Messages are written unchunked, so a recording whose recorder was killed is readable up to its
last complete message: `read_log` stops at a torn tail and says so.
"""

from __future__ import annotations

import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer
from numpy.typing import NDArray

from rlguard.protocol import (
    EpisodeStart,
    GroundTruth,
    Keys,
    Message,
    ProtocolError,
    RecordFileError,
    Transition,
    TransitionBlock,
    decode,
    run_id_of,
)
from rlguard.protocol.batch import TransitionBatch

MESSAGE_ENCODING = "msgpack"
SCHEMA_PREFIX = "rlguard."
_NS = 1_000_000_000
#: A perceived transition's fields, one per row of a batch (of a block: one per column).
_ROW_FIELDS = ("s", "a", "s_next", "r", "episode", "step", "global_step", "terminated",
               "truncated")


def _ns(seconds: float) -> int:
    return round(seconds * _NS)


@dataclass(frozen=True)
class LoggedMessage:
    """One recorded message: its key, the message, when it was received and published."""

    key: str
    message: Message
    log_time_ns: int
    publish_time_ns: int
    #: The bytes as received: a verdict's digest names them (`rlguard.protocol.codec.digest`).
    payload: bytes = b""


class McapLog:
    """Writes a recording; `close()` finishes the file (a killed writer leaves a readable one)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] = self.path.open("wb")
        self._writer = Writer(self._file, use_chunking=False, compression=CompressionType.NONE)
        self._writer.start(profile="", library="rlguard")
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._sequence: Counter[int] = Counter()
        self.written = 0
        self.rejected = 0

    def write(self, key: str, payload: bytes, receive_time_s: float) -> Message | None:
        """Record one received payload; an undecodable one is counted and left out."""
        try:
            message = decode(payload)
        except ProtocolError:
            self.rejected += 1
            return None
        channel = self._channel(key, message.kind)
        self._sequence[channel] += 1
        self._writer.add_message(channel, log_time=_ns(receive_time_s), data=payload,
                                 publish_time=_ns(message.timestamp),
                                 sequence=self._sequence[channel])
        self.written += 1
        return message

    def _channel(self, key: str, kind: str) -> int:
        channel = self._channels.get((key, kind))
        if channel is None:
            schema = self._schemas.get(kind)
            if schema is None:
                schema = self._schemas[kind] = self._writer.register_schema(
                    SCHEMA_PREFIX + kind, "", b"")
            channel = self._channels[(key, kind)] = self._writer.register_channel(
                key, MESSAGE_ENCODING, schema, {"kind": kind})
        return channel

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._writer.finish()
            self._file.close()


@dataclass
class Recording:
    """A read recording: its messages in receive order, and whether its tail was torn."""

    messages: list[LoggedMessage] = field(default_factory=list)
    truncated: bool = False
    undecodable: int = 0

    def runs(self) -> list[str]:
        return sorted({run_id_of(m.key) for m in self.messages})

    def run(self, run_id: str | None) -> str:
        """`run_id`, or the one run the recording holds (an error if it holds several)."""
        runs = self.runs()
        if run_id is None:
            if len(runs) != 1:
                msg = f"the recording holds runs {runs}: choose one with --run-id"
                raise RecordFileError(msg)
            return runs[0]
        if run_id not in runs:
            msg = f"run {run_id!r} is not in the recording (it holds {runs})"
            raise RecordFileError(msg)
        return run_id

    def perceived(self, run_id: str) -> list[LoggedMessage]:
        """The run's perceived stream (episode starts, transitions and blocks of them), in
        receive order."""
        key = Keys(run_id).perceived_stream
        return [m for m in self.messages if m.key == key
                and isinstance(m.message, EpisodeStart | Transition | TransitionBlock)]

    def of_kind(self, run_id: str, kind: type[Message]) -> list[LoggedMessage]:
        return [m for m in self.messages
                if isinstance(m.message, kind) and run_id_of(m.key) == run_id]

    def batch(self, run_id: str) -> TransitionBatch:
        """The run's perceived transitions as a batch, labelled by the run's ground truth.

        A block's rows are the transitions of its lanes: each lane's episodes become episodes
        of their own, back to back in the order they began, their steps in order.
        """
        return self.batch_and_steps(run_id)[0]

    def batch_and_steps(self, run_id: str) -> tuple[TransitionBatch, NDArray[np.int64]]:
        """`batch`, and the global step of each of its rows."""
        rows: dict[str, list[object]] = {name: [] for name in (*_ROW_FIELDS, "lane")}
        for logged in self.perceived(run_id):
            message = logged.message
            if isinstance(message, Transition):
                for name in _ROW_FIELDS:
                    value = getattr(message, name)
                    rows[name].append(np.atleast_1d(value) if name == "a" else value)
                rows["lane"].append(0)
            elif isinstance(message, TransitionBlock):
                cols = message.columns()
                for name in (*_ROW_FIELDS, "lane"):
                    rows[name].extend(cols[name])
        if not rows["s"]:
            msg = f"run {run_id!r} has no perceived transitions in the recording"
            raise RecordFileError(msg)
        labels = {m.message.global_step: (m.message.index if m.message.attacked else 0)
                  for m in self.of_kind(run_id, GroundTruth)
                  if isinstance(m.message, GroundTruth)}
        starts = [m.message for m in self.perceived(run_id)
                  if isinstance(m.message, EpisodeStart)]
        episode = np.array(rows["episode"], dtype=np.int64)
        if any(rows["lane"]):  # one episode per (lane, episode), numbered as they began
            first_seen: dict[tuple[int, int], int] = {}
            episode = np.array([first_seen.setdefault((int(lane), int(ep)), len(first_seen))
                                for lane, ep in zip(rows["lane"], episode, strict=True)],
                               dtype=np.int64)
        order = np.argsort(episode, kind="stable") if any(rows["lane"]) else \
            np.arange(len(episode))
        column = {name: np.asarray(rows[name])[order] for name in _ROW_FIELDS}
        return TransitionBatch(
            domain=starts[0].domain if starts else run_id,
            s=column["s"].astype(np.float64),
            a=column["a"].astype(np.float64),
            s_next=column["s_next"].astype(np.float64),
            r=column["r"].astype(np.float64),
            episode=episode[order],
            step=column["step"].astype(np.int64),
            terminated=column["terminated"].astype(bool),
            truncated=column["truncated"].astype(bool),
            label=np.array([labels.get(int(g), 0) for g in column["global_step"]],
                           dtype=np.int64),
        ), column["global_step"].astype(np.int64)


def is_mcap(path: str | Path) -> bool:
    return Path(path).suffix.lower() == ".mcap"


def read_log(path: str | Path) -> Recording:
    """Every complete message of a recording, in the order it was received."""
    path = Path(path)
    recording = Recording()
    try:
        stream = path.open("rb")
    except OSError as exc:
        msg = f"{path}: cannot open the recording ({exc})"
        raise RecordFileError(msg) from exc
    with stream:
        reader = NonSeekingReader(stream)
        try:
            for _schema, channel, record in reader.iter_messages(log_time_order=False):
                try:
                    message = decode(record.data)
                except ProtocolError:
                    recording.undecodable += 1
                    continue
                recording.messages.append(
                    LoggedMessage(channel.topic, message, record.log_time, record.publish_time,
                                  record.data))
        except (McapError, struct.error, EOFError, ValueError) as exc:
            if not recording.messages and stream.tell() <= 8:
                msg = f"{path}: not an MCAP recording ({exc})"
                raise RecordFileError(msg) from exc
            recording.truncated = True  # a torn tail: keep what came before it
    return recording
