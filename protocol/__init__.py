"""rlguard wire protocol: message models, the msgpack codec, key expressions, errors."""

from protocol.codec import decode, decode_as, digest, encode, encode_fields
from protocol.errors import ProtocolError, RecordFileError, RlguardError
from protocol.keys import Keys, run_id_of
from protocol.messages import (
    SCHEMA_VERSION,
    Action,
    Alarm,
    Control,
    EpisodeEnd,
    EpisodeStart,
    ErrorReport,
    GroundTruth,
    Message,
    NodeState,
    Recovery,
    Score,
    ScoreBlock,
    Spaces,
    SpaceSpec,
    Transition,
    TransitionBlock,
)

__all__ = [
    "SCHEMA_VERSION",
    "Action",
    "Alarm",
    "Control",
    "EpisodeEnd",
    "EpisodeStart",
    "ErrorReport",
    "GroundTruth",
    "Keys",
    "Message",
    "NodeState",
    "ProtocolError",
    "RecordFileError",
    "Recovery",
    "RlguardError",
    "Score",
    "ScoreBlock",
    "SpaceSpec",
    "Spaces",
    "Transition",
    "TransitionBlock",
    "decode",
    "decode_as",
    "digest",
    "encode",
    "encode_fields",
    "run_id_of",
]
