"""Every message on the bus: frozen pydantic models, one `kind` literal and schema version each.

Vectors are lists of finite floats; NaN, inf, a wrong length or an unknown field is a
validation error, which the codec turns into `ProtocolError`.

`TransitionBlock` and `ScoreBlock` carry many rows as packed little-endian arrays (msgpack bin):
the columns of `Transition` and `Score`, one entry per row. Each row belongs to a `lane` of the
run (one env of a vectorised env, one robot of a fleet), whose episodes follow one another.
"""

from __future__ import annotations

import time
from typing import Annotated, Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    StrictBool,
    StrictBytes,
    model_validator,
)
from typing_extensions import TypedDict

from rlguard.protocol.keys import RUN_ID_PATTERN

SCHEMA_VERSION = 1

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vector = Annotated[list[FiniteFloat], Field(min_length=1, max_length=4096)]
RunId = Annotated[str, Field(min_length=1, max_length=128, pattern=RUN_ID_PATTERN)]
Count = Annotated[int, Field(ge=0)]
#: An action as a transition carries it: a discrete index, or a Box action's flat components.
ActionValue = Count | Vector
PolicyId = Annotated[str, Field(min_length=1, max_length=128)]
ControlCommand = Literal["halt", "resume", "attack_on", "attack_off", "stop"]
AttackTarget = Literal["state", "action", "reward"]
#: `guarded`: a monitor of the trusted partition is alive for the run; `unguarded`: none is.
GuardState = Literal["guarded", "unguarded"]
PartitionId = Annotated[str, Field(min_length=1, max_length=64)]
#: A sender's session: a run id can be used again by a later agent (a restart), and the
#: publishers' caches offer it the earlier session's scores. Scores echo the session of the
#: transitions they judge, so a receiver keeps only its own.
SessionId = Annotated[str, Field(min_length=1, max_length=64)]
#: A monitor pool's name, or one member's id in it: one key chunk each.
MemberId = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")]
#: A detector stream's rule state (`rlguard.monitor.rules.Rule.state`): numbers, or a list of them.
RuleState = dict[str, FiniteFloat | int | list[FiniteFloat]]
#: What a verdict judged: blake2b-128 of the transition's (or block's) payload bytes as
#: received, in hex (`rlguard.protocol.codec.digest`). A receiver acts on a verdict only if it names
#: the very bytes it is about to act on: a second transition for a step cannot borrow it.
Digest = Annotated[str, Field(min_length=32, max_length=32, pattern=r"^[0-9a-f]{32}$")]


def now() -> float:
    """Wall-clock seconds since the epoch: the timestamp of every message."""
    return time.time()


class _Message(BaseModel):
    # strict: "1" is not an int and "0.5" is not a float on the wire.
    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    v: Literal[1] = SCHEMA_VERSION
    run_id: RunId
    timestamp: FiniteFloat = Field(default_factory=now)


class SpaceSpec(BaseModel):
    """A Box or Discrete space as `simulators.spaces.describe_space` writes it (bounds may be
    infinite: CartPole's velocities are unbounded)."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    type: Literal["Box", "Discrete"]
    n: Count | None = None
    start: int | None = None
    shape: Annotated[list[Count], Field(max_length=8)] | None = None
    low: Annotated[list[float], Field(max_length=4096)] | None = None
    high: Annotated[list[float], Field(max_length=4096)] | None = None


class Spaces(BaseModel):
    """An env's observation and action spaces, as a batch and a partition record them."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    observation_space: SpaceSpec
    action_space: SpaceSpec

    def described(self) -> dict[str, Any]:
        """As `rlguard.simulators.spaces.describe_spaces` gives them (the partition's record)."""
        return self.model_dump(exclude_none=True)


class EpisodeStart(_Message):
    """An episode begins; `observation` is s_0 (true from the env, perceived from the proxy).

    `domain` is the env's id (one of our domains or a gymnasium id) and `spaces` its spaces:
    a monitor whose partition was fitted on another env refuses the run and says so.
    """

    kind: Literal["episode_start"] = "episode_start"
    episode: Count
    global_step: Count
    domain: Annotated[str, Field(min_length=1, max_length=64)]
    observation: Vector
    spaces: Spaces | None = None
    #: The acting policy's identity (a checkpoint's sha256, or a name its user gave), if declared.
    policy: PolicyId | None = None
    #: The lane whose episode begins (a sub-env of a vector env sending `TransitionBlock`s);
    #: None is lane 0, the run's per-step stream.
    lane: Count | None = None
    #: The sending session (`SessionId`), as its transitions carry it: a monitor keeps each
    #: session's evidence apart, and episodes move only forward within one.
    session: SessionId | None = None


