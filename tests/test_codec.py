"""Wire codec (docs/architecture.md, "Wire contract"): round trips, tags, rejection reasons,
schema evolution."""

from __future__ import annotations

import math
import re

import msgspec
import numpy as np
import pytest

from swarm import codec, msgs
from swarm.errors import Rejected

S = msgs.SCHEMA

EXAMPLES: list[msgspec.Struct] = [
    msgs.Pose(S, 3, 10, 0.1, 1.0, -2.0, 0.5),
    msgs.Cmd(S, 3, 10, 0.1, 0.2, -0.3),
    msgs.Cmd(S, 4, 11, 0.11, 1.5, 0.0, 0.7, True),
    msgs.Odom(S, 2, 7, 0.07, -1.0, 1.0, math.pi),
    msgs.Odom(S, 2, 7, 0.07, -1.0, 1.0, -3.0, [0.1, -0.2, 0.3, 0.4]),
    msgs.Odom(S, 2, 7, 0.07, -1.0, 1.0, -3.0, []),
    msgs.Scan(S, 5, 12, 0.12, [0.5, 0.25, -0.125, 1e-300]),
    msgs.Scan(S, 5, 12, 0.12, []),
    msgs.Truth(
        S,
        3,
        0.03,
        [0.0, 1.0, 2.0, 3.0],
        [0.0, 1.5],
        [0.1, 0.2, -0.1, -0.2],
        [False, True],
        [True, True],
    ),
    msgs.Truth(S, 800, 8.0, [0.0, 1.0], [0.0], [0.0, 0.0], [False], [False], final=True),
    msgs.Goal(S, 2.0, 1.0, 0.01),
    msgs.Control(S, "start"),
    msgs.Control(S, "stop"),
    msgs.Stats(S, "agent", 3, {"decode": 2, "nonfinite": 0}),
    msgs.Stats(S, "world", 0, {}),
]

MESSAGE_TYPES = [
    getattr(msgs, name)
    for name in msgs.__all__
    if isinstance(getattr(msgs, name), type) and issubclass(getattr(msgs, name), msgspec.Struct)
]


def _id(m: msgspec.Struct) -> str:
    return type(m).__name__


def _reason(payload: bytes, kind: type[msgspec.Struct], **kw: int) -> str:
    with pytest.raises(Rejected) as info:
        codec.decode(payload, kind, **kw)
    assert str(info.value).startswith(info.value.reason + ": ")
    return info.value.reason


def test_codec_examples_cover_every_message() -> None:
    assert {type(m) for m in EXAMPLES} == set(MESSAGE_TYPES)
    assert len(MESSAGE_TYPES) == 8


@pytest.mark.parametrize("msg", EXAMPLES, ids=_id)
def test_codec_round_trip(msg: msgspec.Struct) -> None:
    payload = codec.encode(msg)
    assert isinstance(payload, bytes)
    back = codec.decode(payload, type(msg))
    assert back == msg
    assert type(back) is type(msg)
    assert codec.encode(back) == payload


@pytest.mark.parametrize("msg", EXAMPLES, ids=_id)
def test_codec_array_like_tag_first(msg: msgspec.Struct) -> None:
    raw = msgspec.msgpack.decode(codec.encode(msg))
    assert isinstance(raw, list)
    assert raw[0] == type(msg).__struct_config__.tag
    assert raw[1] == S
    assert len(raw) == 1 + len(type(msg).__struct_fields__)


def test_codec_tags_unique_and_snake_case() -> None:
    tags = [t.__struct_config__.tag for t in MESSAGE_TYPES]
    assert len(set(tags)) == len(tags)
    for t, tag in zip(MESSAGE_TYPES, tags, strict=True):
        assert tag == re.sub(r"(?<!^)(?=[A-Z])", "_", t.__name__).lower()


@pytest.mark.parametrize("t", MESSAGE_TYPES, ids=lambda t: t.__name__)
def test_codec_messages_start_with_schema(t: type[msgspec.Struct]) -> None:
    assert t.__struct_fields__[0] == "schema"
    assert t.__struct_config__.frozen
    assert t.__struct_config__.array_like


