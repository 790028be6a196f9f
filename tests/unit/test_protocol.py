"""Codec, message models and key expressions."""

from __future__ import annotations

import contextlib
import math
import time

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rlguard.protocol import (
    Action,
    Alarm,
    Control,
    EpisodeEnd,
    EpisodeStart,
    ErrorReport,
    GroundTruth,
    Keys,
    NodeState,
    ProtocolError,
    Recovery,
    RunState,
    Score,
    ScoreBlock,
    Transition,
    TransitionBlock,
    decode,
    decode_as,
    encode,
    encode_fields,
    run_id_of,
)
from rlguard.protocol.messages import MESSAGE_TYPES, LaneState

run_ids = st.from_regex(r"[A-Za-z0-9_.\-]{1,20}", fullmatch=True)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
counts = st.integers(min_value=0, max_value=2**31)
names = st.text(st.characters(codec="utf-8"), min_size=1, max_size=20)


@st.composite
def vectors_pair(draw: st.DrawFn) -> tuple[list[float], list[float]]:
    n = draw(st.integers(min_value=1, max_value=8))
    vec = st.lists(finite, min_size=n, max_size=n)
    return draw(vec), draw(vec)


def _ints(draw: st.DrawFn, n: int) -> bytes:
    return np.array(draw(st.lists(counts, min_size=n, max_size=n)), dtype="<i8").tobytes()


def _floats(draw: st.DrawFn, n: int) -> bytes:
    return np.array(draw(st.lists(finite, min_size=n, max_size=n)), dtype="<f8").tobytes()


def _flags(draw: st.DrawFn, n: int) -> bytes:
    return np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)), dtype="u1").tobytes()


@st.composite
def transition_blocks(draw: st.DrawFn) -> TransitionBlock:
    n, w, m = draw(st.integers(1, 6)), draw(st.integers(1, 4)), draw(st.integers(1, 3))
    return TransitionBlock(
        run_id=draw(run_ids), rows=n, state_dim=w, action_dim=m, lane=_ints(draw, n),
        episode=_ints(draw, n), step=_ints(draw, n), global_step=_ints(draw, n),
        s=_floats(draw, n * w), a=_floats(draw, n * m), s_next=_floats(draw, n * w),
        r=_floats(draw, n),
        terminated=_flags(draw, n), truncated=_flags(draw, n))


@st.composite
def score_blocks(draw: st.DrawFn) -> ScoreBlock:
    n = draw(st.integers(1, 6))
    p = np.array(draw(st.lists(st.floats(0.0, 1.0), min_size=n, max_size=n)), dtype="<f8")
    return ScoreBlock(
        run_id=draw(run_ids), rows=n, rule=draw(names), partition_id=draw(names),
        threshold=draw(finite), lane=_ints(draw, n), episode=_ints(draw, n),
        step=_ints(draw, n), global_step=_ints(draw, n), nearest_cluster=_ints(draw, n),
        distance=_floats(draw, n), paper_threshold=_floats(draw, n),
        statistic=_floats(draw, n), score=_floats(draw, n), p_value=p.tobytes(),
        alarm=_flags(draw, n), paper_alarm=_flags(draw, n))


@st.composite
def transitions(draw: st.DrawFn) -> Transition:
    s, s_next = draw(vectors_pair())
    return Transition(
        run_id=draw(run_ids),
        episode=draw(counts),
        step=draw(counts),
        global_step=draw(counts),
        s=s,
        a=draw(counts),
        s_next=s_next,
        r=draw(finite),
        terminated=draw(st.booleans()),
        truncated=draw(st.booleans()),
        timestamp=draw(finite),
    )