class Transition(_Message):
    """tau = <s, a, s', r> at `step` of `episode`; `global_step` counts across episodes.

    `a` is a discrete action's index or a continuous action's components.
    """

    kind: Literal["transition"] = "transition"
    episode: Count
    step: Count
    global_step: Count
    s: Vector
    a: ActionValue
    s_next: Vector
    r: FiniteFloat
    terminated: StrictBool
    truncated: StrictBool
    #: The sending session (`SessionId`); the monitor echoes it in the score.
    session: SessionId | None = None

    @model_validator(mode="after")
    def _states_match(self) -> Transition:
        if len(self.s) != len(self.s_next):
            msg = f"s has {len(self.s)} components but s_next has {len(self.s_next)}"
            raise ValueError(msg)
        return self


class Action(_Message):
    """The victim's chosen action for `step` of `episode`."""

    kind: Literal["action"] = "action"
    episode: Count
    step: Count
    action: Count


class GroundTruth(_Message):
    """What the attacker did at a step: for evaluation only, never shown to the monitor.

    `attacked`/`index`/`delta` describe the decision on this transition's s' (and, for action
    and reward targets, its action or reward); `s_attacked` says whether its s, the previous
    perceived state, was perturbed: a transition with either is adversarial.
    """

    kind: Literal["ground_truth"] = "ground_truth"
    episode: Count
    step: Count
    global_step: Count
    attacked: StrictBool
    s_attacked: StrictBool = False
    index: int
    delta: Vector
    target: AttackTarget = "state"
    strategy: Annotated[str, Field(min_length=1, max_length=64)]


class Score(_Message):
    """The monitor's verdict on one perceived transition (one per transition, none skipped)."""

    kind: Literal["score"] = "score"
    episode: Count
    step: Count
    global_step: Count
    distance: FiniteFloat
    nearest_cluster: Count
    threshold: FiniteFloat
    alarm: StrictBool
    rule: Annotated[str, Field(min_length=1, max_length=64)]
    paper_threshold: FiniteFloat
    paper_alarm: StrictBool
    partition_id: Annotated[str, Field(min_length=1, max_length=64)]
    #: The detector's statistic, compared with `threshold` (for `centroid/paper`: d - beta_j).
    statistic: FiniteFloat | None = None
    #: The detector's per-step score and its conformal p-value against clean transitions.
    score: FiniteFloat | None = None
    p_value: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] | None = None
    #: Set once per run on its first score when the verdicts deserve a caveat (e.g. the
    #: partition was fitted on other policies than the one declared).
    warning: Annotated[str, Field(min_length=1, max_length=512)] | None = None
    #: The lane of a block row this score was read from (`ScoreBlock.scores`); None for a
    #: per-step score.
    lane: Count | None = None
    #: The session of the transition judged, as it carried it.
    session: SessionId | None = None
    #: The digest of the transition judged (of its block, for a block's row).
    digest: Digest | None = None


class Alarm(_Message):
    """The rule fired: the transition is deemed adversarial and the agent should halt."""

    kind: Literal["alarm"] = "alarm"
    episode: Count
    step: Count
    global_step: Count
    distance: FiniteFloat
    threshold: FiniteFloat
    #: The detector's statistic: the value that crossed `threshold`.
    statistic: FiniteFloat | None = None
    rule: Annotated[str, Field(min_length=1, max_length=64)]
    partition_id: Annotated[str, Field(min_length=1, max_length=64)]
    #: The lane of the block row that fired; None for a per-step transition.
    lane: Count | None = None
    #: The session of the transition that fired, as it carried it.
    session: SessionId | None = None
    #: The digest of the transition (or block) that fired.
    digest: Digest | None = None


class Recovery(_Message):
    """What the agent acted on instead of an observation the monitor flagged (a reconstructed
    state, `monitor.recovery`), or that it halted because the reconstruction was not safe."""

    kind: Literal["recovery"] = "recovery"
    episode: Count
    step: Count
    global_step: Count
    observed: Vector
    estimate: Vector
    #: How the estimate was reached: a candidate of the budget, or the prediction projected
    #: onto the budget's box.
    source: Literal["candidate", "projected"]
    #: The forward model's members' disagreement (std in units of the budget's radius).
    spread: Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
    #: Steps since the estimate was last anchored (observed, or a candidate).
    open_loop: Count
    #: True: the spread was past the safe bound, and the agent halted instead.
    halted: StrictBool = False
    lane: Count | None = None
    session: SessionId | None = None

    @model_validator(mode="after")
    def _states_match(self) -> Recovery:
        if len(self.observed) != len(self.estimate):
            msg = (f"observed has {len(self.observed)} components but estimate has "
                   f"{len(self.estimate)}")
            raise ValueError(msg)
        return self