def test_codec_helpers_from_numpy_round_trip() -> None:
    p = np.array([1.25, -0.5])
    pose = codec.decode(
        codec.encode(codec.pose(3, 4, np.float64(0.04), p, np.float64(0.3))), msgs.Pose, agent_id=3
    )
    assert (pose.agent_id, pose.tick, pose.time, pose.x, pose.y, pose.theta) == (
        3,
        4,
        0.04,
        1.25,
        -0.5,
        0.3,
    )
    cmd = codec.decode(
        codec.encode(codec.cmd(3, 4, 0.04, np.array([0.1, 0.2]), wz=0.5, saturated=np.bool_(True))),
        msgs.Cmd,
    )
    assert (cmd.vx, cmd.vy, cmd.wz, cmd.saturated) == (0.1, 0.2, 0.5, True)
    offs = np.array([[0.1, 0.2], [-0.3, 0.4]])
    scan = codec.decode(codec.encode(codec.scan(1, 2, 0.02, offs)), msgs.Scan)
    rows = [(0.1, 0.2), (-0.3, 0.4)]
    assert codec.offset_rows(scan.offsets) == rows
    odom = codec.decode(codec.encode(codec.odom(1, 2, 0.02, p, 0.1, offs)), msgs.Odom)
    assert odom.scan is not None
    assert codec.offset_rows(odom.scan) == rows
    by_rows = codec.decode(codec.encode(codec.odom(1, 2, 0.02, p, 0.1, rows)), msgs.Odom)
    assert by_rows.scan == odom.scan  # rows or an array: the same message
    assert codec.odom(1, 2, 0.02, p, 0.1).scan is None
    q = np.array([[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]])
    u = -q
    theta = np.array([0.1, 0.2, 0.3])
    truth = codec.decode(
        codec.encode(
            codec.truth(
                9, 0.09, q, theta, u, np.array([True, False, False]), np.ones(3, bool), final=True
            )
        ),
        msgs.Truth,
    )
    q2, theta2, u2 = codec.truth_arrays(truth)
    assert np.array_equal(q2, q)
    assert np.array_equal(theta2, theta)
    assert np.array_equal(u2, u)
    assert truth.saturated == [True, False, False]
    assert truth.final


@pytest.mark.parametrize(
    "payload", [b"", b"\xc1", b"not msgpack", b"\x93\x01\x02", b"\xdc\xff\xff"]
)
@pytest.mark.parametrize("kind", MESSAGE_TYPES, ids=lambda t: t.__name__)
def test_codec_garbage_is_decode(payload: bytes, kind: type[msgspec.Struct]) -> None:
    assert _reason(payload, kind) == "decode"


@pytest.mark.parametrize(
    "raw",
    [
        ["pose", S, "three", 0, 0.0, 0.0, 0.0, 0.0],  # agent_id a string
        ["pose", S, True, 0, 0.0, 0.0, 0.0, 0.0],  # agent_id a bool
        ["pose", S, 3, 0, 0.0, "x", 0.0, 0.0],  # x a string
        ["pose", S, 3, 0, 0.0, 0.0, 0.0],  # too short
        ["cmd", S, 3, 0, 0.0, 0.0, 0.0, 0.0, False],  # another message's tag
        ["pose", "1", 3, 0, 0.0, 0.0, 0.0, 0.0],  # schema a string
        {"schema": S, "agent_id": 3},  # a map, not an array
    ],
    ids=["id-str", "id-bool", "x-str", "short", "wrong-tag", "schema-str", "map"],
)
def test_codec_wrong_types_are_decode(raw: object) -> None:
    assert _reason(msgspec.msgpack.encode(raw), msgs.Pose) == "decode"


def test_codec_wrong_literal_is_decode() -> None:
    assert _reason(msgspec.msgpack.encode(["control", S, "pause"]), msgs.Control) == "decode"