@st.composite
def recoveries(draw: st.DrawFn) -> Recovery:
    observed, estimate = draw(vectors_pair())
    return Recovery(run_id=draw(run_ids), episode=draw(counts), step=draw(counts),
                    global_step=draw(counts), observed=observed, estimate=estimate,
                    source=draw(st.sampled_from(["candidate", "projected"])),
                    spread=draw(st.floats(0.0, 1e6)), open_loop=draw(counts),
                    halted=draw(st.booleans()), lane=draw(st.none() | counts))


STRATEGIES: dict[str, st.SearchStrategy[object]] = {
    "transition": transitions(),
    "episode_start": st.builds(
            EpisodeStart,
            run_id=run_ids,
            episode=counts,
            global_step=counts,
            domain=names,
            observation=st.lists(finite, min_size=1, max_size=8),
            lane=st.none() | counts,
        ),
    "action": st.builds(Action, run_id=run_ids, episode=counts, step=counts, action=counts),
    "ground_truth": st.builds(
            GroundTruth,
            run_id=run_ids,
            episode=counts,
            step=counts,
            global_step=counts,
            attacked=st.booleans(),
            s_attacked=st.booleans(),
            index=st.integers(-1, 6),
            delta=st.lists(finite, min_size=1, max_size=8),
            target=st.sampled_from(["state", "action", "reward"]),
            strategy=names,
        ),
    "score": st.builds(
            Score,
            run_id=run_ids,
            episode=counts,
            step=counts,
            global_step=counts,
            distance=finite,
            nearest_cluster=counts,
            threshold=finite,
            alarm=st.booleans(),
            rule=names,
            paper_threshold=finite,
            paper_alarm=st.booleans(),
            partition_id=names,
            statistic=st.none() | finite,
            lane=st.none() | counts,
        ),
    "alarm": st.builds(
            Alarm,
            run_id=run_ids,
            episode=counts,
            step=counts,
            global_step=counts,
            distance=finite,
            threshold=finite,
            statistic=st.none() | finite,
            rule=names,
            partition_id=names,
            lane=st.none() | counts,
        ),
    "control": st.builds(
            Control,
            run_id=run_ids,
            command=st.sampled_from(["halt", "resume", "attack_on", "attack_off", "stop"]),
            episode=st.none() | counts,
            reason=st.text(max_size=40),
        ),
    "episode_end": st.builds(
            EpisodeEnd,
            run_id=run_ids,
            episode=counts,
            steps=counts,
            global_step=counts,
            episode_return=finite,
            outcome=st.sampled_from(["terminated", "truncated", "halted"]),
        ),
    "error": st.builds(
            ErrorReport,
            run_id=run_ids,
            node=names,
            key=st.text(max_size=40),
            error=st.text(max_size=80),
            error_count=counts,
        ),
    "node_state": st.builds(
            NodeState,
            run_id=run_ids,
            node=names,
            state=st.sampled_from(["guarded", "unguarded"]),
            acting=st.booleans(),
            partition_id=st.none() | names,
            rejected_verdicts=counts,
            reason=st.text(max_size=40),
            owner=st.none() | names,
        ),
    "run_state": st.builds(
            RunState,
            run_id=run_ids,
            pool=run_ids,
            member=run_ids,
            partition_id=names,
            rule=names,
            global_step=st.none() | counts,
            session=st.none() | names,
            lanes=st.lists(st.builds(
                LaneState, lane=counts, session=st.none() | run_ids,
                episode=st.none() | counts,
                state=st.dictionaries(names, finite | counts | st.lists(finite, max_size=8),
                                      max_size=4),
                last_global_step=st.integers(min_value=-1, max_value=2**31)), max_size=3),
            handover_to=st.none() | run_ids,
            refused=st.none() | names,
            warning=st.none() | names,
            warned=st.booleans(),
        ),
    "transition_block": transition_blocks(),
    "score_block": score_blocks(),
    "recovery": recoveries(),
}
messages = st.one_of(*STRATEGIES.values())


