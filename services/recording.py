"""Recorded streams: replay a transition batch onto the bus, and record a live run into one.

Both use the one recorded format, `protocol.batch.TransitionBatch`: a replayed stream joins the
bus exactly like a live agent, by publishing perceived transitions on its run's key.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from monitor.metrics import adversarial_mask
from protocol import GroundTruth, Keys, ProtocolError, RlguardError, Score, Transition
from protocol.batch import TransitionBatch
from protocol.codec import decode, decode_as
from services.bus import Bus
from services.settings import BusSettings
from simulators.spaces import SPACES_KEY, is_discrete


class ReplayError(RlguardError):
    """A replay or recording that could not be carried out."""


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
    missing_scores: int = 0
    first_alarm_step: int | None = None

    def as_dict(self) -> dict[str, object]:
        clean = self.sent - self.attacked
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


def batch_transitions(batch: TransitionBatch, run_id: str) -> list[Transition]:
    """The batch's rows as perceived-transition messages, global steps in row order."""
    actions = batch_actions(batch)
    return [
        Transition(
            run_id=run_id,
            episode=int(batch.episode[i]),
            step=int(batch.step[i]),
            global_step=i,
            s=batch.s[i].tolist(),
            a=actions[i],
            s_next=batch.s_next[i].tolist(),
            r=float(batch.r[i]),
            terminated=bool(batch.terminated[i]),
            truncated=bool(batch.truncated[i]),
        )
        for i in range(len(batch))
    ]


def replay(batch: TransitionBatch, bus_settings: BusSettings, run_id: str, *,
           rate_hz: float | None = None, wait_s: float = 10.0,
           progress: bool = True) -> ReplayReport:
    """Publish `batch` as run `run_id`'s perceived stream and gather the monitor's scores."""
    keys = Keys(run_id)
    report = ReplayReport()
    adversarial = adversarial_mask(batch.label, batch.episode)
    scored: set[int] = set()
    with Bus(bus_settings) as bus:
        bus.subscribe(keys.score, "score")
        if not bus.await_subscribers(keys.perceived_stream, timeout_s=wait_s):
            msg = f"no monitor subscribes to {keys.perceived_stream} after {wait_s} s"
            raise ReplayError(msg)
        period = 1.0 / rate_hz if rate_hz else 0.0
        for message in tqdm(batch_transitions(batch, run_id), desc="replay", unit="tr",
                            disable=not progress):
            bus.publish(keys.perceived_stream, message)
            report.sent += 1
            if period:
                time.sleep(period)
        deadline = time.monotonic() + wait_s
        while report.scores < report.sent and time.monotonic() < deadline:
            try:
                score = decode_as(bus.inbox.get(timeout=0.05).payload, Score)
            except queue.Empty:
                continue
            except ProtocolError:
                continue  # not ours to judge: the replay counts only valid scores of its rows
            if not 0 <= score.global_step < len(batch) or score.global_step in scored:
                continue  # another publisher's step, or a duplicate
            scored.add(score.global_step)
            report.scores += 1
            attacked = bool(adversarial[score.global_step])
            report.alarms += int(score.alarm)
            report.paper_alarms += int(score.paper_alarm)
            report.alarm_on_attacked += int(score.alarm and attacked)
            report.alarm_on_clean += int(score.alarm and not attacked)
            if score.alarm and (report.first_alarm_step is None
                                or score.global_step < report.first_alarm_step):
                report.first_alarm_step = score.global_step
    report.attacked = int(np.count_nonzero(adversarial))
    report.missing_scores = report.sent - report.scores
    return report


def record(bus_settings: BusSettings, run_id: str, domain: str, *, duration_s: float,
           max_transitions: int = 1_000_000,
           ready: threading.Event | None = None) -> TransitionBatch:
    """Record run `run_id`'s perceived transitions (labelled by its ground truth, if any).

    `ready` is set once the recorder subscribes and is visible on the bus.
    """
    keys = Keys(run_id)
    transitions: dict[int, Transition] = {}
    labels: dict[int, int] = {}
    with Bus(bus_settings) as bus:
        bus.subscribe(keys.perceived_stream, "transition")
        bus.subscribe(keys.ground_truth, "truth")
        bus.announce(run_id, "recorder")
        if ready is not None:
            ready.set()
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline and len(transitions) < max_transitions:
            try:
                delivery = bus.inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                message = decode(delivery.payload)
            except ProtocolError:
                continue  # the monitor reports bad input; a recorder keeps what is valid
            if isinstance(message, Transition):
                transitions[message.global_step] = message
            elif isinstance(message, GroundTruth):
                labels[message.global_step] = message.index if message.attacked else 0
    if not transitions:
        msg = f"no transitions recorded on {keys.perceived_stream} in {duration_s} s"
        raise ReplayError(msg)
    rows = [transitions[g] for g in sorted(transitions)]
    return TransitionBatch(
        domain=domain,
        s=np.array([t.s for t in rows], dtype=np.float64),
        a=np.array([np.atleast_1d(t.a) for t in rows], dtype=np.float64),
        s_next=np.array([t.s_next for t in rows], dtype=np.float64),
        r=np.array([t.r for t in rows], dtype=np.float64),
        episode=np.array([t.episode for t in rows], dtype=np.int64),
        step=np.array([t.step for t in rows], dtype=np.int64),
        terminated=np.array([t.terminated for t in rows], dtype=bool),
        truncated=np.array([t.truncated for t in rows], dtype=bool),
        label=np.array([labels.get(t.global_step, 0) for t in rows], dtype=np.int64),
    )
