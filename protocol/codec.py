"""The one wire codec: pydantic model <-> msgpack map. Every decode failure is `ProtocolError`.

Transitions are validated by the model too: pydantic-core checks one in ~7 us, less than the
same checks written in Python (~9 us, measured); what costs per transition is elsewhere, and
many transitions travel as one `TransitionBlock` whose columns are numpy views of its bytes.

`encode_fields` writes the bytes `encode` writes for a model, from field values, without
building the model (~2 us instead of ~10): for a node's own hot-path output whose values its
own code guarantees valid (a monitor's verdict per transition). Receivers validate as always.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import msgpack
from pydantic import ValidationError
from pydantic_core import PydanticUndefined

from rlguard.protocol.errors import ProtocolError
from rlguard.protocol.messages import (
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    EpisodeStart,
    Message,
    Transition,
)

MAX_MESSAGE_BYTES = 1 << 20
_M = TypeVar("_M", bound=Message)


def encode(message: Message) -> bytes:
    """Serialise a message to msgpack bytes."""
    return msgpack.packb(message.model_dump(mode="python"), use_bin_type=True)


@dataclass(frozen=True)
class _Fields:
    """A model's fields in `model_dump` order: defaults, factories, the names required."""

    defaults: dict[str, Any]
    factories: tuple[tuple[str, Callable[[], Any]], ...]
    required: frozenset[str]


_FIELDS: dict[type[Message], _Fields] = {}


def _fields_of(model: type[Message]) -> _Fields:
    info = model.model_fields
    return _FIELDS.setdefault(model, _Fields(
        {name: None if f.default is PydanticUndefined else f.default for name, f in info.items()},
        tuple((name, f.default_factory) for name, f in info.items()  # type: ignore[misc]
              if f.default_factory is not None),
        frozenset(name for name, f in info.items() if f.is_required())))


def encode_fields(model: type[Message], **fields: Any) -> bytes:
    """`encode(model(**fields))` without the model: the same bytes, for values the caller
    guarantees valid (plain ints, finite floats, strings within their limits)."""
    spec = _FIELDS.get(model) or _fields_of(model)
    out = spec.defaults.copy()
    out.update(fields)  # keys keep the model's order
    if len(out) != len(spec.defaults) or not spec.required <= fields.keys():
        unknown = sorted(fields.keys() - spec.defaults.keys())
        missing = sorted(spec.required - fields.keys())
        msg = f"{model.__name__}: unknown fields {unknown}, missing fields {missing}"
        raise TypeError(msg)
    for name, factory in spec.factories:
        if name not in fields:
            out[name] = factory()
    return msgpack.packb(out, use_bin_type=True)


def digest(payload: bytes) -> str:
    """What a verdict names as the input it judged: blake2b-128 of the payload bytes as
    received (zenoh delivers every subscriber the bytes the publisher put), in hex."""
    return hashlib.blake2b(payload, digest_size=16).hexdigest()


def _msgpack_map(payload: bytes) -> dict[str, Any]:
    """The payload as a msgpack map within the size limit, or `ProtocolError` saying why."""
    if len(payload) > MAX_MESSAGE_BYTES:
        msg = f"message of {len(payload)} bytes exceeds the limit of {MAX_MESSAGE_BYTES}"
        raise ProtocolError(msg)
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
    except (msgpack.UnpackException, ValueError, TypeError) as exc:
        msg = f"not a msgpack message ({type(exc).__name__}: {exc})"
        raise ProtocolError(msg) from exc
    if not isinstance(data, dict):
        msg = f"message must be a msgpack map, got {type(data).__name__}"
        raise ProtocolError(msg)
    return data


def _unpack(payload: bytes) -> tuple[dict[str, Any], str]:
    """The msgpack map of a message of a known kind and this schema version, and its kind."""
    data = _msgpack_map(payload)
    kind = data.get("kind")
    model = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if model is None:
        msg = f"unknown message kind {kind!r}; known: {sorted(MESSAGE_TYPES)}"
        raise ProtocolError(msg)
    version = data.get("v")
    if type(version) is not int or version != SCHEMA_VERSION:
        msg = f"{kind} message has schema version {version!r}, this node speaks {SCHEMA_VERSION}"
        raise ProtocolError(msg)
    return data, kind


def session_of(payload: bytes) -> str | None:
    """The `session` a payload names, if it is a msgpack map with a well-formed one (for
    reports on input that failed to decode or validate); None otherwise."""
    try:
        session = _msgpack_map(payload).get("session")
    except ProtocolError:
        return None
    return session if isinstance(session, str) and 1 <= len(session) <= 64 else None


def decode(payload: bytes, *, state_dim: int | None = None) -> Message:
    """Parse and validate bytes into a message; `state_dim` checks the states' lengths."""
    data, kind = _unpack(payload)
    return _validate(data, kind, state_dim)


def _validate(data: dict[str, Any], kind: str, state_dim: int | None) -> Message:
    model = MESSAGE_TYPES[kind]
    try:
        message = model.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "message"
        msg = f"invalid {kind} message: {where}: {first['msg']} ({exc.error_count()} error(s))"
        raise ProtocolError(msg) from exc
    if state_dim is not None:
        width = None
        if isinstance(message, Transition):
            width = len(message.s)
        elif isinstance(message, EpisodeStart):
            width = len(message.observation)
        if width is not None and width != state_dim:
            msg = f"{message.kind} state has {width} components, expected {state_dim}"
            raise ProtocolError(msg)
    return message  # type: ignore[return-value]


def decode_as(payload: bytes, expected: type[_M], *, state_dim: int | None = None) -> _M:
    """Decode and require one message kind (e.g. only transitions on a transition key)."""
    message = decode(payload, state_dim=state_dim)
    if not isinstance(message, expected):
        want = expected.model_fields["kind"].default
        msg = f"expected a {want} message, got {message.kind}"
        raise ProtocolError(msg)
    return message