def _transition(**overrides: object) -> dict[str, object]:
    fields: dict[str, object] = {
        "kind": "transition",
        "v": 1,
        "run_id": "run1",
        "timestamp": 1.0,
        "episode": 0,
        "step": 3,
        "global_step": 3,
        "s": [0.1, 0.2],
        "a": 1,
        "s_next": [0.2, 0.3],
        "r": 1.0,
        "terminated": False,
        "truncated": False,
    }
    fields.update(overrides)
    return fields


def _packed(fields: dict[str, object]) -> bytes:
    return msgpack.packb(fields, use_bin_type=True)


@settings(max_examples=300, deadline=None)
@given(messages)
def test_round_trip_every_kind(message: object) -> None:
    """decode(encode(m)) == m for every message kind."""
    assert decode(encode(message)) == message  # type: ignore[arg-type]


@settings(max_examples=300, deadline=None)
@given(messages)
def test_encode_fields_writes_the_models_bytes(message: object) -> None:
    """encode_fields(type(m), **fields of m) == encode(m), byte for byte, for every kind; with
    the defaults left out too (the factory's timestamp aside)."""
    model = type(message)
    fields = {name: getattr(message, name) for name in model.model_fields}
    assert encode_fields(model, **fields) == encode(message)  # type: ignore[arg-type]
    given_only = {k: v for k, v in fields.items()
                  if k == "timestamp" or v != model.model_fields[k].default}
    assert encode_fields(model, **given_only) == encode(message)  # type: ignore[arg-type]


def test_encode_fields_rejects_unknown_and_missing_fields() -> None:
    fields = {"run_id": "r", "episode": 0, "step": 0, "action": 1}
    sent = decode(encode_fields(Action, **fields))
    assert sent == Action(**fields, timestamp=sent.timestamp)
    assert abs(sent.timestamp - time.time()) < 60  # the factory's own timestamp
    with pytest.raises(TypeError, match=r"unknown fields \['actoin'\]"):
        encode_fields(Action, run_id="r", episode=0, step=0, action=1, actoin=2)
    with pytest.raises(TypeError, match=r"missing fields \['action'\]"):
        encode_fields(Action, run_id="r", episode=0, step=0)


@pytest.mark.parametrize("kind", sorted(MESSAGE_TYPES))
@settings(max_examples=5, deadline=None)
@given(data=st.data())
def test_strategy_draws_every_kind(kind: str, data: st.DataObject) -> None:
    """The round-trip property draws every registered kind (a new kind needs a strategy)."""
    assert set(STRATEGIES) == set(MESSAGE_TYPES)
    assert isinstance(data.draw(STRATEGIES[kind]), MESSAGE_TYPES[kind])


FIELD_NAMES = sorted({f for m in MESSAGE_TYPES.values() for f in m.model_fields} - {"kind", "v"})
wire_values = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**40), 2**40), st.floats(), st.text(max_size=8),
    st.lists(st.floats(), max_size=5), st.lists(st.text(max_size=3), max_size=3),
    st.dictionaries(st.text(max_size=3), st.integers(-(2**40), 2**40), max_size=2),
)


@settings(max_examples=400, deadline=None)
@given(
    kind=st.sampled_from(sorted(MESSAGE_TYPES)),
    fields=st.dictionaries(
        st.sampled_from([*FIELD_NAMES, "junk"]),
        wire_values,
        max_size=14,
    ),
)
def test_well_formed_maps_with_random_fields_raise_protocol_error_only(
    kind: str, fields: dict[str, object]
) -> None:
    """Past msgpack, any field values either validate or raise ProtocolError, nothing else."""
    payload = msgpack.packb({"kind": kind, "v": 1, **fields}, use_bin_type=True)
    try:
        message = decode(payload)
    except ProtocolError:
        return
    assert message.kind == kind


