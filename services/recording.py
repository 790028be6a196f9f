"""Recorded streams on the bus: record every message of a run to MCAP, replay a perceived stream.

A replayed stream joins the bus exactly like a live agent: episode starts and transitions (or
blocks of them, as a vector env sent them) on its run's perceived-stream key, in their
recorded order. Its source is an MCAP recording
(`rlguard.services.mcap_log`) or a transition batch (`.npz`, whose episodes get their starts back).
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from rlguard.evaluation.metrics import adversarial_mask
from rlguard.protocol import (
    EpisodeStart,
    GroundTruth,
    Keys,
    ProtocolError,
    RlguardError,
    Score,
    ScoreBlock,
    Transition,
    TransitionBlock,
    decode,
)
from rlguard.protocol.batch import TransitionBatch
from rlguard.services.bus import Bus
from rlguard.services.mcap_log import McapLog, Recording, is_mcap, read_log
from rlguard.services.settings import BusSettings
from rlguard.simulators.spaces import SPACES_KEY, is_discrete


class ReplayError(RlguardError):
    """A replay or recording that could not be carried out."""


StreamMessage = EpisodeStart | Transition | TransitionBlock


@dataclass(frozen=True)
class ReplayStep:
    """One message of a perceived stream to replay; `label` is its ground truth, None when
    unknown (a recording without the proxy's ground truth: an agent's own run).

    A block's rows have their own: `row_truth`, (label, adversarial) row by row.
    """

    message: StreamMessage
    log_time_ns: int | None = None
    label: int | None = None
    adversarial: bool | None = None
    row_truth: tuple[tuple[int | None, bool | None], ...] = ()
    #: The message's bytes as recorded (None: not recorded, an `.npz` batch's step): offline
    #: scores then name the digest the live monitor's did.
    payload: bytes | None = None

    def rows(self) -> dict[int, ReplayStep]:
        """The step's transitions by global step, each with its own ground truth."""
        message = self.message
        if isinstance(message, Transition):
            return {message.global_step: self}
        if isinstance(message, TransitionBlock):
            truth = self.row_truth or ((None, None),) * message.rows
            return {g: replace(self, label=label, adversarial=adversarial,
                                           row_truth=())
                    for g, (label, adversarial) in zip(
                        message.columns()["global_step"].tolist(), truth, strict=True)}
        return {}


def scores_of(message: object) -> list[Score]:
    """The scores a monitor's reply carries: a `Score`, or each row of a `ScoreBlock`."""
    if isinstance(message, Score):
        return [message]
    if isinstance(message, ScoreBlock):
        return message.scores()
    return []


@dataclass
class ReplayReport:
    """What came back from the monitor for a replayed stream."""

    sent: int = 0
    scores: int = 0
    alarms: int = 0
    paper_alarms: int = 0
    alarm_on_attacked: int = 0
    alarm_on_clean: int = 0
    attacked: int = 0
    #: Rows whose ground truth is known clean (rows of unknown truth count in neither).
    clean: int = 0
    missing_scores: int = 0
    first_alarm_step: int | None = None

    def as_dict(self) -> dict[str, object]:
        clean = self.clean
        return {
            "sent": self.sent,
            "scores": self.scores,
            "missing_scores": self.missing_scores,
            "alarms": self.alarms,
            "paper_rule_alarms": self.paper_alarms,
            "first_alarm_step": self.first_alarm_step,
            "attacked_rows": self.attacked,
            "tpr": self.alarm_on_attacked / self.attacked if self.attacked else None,
            "fpr": self.alarm_on_clean / clean if clean else None,
        }


def batch_actions(batch: TransitionBatch) -> list[int | list[float]]:
    """The batch's actions as transitions carry them: indices, or components of a Box action."""
    if is_discrete(batch.meta.get(SPACES_KEY, {}).get("action_space")):
        return [int(a) for a in batch.a[:, 0]]
    return batch.a.tolist()