def test_codec_other_message_bytes_are_decode() -> None:
    # a Cmd on a pose key: the tag differs even where the lengths would fit
    assert _reason(codec.encode(msgs.Cmd(S, 3, 1, 0.0, 0.0, 0.0)), msgs.Pose) == "decode"
    assert _reason(codec.encode(msgs.Pose(S, 3, 1, 0.0, 0.0, 0.0, 0.0)), msgs.Cmd) == "decode"


NONFINITE_SCALARS = [
    msgs.Pose(S, 3, 10, 0.1, math.nan, 0.0, 0.0),
    msgs.Pose(S, 3, 10, 0.1, 0.0, 0.0, math.inf),
    msgs.Pose(S, 3, 10, -math.inf, 0.0, 0.0, 0.0),
    msgs.Cmd(S, 3, 10, 0.1, math.inf, 0.0),
    msgs.Cmd(S, 3, 10, 0.1, 0.0, 0.0, math.nan),
    msgs.Odom(S, 3, 10, 0.1, 0.0, -math.inf, 0.0),
    msgs.Scan(S, 3, 10, math.nan, []),
    msgs.Truth(S, 1, math.inf, [0.0, 0.0], [0.0], [0.0, 0.0], [False], [True]),
    msgs.Goal(S, 2.0, 1.0, math.nan),
    msgs.Goal(S, math.inf, 1.0, 0.01),
]

NONFINITE_LISTS = [
    msgs.Truth(S, 1, 0.01, [0.0, math.nan], [0.0], [0.0, 0.0], [False], [True]),
    msgs.Truth(S, 1, 0.01, [0.0, 0.0], [math.inf], [0.0, 0.0], [False], [True]),
    msgs.Truth(S, 1, 0.01, [0.0, 0.0], [0.0], [-math.inf, 0.0], [False], [True]),
    msgs.Scan(S, 3, 10, 0.1, [0.1, 0.2, math.inf, 0.0]),
    msgs.Scan(S, 3, 10, 0.1, [math.nan, 0.2]),
    msgs.Odom(S, 3, 10, 0.1, 0.0, 0.0, 0.0, [0.1, math.nan]),
    msgs.Odom(S, 3, 10, 0.1, 0.0, 0.0, 0.0, [-math.inf, 0.0]),
]


@pytest.mark.parametrize("msg", NONFINITE_SCALARS + NONFINITE_LISTS, ids=_id)
def test_codec_nonfinite_rejected(msg: msgspec.Struct) -> None:
    assert _reason(codec.encode(msg), type(msg)) == "nonfinite"


@pytest.mark.parametrize(
    "msg",
    [
        msgs.Pose(S, 3, 10, 0.1, 1.7e308, 1.7e308, 0.0),
        msgs.Odom(S, 3, 10, 0.1, 0.0, 0.0, 0.0, [1.7e308, 1.7e308]),
        msgs.Truth(S, 1, 0.01, [-1.7e308, -1.7e308], [0.0], [0.0, 0.0], [False], [True]),
    ],
    ids=["pose", "odom-scan", "truth-q"],
)
def test_codec_finite_values_whose_sum_overflows_are_accepted(msg: msgspec.Struct) -> None:
    # decode's quick check sums the floats; an overflow of finite ones gets the full check
    assert codec.decode(codec.encode(msg), type(msg)) == msg


@pytest.mark.parametrize("msg", [m for m in EXAMPLES if hasattr(m, "agent_id")], ids=_id)
def test_codec_id_mismatch_rejected(msg: msgspec.Struct) -> None:
    payload = codec.encode(msg)
    own = msg.agent_id  # type: ignore[attr-defined]
    assert codec.decode(payload, type(msg), agent_id=own) == msg
    assert _reason(payload, type(msg), agent_id=own + 1) == "id_mismatch"


def test_codec_id_check_skipped_for_messages_without_id() -> None:
    truth = EXAMPLES[8]
    assert codec.decode(codec.encode(truth), msgs.Truth, agent_id=7) == truth