def test_wrong_field_types_are_rejected_not_coerced() -> None:
    """Strings for numbers and booleans for counts are errors, not quietly converted."""
    for bad in ({"a": "1"}, {"s": ["0.1", "0.2"]}, {"r": "1e3"}, {"episode": True}):
        with pytest.raises(ProtocolError):
            decode(_packed(_transition(**bad)))
    with pytest.raises(ProtocolError, match="schema version True"):
        decode(_packed(_transition(v=True)))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_garbage_bytes_raise_protocol_error_only(payload: bytes) -> None:
    """Random bytes either decode to a valid message or raise ProtocolError, nothing else."""
    with contextlib.suppress(ProtocolError):
        decode(payload)


@pytest.mark.parametrize(
    ("payload", "needle"),
    [
        (b"\xc1", "not a msgpack message"),
        (b"", "not a msgpack message"),
        (msgpack.packb([1, 2, 3]), "must be a msgpack map"),
        (_packed(_transition(kind="teleport")), "unknown message kind 'teleport'"),
        (_packed({k: v for k, v in _transition().items() if k != "kind"}), "unknown message kind"),
        (_packed(_transition(v=2)), "schema version 2"),
        (_packed(_transition(s=[0.1, float("nan")])), "s.1"),
        (_packed(_transition(r=math.inf)), "r:"),
        (_packed(_transition(s_next=[0.1])), "s has 2 components but s_next has 1"),
        (_packed(_transition(s=[])), "s:"),
        (_packed(_transition(extra_field=1)), "extra_field"),
        (_packed(_transition(a=-1)), "a.constrained-int"),
        (_packed(_transition(terminated="yes")), "terminated"),
        (_packed(_transition(run_id="a/b")), "run_id"),
    ],
)
def test_malformed_messages_are_named(payload: bytes, needle: str) -> None:
    """Each malformed input raises ProtocolError whose message says what is wrong."""
    with pytest.raises(ProtocolError, match=None) as info:
        decode(payload)
    assert needle in str(info.value)


def test_wrong_state_dim_is_rejected() -> None:
    """A transition of the wrong width for the stream is an error."""
    payload = _packed(_transition())
    assert decode(payload, state_dim=2).kind == "transition"
    with pytest.raises(ProtocolError, match="expected 4"):
        decode(payload, state_dim=4)


def test_decode_as_rejects_other_kinds() -> None:
    """A score arriving on a transition key is an error."""
    control = Control(run_id="r", command="halt")
    with pytest.raises(ProtocolError, match="expected a transition message, got control"):
        decode_as(encode(control), Transition)


def test_oversized_payload_rejected() -> None:
    """Payloads above the limit are refused before unpacking."""
    with pytest.raises(ProtocolError, match="exceeds the limit"):
        decode(b"\x00" * (2 << 20))


def test_messages_are_frozen() -> None:
    """Messages cannot be mutated after construction."""
    action = Action(run_id="r", episode=0, step=0, action=1)
    with pytest.raises(ValueError, match="frozen"):
        action.action = 0  # type: ignore[misc]


def test_keys_carry_run_id_and_wildcard() -> None:
    """Keys put the run id second, and the wildcard form matches any run."""
    keys = Keys("run-7")
    assert keys.perceived_stream == "rlguard/run-7/perceived/stream"
    assert keys.control("victim") == "rlguard/run-7/control/victim"
    assert Keys.any_run().alarm == "rlguard/*/monitor/alarm"
    assert run_id_of(keys.score) == "run-7"
    with pytest.raises(ProtocolError, match="invalid run id"):
        Keys("a/b")
    with pytest.raises(ProtocolError, match="not an rlguard key"):
        run_id_of("other/x/y")


def _block(**overrides: object) -> dict[str, object]:
    rows, w = 3, 2
    fields = TransitionBlock.pack(
        "run1", lane=[0, 1, 2], episode=[0, 0, 1], step=[4, 4, 0], global_step=[4, 4, 9],
        s=np.arange(rows * w, dtype=float).reshape(rows, w), a=[1, 0, 1],
        s_next=np.ones((rows, w)), r=[1.0, -1.0, 0.5], terminated=[False, True, False],
        truncated=[False, False, True]).model_dump(mode="python")
    fields.update(overrides)
    return fields