def batch_steps(batch: TransitionBatch, run_id: str) -> list[ReplayStep]:
    """The batch's rows as a perceived stream: an episode start before each episode's rows."""
    actions = batch_actions(batch)
    adversarial = adversarial_mask(batch.label, batch.episode)
    steps: list[ReplayStep] = []
    for i in range(len(batch)):
        if i == 0 or batch.episode[i] != batch.episode[i - 1]:
            steps.append(ReplayStep(EpisodeStart(
                run_id=run_id, episode=int(batch.episode[i]), global_step=i,
                domain=batch.domain[:64] or "unknown", observation=batch.s[i].tolist())))
        steps.append(ReplayStep(
            Transition(
                run_id=run_id, episode=int(batch.episode[i]), step=int(batch.step[i]),
                global_step=i, s=batch.s[i].tolist(), a=actions[i],
                s_next=batch.s_next[i].tolist(), r=float(batch.r[i]),
                terminated=bool(batch.terminated[i]), truncated=bool(batch.truncated[i])),
            label=int(batch.label[i]), adversarial=bool(adversarial[i])))
    return steps


def recording_steps(recording: Recording, run_id: str) -> list[ReplayStep]:
    """A recorded run's perceived stream with its ground truth, in receive order."""
    truth = {int(g): (int(label), bool(adversarial)) for g, label, adversarial in
             _ground_truth(recording, run_id)}
    steps = []
    for logged in recording.perceived(run_id):
        message = logged.message
        assert isinstance(message, EpisodeStart | Transition | TransitionBlock)
        if isinstance(message, Transition):
            label, attacked = truth.get(message.global_step, (None, None))
            steps.append(ReplayStep(message, logged.log_time_ns, label, attacked,
                                     payload=logged.payload or None))
        elif isinstance(message, TransitionBlock):
            rows = tuple(truth.get(g, (None, None))
                         for g in message.columns()["global_step"].tolist())
            steps.append(ReplayStep(message, logged.log_time_ns, row_truth=rows,
                                     payload=logged.payload or None))
        else:
            steps.append(ReplayStep(message, logged.log_time_ns,
                                    payload=logged.payload or None))
    return steps


def _ground_truth(recording: Recording, run_id: str) -> list[tuple[int, int, bool]]:
    """(global step, label, adversarial) of every perceived transition of the run whose
    ground truth was recorded (a run without the proxy, an agent's own, has none)."""
    batch, global_steps = recording.batch_and_steps(run_id)
    known = {m.message.global_step for m in recording.of_kind(run_id, GroundTruth)
             if isinstance(m.message, GroundTruth)}
    adversarial = adversarial_mask(batch.label, batch.episode)
    return [row for row in zip(global_steps.tolist(), batch.label.tolist(),
                               adversarial.tolist(), strict=True) if row[0] in known]


def load_steps(path: Path, run_id: str | None) -> tuple[str, list[ReplayStep]]:
    """The perceived stream of an MCAP recording (run `run_id` in it) or of an `.npz` batch."""
    if is_mcap(path):
        recording = read_log(path)
        source = recording.run(run_id)
        return source, recording_steps(recording, source)
    source = run_id or "batch"
    return source, batch_steps(TransitionBatch.load(path), source)


def load_batch(path: Path, run_id: str | None = None) -> TransitionBatch:
    """A transition batch from an `.npz` file or from a run of an MCAP recording."""
    if is_mcap(path):
        recording = read_log(path)
        return recording.batch(recording.run(run_id))
    return TransitionBatch.load(path)