@pytest.mark.parametrize("msg", EXAMPLES, ids=_id)
@pytest.mark.parametrize("schema", [0, S + 1, -1])
def test_codec_wrong_schema_is_version(msg: msgspec.Struct, schema: int) -> None:
    other = msgspec.structs.replace(msg, schema=schema)
    assert _reason(codec.encode(other), type(msg)) == "version"


@pytest.mark.parametrize(
    "msg",
    [
        msgs.Scan(S, 3, 10, 0.1, [0.1, 0.2, 0.3]),
        msgs.Odom(S, 3, 10, 0.1, 0.0, 0.0, 0.0, [0.1]),
        msgs.Truth(S, 1, 0.01, [0.0, 0.0, 1.0], [0.0], [0.0, 0.0], [False], [True]),
        msgs.Truth(S, 1, 0.01, [0.0, 0.0], [0.0], [0.0, 0.0], [False, True], [True]),
    ],
    ids=["scan-odd", "odom-odd", "truth-q", "truth-saturated"],
)
def test_codec_inconsistent_lengths_are_shape(msg: msgspec.Struct) -> None:
    assert _reason(codec.encode(msg), type(msg)) == "shape"


def test_codec_old_cmd_without_appended_fields_decodes() -> None:
    old = msgspec.msgpack.encode(["cmd", S, 3, 10, 0.1, 0.2, -0.3])  # no wz, no saturated
    cmd = codec.decode(old, msgs.Cmd, agent_id=3)
    assert cmd == msgs.Cmd(S, 3, 10, 0.1, 0.2, -0.3, 0.0, False)
    only_wz = msgspec.msgpack.encode(["cmd", S, 3, 10, 0.1, 0.2, -0.3, 0.5])
    assert codec.decode(only_wz, msgs.Cmd).wz == 0.5
    assert not codec.decode(only_wz, msgs.Cmd).saturated


def test_codec_old_odom_and_truth_without_appended_fields_decode() -> None:
    odom = codec.decode(msgspec.msgpack.encode(["odom", S, 2, 7, 0.07, -1.0, 1.0, 0.5]), msgs.Odom)
    assert odom.scan is None
    truth = codec.decode(
        msgspec.msgpack.encode(
            ["truth", S, 3, 0.03, [0.0, 1.0], [0.0], [0.0, 0.0], [False], [True]]
        ),
        msgs.Truth,
    )
    assert truth.final is False
    assert truth.q == [0.0, 1.0]


def test_codec_required_fields_still_required() -> None:
    # appending with defaults must not make the original fields optional
    assert _reason(msgspec.msgpack.encode(["cmd", S, 3, 10, 0.1, 0.2]), msgs.Cmd) == "decode"


class _Later(msgspec.Struct, frozen=True, array_like=True, tag="later"):
    """A message a later change might add: its numbers are checked with nothing added to
    the codec."""

    schema: int
    path: list[float]
    spread: dict[str, float]
    counts: dict[str, int] | None = None


class _Unchecked(msgspec.Struct, frozen=True, array_like=True, tag="unchecked"):
    schema: int
    rows: list[list[float]]


@pytest.mark.parametrize(
    ("later", "reason"),
    [
        (_Later(msgs.SCHEMA, [0.0, math.nan], {}), "nonfinite"),
        (_Later(msgs.SCHEMA, [], {"a": math.inf}), "nonfinite"),
        (_Later(msgs.SCHEMA, [], {}, {"a": codec.INT_MAX + 1}), "range"),
    ],
)
def test_codec_checks_a_new_fields_numbers_from_its_type_hints(later: _Later, reason: str) -> None:
    with pytest.raises(Rejected) as exc:
        codec.decode(codec.encode(later), _Later)
    assert exc.value.reason == reason
    ok = _Later(msgs.SCHEMA, [1.0, 2.0], {"a": 0.5}, {"b": 3})
    assert codec.decode(codec.encode(ok), _Later) == ok


def test_codec_refuses_a_number_field_it_has_no_check_for() -> None:
    with pytest.raises(TypeError, match=r"_Unchecked\.rows"):
        codec.decode(codec.encode(_Unchecked(msgs.SCHEMA, [[1.0]])), _Unchecked)