class Control(_Message):
    """A command to a node: halt / resume the agent, switch the attack, stop the run."""

    kind: Literal["control"] = "control"
    command: ControlCommand
    episode: Count | None = None
    reason: Annotated[str, Field(max_length=512)] = ""


class NodeState(_Message):
    """A node's fail-safe state: guarded or not, acting or suspended, verdicts it rejected."""

    kind: Literal["node_state"] = "node_state"
    node: Annotated[str, Field(min_length=1, max_length=64)]
    state: GuardState
    acting: StrictBool
    #: The partition whose verdicts the node trusts (None: not pinned yet).
    partition_id: PartitionId | None = None
    #: Scores and alarms rejected so far because they came from another partition.
    rejected_verdicts: Count = 0
    reason: Annotated[str, Field(max_length=512)] = ""
    #: `<pool>/<member>` of the monitor that owns the run now, if a pool serves it.
    owner: Annotated[str, Field(min_length=1, max_length=256)] | None = None


class EpisodeEnd(_Message):
    """An episode is over: by termination, truncation (K steps) or a halt."""

    kind: Literal["episode_end"] = "episode_end"
    episode: Count
    steps: Count
    global_step: Count
    episode_return: FiniteFloat
    outcome: Literal["terminated", "truncated", "halted"]


class ErrorReport(_Message):
    """A node rejected an input: what, where, and how many it has rejected so far."""

    kind: Literal["error"] = "error"
    node: Annotated[str, Field(min_length=1, max_length=64)]
    key: Annotated[str, Field(max_length=512)]
    error: Annotated[str, Field(max_length=2048)]
    error_count: Count
    #: The session of the rejected input, when its bytes could be read that far: a sender
    #: takes as its own only the reports of its own session (`Transition.session`).
    session: SessionId | None = None
    #: The digest of the rejected input's bytes (`rlguard.protocol.codec.digest`): a sender, or a
    #: recording, can tell which of its messages was refused.
    digest: Digest | None = None


#: Rows one block may carry; a block must also fit the codec's 1 MB (64 rows of width 64: 70 kB).
MAX_BLOCK_ROWS = 4096
_INT = np.dtype("<i8")
_FLOAT = np.dtype("<f8")
_FLAG = np.dtype("u1")
Packed = StrictBytes


def _column(data: bytes, dtype: np.dtype[Any], rows: int, name: str, width: int = 1
            ) -> NDArray[Any]:
    """A read-only view of a packed column, its size checked."""
    want = rows * width * dtype.itemsize
    if len(data) != want:
        msg = f"{name} has {len(data)} bytes, {rows} rows of {width} {dtype.name} need {want}"
        raise ValueError(msg)
    arr = np.frombuffer(data, dtype=dtype)
    return arr if width == 1 else arr.reshape(rows, width)


def _checked(columns: dict[str, NDArray[Any]]) -> None:
    for name, arr in columns.items():
        if arr.dtype == _FLOAT and not np.isfinite(arr).all():
            msg = f"{name} contains NaN or inf"
            raise ValueError(msg)
        if arr.dtype == _INT and arr.size and int(arr.min()) < 0:
            msg = f"{name} contains a negative count"
            raise ValueError(msg)
        if arr.dtype == _FLAG and arr.size and int(arr.max()) > 1:
            msg = f"{name} is a flag column but holds a value other than 0 and 1"
            raise ValueError(msg)


class _Views:
    """Column views kept beside a block, with the bytes they view. Not part of the block's
    value: equal to anything, so blocks compare by their fields alone."""

    __slots__ = ("source", "views")

    def __init__(self, source: tuple[bytes, ...], views: dict[str, NDArray[Any]]) -> None:
        self.source, self.views = source, views

    def views_of(self, source: tuple[bytes, ...]) -> bool:
        return all(a is b for a, b in zip(self.source, source, strict=True))

    def __eq__(self, other: object) -> bool:
        return True

    __hash__ = None  # type: ignore[assignment]