def test_block_columns_are_views_of_the_packed_rows() -> None:
    block = decode(_packed(_block()))
    assert isinstance(block, TransitionBlock)
    cols = block.columns()
    np.testing.assert_array_equal(cols["s"], [[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]])
    np.testing.assert_array_equal(cols["lane"], [0, 1, 2])
    np.testing.assert_array_equal(cols["episode"], [0, 0, 1])
    np.testing.assert_array_equal(cols["terminated"], [0, 1, 0])
    np.testing.assert_array_equal(cols["r"], [1.0, -1.0, 0.5])
    assert not cols["s"].flags.writeable  # a view of the message's bytes, not a copy


NAN = np.array([np.nan]).tobytes()


@pytest.mark.parametrize(("overrides", "where"), [
    ({"s": np.array([0.0, 1.0, 2.0, 3.0, 4.0, np.nan]).tobytes()}, "NaN"),
    ({"r": np.array([1.0, np.inf, 0.0]).tobytes()}, "NaN or inf"),
    ({"s_next": b"\x00" * 40}, "s_next has 40 bytes"),
    ({"episode": np.array([0, -1, 0], dtype="<i8").tobytes()}, "negative"),
    ({"terminated": bytes([0, 2, 0])}, "flag"),
    ({"rows": 0}, "rows"),
    ({"rows": 4097}, "rows"),
    ({"a": [1, 0, 1]}, "a"),
    ({"a": np.array([1, 0, 1], dtype="<i8").tobytes(), "action_dim": 2},
     "a has 24 bytes, 3 rows of 2 float64 need 48"),
    ({"a": np.array([1.0, np.nan, 0.0]).tobytes()}, "a contains NaN"),
    ({"a": np.array([1.0, 0.0, -np.inf]).tobytes()}, "a contains NaN or inf"),
    ({"action_dim": 0}, "action_dim"),
    ({"action_dim": None}, "action_dim"),
    ({"lane": "abc"}, "lane"),
    ({"extra": b""}, "extra"),
])
def test_bad_blocks_are_rejected(overrides: dict[str, object], where: str) -> None:
    with pytest.raises(ProtocolError, match=where):
        decode(_packed(_block(**overrides)))


def _box_block(**overrides: object) -> TransitionBlock:
    """Three rows of states of 3 components and a Box action of 2."""
    fields: dict[str, object] = {
        "lane": [0, 1, 2], "episode": [0, 0, 1], "step": [4, 4, 0], "global_step": [7, 8, 9],
        "s": np.arange(9, dtype=float).reshape(3, 3) / 7.0,
        "a": np.array([[-1.5, 0.25], [2.0, 1e-300], [0.0, -0.0]]),
        "s_next": np.ones((3, 3)) / 3.0, "r": [1.0, -1.0, 0.5],
        "terminated": [False, True, False], "truncated": [False, False, True]}
    fields.update(overrides)
    return TransitionBlock.pack("run1", **fields)  # type: ignore[arg-type]


def test_block_columns_follow_a_copy_with_other_bytes() -> None:
    """The views kept from validation are the block's own: a copy with new state bytes
    reads the new states, and two blocks with equal fields compare equal."""
    block = decode(encode(_box_block()))
    assert isinstance(block, TransitionBlock)
    other = np.full((3, 3), 9.5)
    copy = block.model_copy(update={"s": other.tobytes()})
    np.testing.assert_array_equal(copy.columns()["s"], other)
    np.testing.assert_array_equal(block.columns()["s"], np.arange(9).reshape(3, 3) / 7.0)
    assert block == decode(encode(block))