def replay(steps: list[ReplayStep], bus_settings: BusSettings, run_id: str, *,
           speed: float | None = None, wait_s: float = 10.0,
           on_score: Callable[[Score, ReplayStep], None] | None = None) -> ReplayReport:
    """Publish `steps` as run `run_id`'s perceived stream and gather the monitor's scores.

    `speed` None sends as fast as possible; 1.0 keeps the recorded timing, 2.0 twice as fast.
    """
    keys = Keys(run_id)
    report = ReplayReport()
    by_step = {g: row for s in steps for g, row in s.rows().items()}
    scored: set[int] = set()
    # The replay is a session of its own: a monitor that scored this run id before (the
    # recorded run itself, an earlier replay) offers those scores from its cache too.
    session = uuid.uuid4().hex

    def take(score: Score) -> None:
        step = by_step.get(score.global_step)
        if step is None or score.global_step in scored or score.session != session:
            return  # another publisher's step, an earlier session's score, or a duplicate
        scored.add(score.global_step)
        report.scores += 1
        report.alarms += int(score.alarm)
        report.paper_alarms += int(score.paper_alarm)
        report.alarm_on_attacked += int(score.alarm and step.adversarial is True)
        report.alarm_on_clean += int(score.alarm and step.adversarial is False)
        if score.alarm and (report.first_alarm_step is None
                            or score.global_step < report.first_alarm_step):
            report.first_alarm_step = score.global_step
        if on_score is not None:
            on_score(score, step)

    def drain(bus: Bus, timeout_s: float) -> None:
        try:
            delivery = bus.inbox.get(timeout=timeout_s) if timeout_s else bus.inbox.get_nowait()
        except queue.Empty:
            return
        # A bad score is not ours to judge: the replay counts only valid scores of its rows.
        with contextlib.suppress(ProtocolError):
            for score in scores_of(decode(delivery.payload)):
                take(score)

    with Bus(bus_settings) as bus:
        bus.subscribe(keys.score, "score")
        if not bus.await_subscribers(keys.perceived_stream, timeout_s=wait_s):
            msg = f"no monitor subscribes to {keys.perceived_stream} after {wait_s} s"
            raise ReplayError(msg)
        timed = [s.log_time_ns for s in steps if s.log_time_ns is not None]
        origin_ns, started = (timed[0] if timed else 0), time.monotonic()
        for step in steps:
            if speed and step.log_time_ns is not None:
                due = started + (step.log_time_ns - origin_ns) / 1e9 / speed
                while time.monotonic() < due:
                    drain(bus, min(0.05, max(0.0, due - time.monotonic())))
            update = {"run_id": run_id, "session": session}  # episode starts too
            bus.publish(keys.perceived_stream, step.message.model_copy(update=update))
            report.sent += len(step.rows())
            while not bus.inbox.empty():
                drain(bus, 0.0)
        deadline = time.monotonic() + wait_s
        while report.scores < report.sent and time.monotonic() < deadline:
            drain(bus, 0.05)
    report.attacked = sum(s.adversarial is True for s in by_step.values())
    report.clean = sum(s.adversarial is False for s in by_step.values())
    report.missing_scores = report.sent - report.scores
    return report


@dataclass
class RecordReport:
    """What a recorder wrote: messages by kind, and payloads it could not decode."""

    path: Path
    messages: int = 0
    rejected: int = 0
    by_kind: Counter[str] = field(default_factory=Counter)


def record(bus_settings: BusSettings, run_id: str, out: Path, *,
           duration_s: float | None = None, max_messages: int | None = None,
           stop: threading.Event | None = None,
           ready: threading.Event | None = None) -> RecordReport:
    """Write every message under `rlguard/<run_id>/` to an MCAP file until time, count or `stop`.

    `ready` is set once the recorder subscribes and is visible on the bus.
    """
    keys = Keys(run_id)
    log = McapLog(out)
    report = RecordReport(log.path)
    try:
        with Bus(bus_settings) as bus:
            bus.subscribe(keys.everything, "any")
            bus.announce(run_id, "recorder")
            if ready is not None:
                ready.set()
            deadline = None if duration_s is None else time.monotonic() + duration_s
            while not (stop is not None and stop.is_set()) and \
                    (deadline is None or time.monotonic() < deadline) and \
                    (max_messages is None or report.messages < max_messages):
                try:
                    delivery = bus.inbox.get(timeout=0.05)
                except queue.Empty:
                    log.flush()  # idle: what is recorded so far is on disk
                    continue
                message = log.write(delivery.key, delivery.payload, delivery.received_at)
                if message is None:
                    report.rejected += 1
                else:
                    report.messages += 1
                    report.by_kind[message.kind] += 1
                if bus.inbox.empty():
                    log.flush()
    finally:
        log.close()
    return report


def score_line(score: Score, step: ReplayStep | None = None) -> dict[str, object]:
    """A score as one JSON line: the verdict's fields (not when it was sent), and the step's
    ground truth if known (no label where it is not). Live and offline scores of one stream
    give the same lines."""
    # The lane only where there is one, so that per-step lines stay as they were.
    hidden = {"kind", "v", "timestamp"} | ({"lane"} if score.lane is None else set())
    line: dict[str, object] = score.model_dump(exclude=hidden)
    if step is not None and step.adversarial is not None:
        line["label"] = step.label
        line["adversarial"] = step.adversarial
    return line