class TransitionBlock(_Message):
    """`rows` transitions as packed columns (int64 counts, float64 values, uint8 flags).

    Actions are a float64 (rows, action_dim) column: a discrete action is one component, its
    index (exact as a float), a Box action its components, so that a row is the feature row
    the same transition sent alone gives (`TransitionLayout.row`).
    """

    kind: Literal["transition_block"] = "transition_block"
    rows: Annotated[int, Field(ge=1, le=MAX_BLOCK_ROWS)]
    state_dim: Annotated[int, Field(ge=1, le=4096)]
    action_dim: Annotated[int, Field(ge=1, le=4096)]
    lane: Packed
    episode: Packed
    step: Packed
    global_step: Packed
    s: Packed
    a: Packed
    s_next: Packed
    r: Packed
    terminated: Packed
    truncated: Packed
    #: The sending session (`SessionId`), for every row; echoed in the `ScoreBlock`.
    session: SessionId | None = None

    #: The views the validator checked: a receiver asks for them right after.
    _views: _Views | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _columns_fit(self) -> TransitionBlock:
        views = self._unpacked()
        _checked(views)
        self._views = _Views(self._packed(), views)
        return self

    def columns(self) -> dict[str, NDArray[Any]]:
        """Read-only numpy views of every column: (rows,), (rows, state_dim) for states and
        (rows, action_dim) for actions."""
        cached = self._views
        if cached is not None and cached.views_of(self._packed()):
            return cached.views
        return self._unpacked()  # e.g. a `model_copy(update=...)` with other bytes

    def _packed(self) -> tuple[bytes, ...]:
        return (self.lane, self.episode, self.step, self.global_step, self.s, self.a,
                self.s_next, self.r, self.terminated, self.truncated)

    def _unpacked(self) -> dict[str, NDArray[Any]]:
        n, w = self.rows, self.state_dim
        out = {name: _column(getattr(self, name), _INT, n, name)
               for name in ("lane", "episode", "step", "global_step")}
        for name in ("s", "s_next"):
            out[name] = _column(getattr(self, name), _FLOAT, n, name, w)
        out["a"] = _column(self.a, _FLOAT, n, "a", self.action_dim).reshape(n, self.action_dim)
        out["r"] = _column(self.r, _FLOAT, n, "r")
        for name in ("terminated", "truncated"):
            out[name] = _column(getattr(self, name), _FLAG, n, name)
        return out

    @classmethod
    def pack(cls, run_id: str, *, lane: Any, episode: Any, step: Any, global_step: Any,
             s: Any, a: Any, s_next: Any, r: Any, terminated: Any, truncated: Any,
             session: str | None = None) -> TransitionBlock:
        """A block from array-likes of one row each: states (rows, state_dim), actions (rows,)
        (one component each: discrete indices) or (rows, action_dim)."""
        s_arr = np.ascontiguousarray(s, dtype=_FLOAT)
        if s_arr.ndim != 2:
            msg = f"states of a block are (rows, state_dim), got shape {s_arr.shape}"
            raise ValueError(msg)
        given = np.ascontiguousarray(a, dtype=_FLOAT)
        a_arr = given.reshape(-1, 1) if given.ndim == 1 else given
        if a_arr.ndim != 2 or a_arr.shape[0] != s_arr.shape[0]:
            msg = (f"actions of a block are (rows,) or (rows, action_dim), got shape "
                   f"{given.shape} for {s_arr.shape[0]} rows")
            raise ValueError(msg)
        ints = {name: np.ascontiguousarray(v, dtype=_INT).tobytes() for name, v in
                (("lane", lane), ("episode", episode), ("step", step),
                 ("global_step", global_step))}
        flags = {name: np.ascontiguousarray(v, dtype=bool).astype(_FLAG).tobytes()
                 for name, v in (("terminated", terminated), ("truncated", truncated))}
        return cls(run_id=run_id, rows=s_arr.shape[0], state_dim=s_arr.shape[1],
                   action_dim=a_arr.shape[1], s=s_arr.tobytes(), a=a_arr.tobytes(),
                   s_next=np.ascontiguousarray(s_next, dtype=_FLOAT).tobytes(),
                   r=np.ascontiguousarray(r, dtype=_FLOAT).tobytes(), session=session,
                   **ints, **flags)