def test_a_block_of_box_actions_round_trips_bit_for_bit() -> None:
    block = _box_block()
    assert block.action_dim == 2 and block.state_dim == 3
    back = decode(encode(block))
    assert back == block
    assert isinstance(back, TransitionBlock)
    a = back.columns()["a"]
    assert a.shape == (3, 2)
    np.testing.assert_array_equal(a, [[-1.5, 0.25], [2.0, 1e-300], [0.0, -0.0]])
    assert np.signbit(a[2, 1])  # -0.0 is carried as it was, not as 0.0


def test_discrete_actions_pack_as_one_exact_component() -> None:
    block = _box_block(a=[3, 0, 2**52 + 1])
    assert block.action_dim == 1
    assert decode(encode(block)).columns()["a"][:, 0].tolist() == [3.0, 0.0, float(2**52 + 1)]


def test_a_block_row_is_the_feature_row_of_the_same_transition_alone() -> None:
    """Row i of a block, vectorised as the monitor does, equals `TransitionLayout.row` of the
    same values as a `Transition` carries them (a Box action's components, a discrete index)."""
    from rlguard.monitor.features import TransitionLayout

    for a, m in (([[-1.5, 0.25], [2.0, 1e-300], [0.1, -0.3]], 2), ([1, 0, 1], 1)):
        block = decode(encode(_box_block(a=a)))
        assert isinstance(block, TransitionBlock)
        layout = TransitionLayout(state_dim=3, action_dim=m)
        cols = block.columns()
        X = layout.vectorize(cols["s"], cols["a"], cols["s_next"], cols["r"])
        for i in range(3):
            single = Transition(run_id="run1", episode=0, step=0, global_step=i,
                                s=cols["s"][i].tolist(), a=a[i], s_next=cols["s_next"][i].tolist(),
                                r=float(cols["r"][i]), terminated=False, truncated=False)
            row = layout.row(single.s, single.a, single.s_next, single.r)
            assert row.tobytes() == X[i].tobytes()


def test_a_block_with_actions_of_another_shape_is_refused_when_packed() -> None:
    with pytest.raises(ValueError, match=r"actions of a block are \(rows,\) or \(rows, "
                                         r"action_dim\), got shape \(2,\) for 3 rows"):
        _box_block(a=[1.0, 2.0])


@pytest.mark.parametrize("cut", [1, 10, 100])
def test_a_truncated_block_payload_is_a_protocol_error(cut: int) -> None:
    payload = encode(_box_block())
    with pytest.raises(ProtocolError, match="not a msgpack message"):
        decode(payload[:-cut])


def test_a_score_block_reads_as_the_scores_of_its_rows() -> None:
    p = np.array([0.5, 0.01])
    block = ScoreBlock(
        run_id="run1", rows=2, rule="cusum", partition_id="abc", threshold=2.5,
        lane=np.array([3, 1], "<i8").tobytes(), episode=np.array([0, 4], "<i8").tobytes(),
        step=np.array([9, 0], "<i8").tobytes(), global_step=np.array([20, 21], "<i8").tobytes(),
        nearest_cluster=np.array([7, 2], "<i8").tobytes(),
        distance=np.array([0.1, 3.25]).tobytes(), paper_threshold=np.array([1.0, 1.5]).tobytes(),
        statistic=np.array([0.0, 2.75]).tobytes(), score=np.array([0.2, 9.0]).tobytes(),
        p_value=p.tobytes(), alarm=bytes([0, 1]), paper_alarm=bytes([0, 1]), timestamp=5.0)
    first, second = block.scores()
    assert first == Score(run_id="run1", timestamp=5.0, lane=3, episode=0, step=9,
                          global_step=20, distance=0.1, nearest_cluster=7, threshold=2.5,
                          alarm=False, rule="cusum", paper_threshold=1.0, paper_alarm=False,
                          partition_id="abc", statistic=0.0, score=0.2, p_value=0.5)
    assert (second.lane, second.global_step, second.alarm, second.statistic) == (1, 21, True, 2.75)
