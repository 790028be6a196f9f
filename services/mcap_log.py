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

from protocol import (
    EpisodeStart,
    GroundTruth,
    Keys,
    Message,
    ProtocolError,
    RecordFileError,
    Transition,
    decode,
    run_id_of,
)
from protocol.batch import TransitionBatch

MESSAGE_ENCODING = "msgpack"
SCHEMA_PREFIX = "rlguard."
_NS = 1_000_000_000


def _ns(seconds: float) -> int:
    return round(seconds * _NS)


@dataclass(frozen=True)
class LoggedMessage:
    """One recorded message: its key, the message, when it was received and published."""

    key: str
    message: Message
    log_time_ns: int
    publish_time_ns: int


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
        """The run's perceived stream (episode starts and transitions), in receive order."""
        key = Keys(run_id).perceived_stream
        return [m for m in self.messages if m.key == key
                and isinstance(m.message, EpisodeStart | Transition)]

    def of_kind(self, run_id: str, kind: type[Message]) -> list[LoggedMessage]:
        return [m for m in self.messages
                if isinstance(m.message, kind) and run_id_of(m.key) == run_id]

    def batch(self, run_id: str) -> TransitionBatch:
        """The run's perceived transitions as a batch, labelled by the run's ground truth."""
        transitions = [m.message for m in self.perceived(run_id)
                       if isinstance(m.message, Transition)]
        if not transitions:
            msg = f"run {run_id!r} has no perceived transitions in the recording"
            raise RecordFileError(msg)
        labels = {m.message.global_step: (m.message.index if m.message.attacked else 0)
                  for m in self.of_kind(run_id, GroundTruth)
                  if isinstance(m.message, GroundTruth)}
        starts = [m.message for m in self.perceived(run_id)
                  if isinstance(m.message, EpisodeStart)]
        return TransitionBatch(
            domain=starts[0].domain if starts else run_id,
            s=np.array([t.s for t in transitions], dtype=np.float64),
            a=np.array([np.atleast_1d(t.a) for t in transitions], dtype=np.float64),
            s_next=np.array([t.s_next for t in transitions], dtype=np.float64),
            r=np.array([t.r for t in transitions], dtype=np.float64),
            episode=np.array([t.episode for t in transitions], dtype=np.int64),
            step=np.array([t.step for t in transitions], dtype=np.int64),
            terminated=np.array([t.terminated for t in transitions], dtype=bool),
            truncated=np.array([t.truncated for t in transitions], dtype=bool),
            label=np.array([labels.get(t.global_step, 0) for t in transitions], dtype=np.int64),
        )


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
                    LoggedMessage(channel.topic, message, record.log_time, record.publish_time))
        except (McapError, struct.error, EOFError, ValueError) as exc:
            if not recording.messages and stream.tell() <= 8:
                msg = f"{path}: not an MCAP recording ({exc})"
                raise RecordFileError(msg) from exc
            recording.truncated = True  # a torn tail: keep what came before it
    return recording
