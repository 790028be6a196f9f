"""Every message on the bus: frozen pydantic models, one `kind` literal and schema version each.

Vectors are lists of finite floats; NaN, inf, a wrong length or an unknown field is a
validation error, which the codec turns into `ProtocolError`.
"""

from __future__ import annotations

import time
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, model_validator

from protocol.keys import RUN_ID_PATTERN

SCHEMA_VERSION = 1

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vector = Annotated[list[FiniteFloat], Field(min_length=1, max_length=4096)]
RunId = Annotated[str, Field(min_length=1, max_length=128, pattern=RUN_ID_PATTERN)]
Count = Annotated[int, Field(ge=0)]
PolicyId = Annotated[str, Field(min_length=1, max_length=128)]
ControlCommand = Literal["halt", "resume", "attack_on", "attack_off", "stop"]
AttackTarget = Literal["state", "action", "reward"]


def now() -> float:
    """Wall-clock seconds since the epoch: the timestamp of every message."""
    return time.time()


class _Message(BaseModel):
    # strict: "1" is not an int and "0.5" is not a float on the wire.
    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    v: Literal[1] = SCHEMA_VERSION
    run_id: RunId
    timestamp: FiniteFloat = Field(default_factory=now)


class EpisodeStart(_Message):
    """An episode begins; `observation` is s_0 (true from the env, perceived from the proxy)."""

    kind: Literal["episode_start"] = "episode_start"
    episode: Count
    global_step: Count
    domain: Annotated[str, Field(min_length=1, max_length=64)]
    observation: Vector
    #: The acting policy's identity (a checkpoint's sha256, or a name its user gave), if declared.
    policy: PolicyId | None = None


class Transition(_Message):
    """tau = <s, a, s', r> at `step` of `episode`; `global_step` counts across episodes."""

    kind: Literal["transition"] = "transition"
    episode: Count
    step: Count
    global_step: Count
    s: Vector
    a: Count
    s_next: Vector
    r: FiniteFloat
    terminated: StrictBool
    truncated: StrictBool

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


class Control(_Message):
    """A command to a node: halt / resume the agent, switch the attack, stop the run."""

    kind: Literal["control"] = "control"
    command: ControlCommand
    episode: Count | None = None
    reason: Annotated[str, Field(max_length=512)] = ""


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


Message = (
    EpisodeStart
    | Transition
    | Action
    | GroundTruth
    | Score
    | Alarm
    | Control
    | EpisodeEnd
    | ErrorReport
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
        EpisodeEnd,
        ErrorReport,
    )
}