class ScoreBlock(_Message):
    """The monitor's verdicts on one `TransitionBlock`, row for row, as packed columns."""

    kind: Literal["score_block"] = "score_block"
    rows: Annotated[int, Field(ge=1, le=MAX_BLOCK_ROWS)]
    rule: Annotated[str, Field(min_length=1, max_length=64)]
    partition_id: Annotated[str, Field(min_length=1, max_length=64)]
    threshold: FiniteFloat
    lane: Packed
    episode: Packed
    step: Packed
    global_step: Packed
    nearest_cluster: Packed
    distance: Packed
    paper_threshold: Packed
    statistic: Packed
    score: Packed
    p_value: Packed
    alarm: Packed
    paper_alarm: Packed
    #: As `Score.warning`: set on the run's first block after a policy mismatch (its first row).
    warning: Annotated[str, Field(min_length=1, max_length=512)] | None = None
    #: The session of the block judged, as it carried it.
    session: SessionId | None = None
    #: The digest of the block judged (every row's `Score.digest`).
    digest: Digest | None = None

    @model_validator(mode="after")
    def _columns_fit(self) -> ScoreBlock:
        cols = self.columns()
        _checked(cols)
        p = cols["p_value"]
        if p.size and (p.min() < 0.0 or p.max() > 1.0):
            raise ValueError("p_value outside [0, 1]")
        return self

    def columns(self) -> dict[str, NDArray[Any]]:
        n = self.rows
        out = {name: _column(getattr(self, name), _INT, n, name)
               for name in ("lane", "episode", "step", "global_step", "nearest_cluster")}
        for name in ("distance", "paper_threshold", "statistic", "score", "p_value"):
            out[name] = _column(getattr(self, name), _FLOAT, n, name)
        for name in ("alarm", "paper_alarm"):
            out[name] = _column(getattr(self, name), _FLAG, n, name)
        return out

    def scores(self) -> list[Score]:
        """The block's rows as the `Score`s a per-step monitor would publish, each with its
        lane (every value as the block carries it, bit for bit)."""
        cols = {name: arr.tolist() for name, arr in self.columns().items()}
        common = {"run_id": self.run_id, "timestamp": self.timestamp, "rule": self.rule,
                  "partition_id": self.partition_id, "threshold": self.threshold}
        return [Score(**common, lane=cols["lane"][i], episode=cols["episode"][i],
                      step=cols["step"][i], global_step=cols["global_step"][i],
                      distance=cols["distance"][i], nearest_cluster=cols["nearest_cluster"][i],
                      alarm=bool(cols["alarm"][i]), paper_threshold=cols["paper_threshold"][i],
                      paper_alarm=bool(cols["paper_alarm"][i]), statistic=cols["statistic"][i],
                      score=cols["score"][i], p_value=cols["p_value"][i],
                      warning=self.warning if i == 0 else None, session=self.session,
                      digest=self.digest)
                for i in range(self.rows)]


class LaneState(TypedDict):
    """One lane's detector stream (`rlguard.monitor.detector.DetectorStream.snapshot`); a plain map
    on the wire, like every other field."""

    __pydantic_config__ = ConfigDict(extra="forbid", strict=True)  # type: ignore[misc]
    lane: Count
    #: The sending session of the stream: a monitor keeps each (lane, session) apart.
    session: SessionId | None
    episode: Count | None
    state: RuleState
    #: The last global step the stream scored (-1: none yet); it only grows.
    last_global_step: Annotated[int, Field(ge=-1)]


class RunState(_Message):
    """A pool member's evidence for one run: each lane's rule state after `global_step`.

    The run's owner publishes it every few scored transitions, and a successor resumes from
    the newest it holds (`handover_to` set: the owner hands the run to a member that joined,
    with its state after the last step it scored, and scores the run no more).
    """

    kind: Literal["run_state"] = "run_state"
    pool: MemberId
    member: MemberId
    partition_id: PartitionId
    rule: Annotated[str, Field(min_length=1, max_length=64)]
    #: The last transition the state includes (None: the member never scored the run).
    global_step: Count | None
    session: SessionId | None = None
    #: Every (lane, session) stream of the run (at most `max_lanes` of the settings).
    lanes: Annotated[list[LaneState], Field(max_length=65_536)] = Field(default_factory=list)
    handover_to: MemberId | None = None
    #: Why the run's last episode start was refused (another env): a successor refuses too.
    refused: Annotated[str, Field(max_length=1024)] | None = None
    #: The policy warning still to be sent with the run's next score, and whether it was.
    warning: Annotated[str, Field(max_length=1024)] | None = None
    warned: bool = False


Message = (
    EpisodeStart
    | Transition
    | Action
    | GroundTruth
    | Score
    | Alarm
    | Control
    | Recovery
    | EpisodeEnd
    | ErrorReport
    | NodeState
    | TransitionBlock
    | ScoreBlock
    | RunState
)

MESSAGE_TYPES: dict[str, type[_Message]] = {
    model.model_fields["kind"].default: model
    for model in (
        EpisodeStart,
        Transition,
        Action,
        GroundTruth,
        Score,
        Alarm,
        Control,
        Recovery,
        EpisodeEnd,
        ErrorReport,
        NodeState,
        TransitionBlock,
        ScoreBlock,
        RunState,
    )
}
