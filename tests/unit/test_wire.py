"""Wire format: round trips (bit-exact floats), every rejection reason, fuzzing, and the JSON Schema."""

from __future__ import annotations

import json
import math
import struct
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest
import wiregolden
from hypothesis import given, settings
from hypothesis import strategies as st

from chatterfree.transport import wire
from chatterfree.transport.wire import Ctx, WireError, decode, decode_any, encode

SUBNORMAL = 5e-324
SPECIAL = [0.0, -0.0, SUBNORMAL, -SUBNORMAL, 2.2250738585072014e-308, sys.float_info.max,
           -sys.float_info.max, 0.1, 1.0 / 3.0]
CTX = Ctx(robots=4, edges=3)
POSES = [[0.0, 1.0, 0.5], [-0.0, SUBNORMAL, math.pi], [3.0, -2.0, 0.1], [1e300, -1e-300, 7.0]]


def bits(x: float) -> bytes:
    return struct.pack("<d", x)


def same_floats(a, b) -> bool:
    return len(a) == len(b) and all(bits(x) == bits(y) for x, y in zip(a, b))


def sha() -> str:
    return "0123456789abcdef" * 4


def valid_messages() -> dict[str, wire.Message]:
    return {
        "clock": wire.clock(7, 0.35, [True, False, True], [True] * 4, [True, True, False, True], POSES,
                            [1.0, 2.0, 0.5, 4.0, 1 / 3], [0.1, -0.2], segment=1, hats=[[0.0, 0.1], None, [1.0, 2.0], [0.0, 0.0]]),
        "state": wire.state(7, 2, np.array([-0.0, SUBNORMAL, math.pi])),
        "leader": wire.leader(7, [1.0, 2.0, 0.5], [0.3, np.float32(0.25)], [0.1, -0.2]),
        "control": wire.control(np.int64(7), 4, [0.5, -0.0], u0_hat=(np.float64(0.1), 0.2)),
        "applied": wire.applied(7, [[0.5, 0.1]] * 4, [[0.5, 0.1], None, [1.0, 2.0], [0.0, 0.0]]),
        "event": wire.event(7, "edge_down", "warn", {"edge": np.array([1, 2]), "why": "inject", "dt": 0.5, "n": None}),
        "inject": wire.inject("c1", "drop", edge=[1, 2], duration=1.5),
        "done": wire.done(400, sha(), "completed", POSES, [1.0, 2.0, 0.5, 4.0, 0.3]),
        "report": wire.report("follower", 3, {"stale": 2}, {"ticks": 400, "cpu": [0.1, 0.2], "nested": {"a": True}}),
        "run_config": wire.run_config("name = 'x'\n", "paper", record=True, settings={"deadline": 2.0}),
    }


def cls_of(kind: str) -> type[wire.Message]:
    return wire.SCHEMAS[kind][0]


GOLDEN = json.loads((Path(__file__).parent / "wire_golden.json").read_text())


def test_golden_bytes_of_every_kind() -> None:
    """Each sample encodes to the committed bytes, and those bytes decode to an equal message."""
    built = wiregolden.samples()
    assert [k for k, _m in built] == [g["kind"] for g in GOLDEN["samples"]]
    assert set(wire.KINDS) == {k for k, _m in built}
    for (kind, msg), gold in zip(built, GOLDEN["samples"]):
        payload = bytes.fromhex(gold["hex"])
        assert encode(msg) == payload, kind
        assert decode(payload, cls_of(kind), wiregolden.CTX) == msg
        assert decode_any(payload, wiregolden.CTX) == msg


def test_golden_rejection_reasons() -> None:
    """The seeded corpus of malformed payloads is refused for the committed reasons, payload by payload."""
    assert wiregolden.corpus_digest() == GOLDEN["corpus_sha256"]
    got = [f"{wiregolden.outcome(p, k)} {wiregolden.outcome(p, None)}" for k, p in wiregolden.corpus()]
    assert got == GOLDEN["rejections"]


@pytest.mark.parametrize("kind", sorted(wire.KINDS))
def test_round_trip_each_kind(kind: str) -> None:
    msg = valid_messages()[kind]
    assert decode(encode(msg), cls_of(kind), CTX) == msg
    assert decode_any(encode(msg), CTX) == msg


def test_constructors_give_plain_python_types() -> None:
    msg = wire.state(np.int32(1), np.int64(2), np.array([1, 2, 3], dtype=np.float32))
    assert type(msg.k) is int and type(msg.id) is int
    assert all(type(v) is float for v in msg.pose)
    ev = valid_messages()["event"]
    assert ev.detail["edge"] == [1, 2] and all(type(v) is int for v in ev.detail["edge"])


@pytest.mark.parametrize("x", SPECIAL)
def test_floats_bit_exact(x: float) -> None:
    out = decode(encode(wire.state(0, 1, [x, -x, x])), wire.State)
    assert same_floats(out.pose, [x, -x, x])
    clk = decode(encode(wire.clock(0, abs(x), [], [], [], [[x, -x, x]], [x] * 5, [x, x])), wire.Clock)
    assert bits(clk.t) == bits(abs(x)) and same_floats(clk.poses[0], [x, -x, x]) and same_floats(clk.leader, [x] * 5)


@given(st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=3, max_size=3))
@settings(max_examples=200, deadline=None)
def test_random_floats_bit_exact(pose: list[float]) -> None:
    assert same_floats(decode(encode(wire.state(1, 1, pose)), wire.State).pose, pose)


def test_inject_variants() -> None:
    for msg in (wire.inject("a", "isolate", robot=2), wire.inject("b", "restore", edge=(2, 3)), wire.inject("c", "restore"),
                wire.inject("d", "drop", edge=[1, 2], duration=0.0)):
        assert decode(encode(msg), wire.Inject, Ctx(robots=3)) == msg


def test_constructors_refuse_bad_input() -> None:
    for bad in (lambda: wire.state(0, 1, [0.0, float("nan"), 0.0]), lambda: wire.state(0, 1, [0.0, 0.0]),
                lambda: wire.state(-1, 1, [0.0, 0.0, 0.0]), lambda: wire.state(0, True, [0.0, 0.0, 0.0]),
                lambda: wire.event(0, "x", "fatal"), lambda: wire.inject("x", "explode"),
                lambda: wire.control(0, 1, [float("inf"), 0.0])):
        with pytest.raises(ValueError):
            bad()


def test_encoding_names_kind_and_version() -> None:
    assert wire.encoding_of("clock") == f"application/msgpack;chatterfree.clock.v{wire.VERSION}"


# ----------------------------------------------------------------------------- rejections
DROP = object()


def raw(**fields: object) -> bytes:
    return msgpack.packb(fields, use_bin_type=True)


def reason(payload: bytes, kind: str | None, ctx: Ctx = CTX) -> str:
    with pytest.raises(WireError) as info:
        if kind is None:
            decode_any(payload, ctx)
        else:
            decode(payload, cls_of(kind), ctx)
    assert info.value.reason in wire.REASONS
    return info.value.reason


def with_(which: str, /, **changes: object) -> bytes:
    msg = wire.to_map(valid_messages()[which])
    for key, value in changes.items():
        if value is DROP:
            msg.pop(key)
        else:
            msg[key] = value
    return msgpack.packb(msg, use_bin_type=True)


def test_too_large() -> None:
    big = wire.report("x", 0, extra={"blob": "a" * 60000, "more": ["b" * 60000] * 2})
    assert reason(encode(big), "report", Ctx(robots=4)) == "too_large"


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x92\x01", raw(v=2) + b"\x00", b"\xa2\xff\xfe", b"\x81\x01\x02", "text"])
def test_not_msgpack(payload: bytes) -> None:
    # empty, reserved byte, truncated array, trailing data, invalid utf-8, int map key, str
    assert reason(payload, "state") == "not_msgpack"


@pytest.mark.parametrize("obj", [[1, 2], 3, "s", None, b"bin"])
def test_not_a_map(obj: object) -> None:
    assert reason(msgpack.packb(obj, use_bin_type=True), "state") == "not_a_map"


@pytest.mark.parametrize("v", [DROP, 1, 3, 0, "2", 2.0, True])
def test_bad_version(v: object) -> None:
    assert reason(with_("state", v=v), "state") == "bad_version"


def test_wrong_kind() -> None:
    assert reason(encode(valid_messages()["control"]), "state") == "wrong_kind"
    assert reason(with_("state", kind=DROP), "state") == "wrong_kind"
    assert reason(with_("state", kind="telepathy"), None) == "wrong_kind"


@pytest.mark.parametrize("kind", sorted(wire.KINDS))
def test_missing_field_each_kind(kind: str) -> None:
    for f in wire.SCHEMAS[kind][1]:
        if f.required:
            assert reason(with_(kind, **{f.name: DROP}), kind) == "missing_field", f.name


def test_missing_inject_targets() -> None:
    assert reason(raw(v=2, kind="inject", cmd_id="x", op="drop", duration=None), "inject") == "missing_field"
    assert reason(raw(v=2, kind="inject", cmd_id="x", op="isolate", duration=None), "inject") == "missing_field"


@pytest.mark.parametrize("kind, field, value", [
    ("state", "k", True), ("state", "k", 1.0), ("state", "k", -1), ("state", "k", "1"),
    ("state", "id", True), ("state", "id", 2.0), ("state", "pose", "(1.0, 2.0, 3.0)"),
    ("state", "pose", [1.0, 2, 3.0]), ("state", "pose", [1.0, True, 3.0]),
    ("state", "pose", {"x": 1.0}), ("clock", "t", 1), ("clock", "edges_up", [1, 0, 1]),
    ("clock", "alive", "TTTT"), ("clock", "poses", [[0.0, 0.0, 0.0]] * 3 + [[0, 0.0, 0.0]]), ("clock", "poses", [[0.0, 0.0, "x"]] * 4), ("clock", "poses", [1.0] * 4),
    ("clock", "segment", -1), ("leader", "vel", [0.1, None]), ("control", "u", [b"x", 1.0]),
    ("applied", "cmd", [[0.0, 0.0], "x", None, None]),
    ("event", "level", "fatal"), ("event", "type", 3), ("event", "detail", [1]),
    ("event", "detail", {"a": b"bin"}), ("inject", "op", "explode"),
    ("inject", "duration", -1.0), ("inject", "duration", 1), ("inject", "edge", "1-2"),
    ("inject", "cmd_id", 5), ("done", "sha256", "abc"), ("done", "sha256", "G" * 64),
    ("done", "reason", None), ("report", "role", 1), ("report", "rejected", {"x": -1}),
    ("report", "rejected", {"x": 1.0}), ("report", "extra", [1]), ("report", "extra", {"a": b"b"}),
    ("run_config", "record", 1), ("run_config", "toml", None),
])
def test_bad_type(kind: str, field: str, value: object) -> None:
    assert reason(with_(kind, **{field: value}), kind) == "bad_type"


def test_bad_type_ext_and_both_targets() -> None:
    ext = msgpack.packb({"v": 2, "kind": "state", "k": msgpack.ExtType(1, b"x"), "id": 1, "pose": [0.0, 0.0, 0.0]})
    assert reason(ext, "state") == "bad_type"
    both = raw(v=2, kind="inject", cmd_id="x", op="restore", edge=[1, 2], robot=1, duration=None)
    assert reason(both, "inject") == "bad_type"


@pytest.mark.parametrize("kind, field, value", [
    ("state", "pose", [0.0, float("nan"), 0.0]), ("state", "pose", [float("inf"), 0.0, 0.0]),
    ("clock", "t", float("-inf")), ("clock", "poses", [[0.0, 0.0, 0.0]] * 3 + [[0.0, float("nan"), 0.0]]),
    ("leader", "u0", [float("nan"), 0.0]), ("applied", "u", [[0.0, float("inf")]] * 4),
    ("event", "detail", {"x": float("nan")}), ("event", "detail", {"x": [1.0, float("inf")]}),
    ("inject", "duration", float("inf")), ("report", "extra", {"a": {"b": [float("nan")]}}),
])
def test_non_finite(kind: str, field: str, value: object) -> None:
    assert reason(with_(kind, **{field: value}), kind) == "non_finite"


def test_large_finite_floats_are_not_mistaken_for_infinite() -> None:
    big = sys.float_info.max
    msg = wire.clock(0, 0.0, [], [], [], [[big, big, big], [-big, -big, big]], [big] * 5, [big, -big])
    assert decode(encode(msg), wire.Clock).poses[1] == (-big, -big, big)


@pytest.mark.parametrize("kind, field, value", [
    ("state", "id", 0), ("state", "id", 5), ("control", "id", -1), ("control", "id", 99),
    ("report", "id", 5), ("report", "id", -1), ("inject", "edge", [1, 9]),
    ("inject", "edge", [2, 2]), ("inject", "edge", [0, 1]), ("inject", "robot", 7),
])
def test_bad_id(kind: str, field: str, value: object) -> None:
    if kind == "inject" and field == "robot":
        payload = raw(v=2, kind="inject", cmd_id="x", op="isolate", robot=value, duration=None)
    else:
        payload = with_(kind, **{field: value})
    assert reason(payload, kind) == "bad_id"


def test_ids_unbounded_without_robots() -> None:
    assert decode(with_("state", id=10_000), wire.State).id == 10_000
    assert reason(with_("state", id=0), "state", Ctx()) == "bad_id"


@pytest.mark.parametrize("kind, field, value", [
    ("state", "pose", [0.0, 0.0]), ("state", "pose", [0.0] * 4), ("state", "pose", []),
    ("leader", "pose", [0.0] * 2), ("leader", "vel", [0.0] * 3), ("leader", "u0", [0.0]),
    ("control", "u", [0.0] * 3), ("control", "u0_hat", [0.0]), ("clock", "pins_up", [True] * 3),
    ("clock", "alive", [True] * 5), ("clock", "edges_up", [True]), ("clock", "poses", [[0.0, 0.0, 0.0]] * 3),
    ("clock", "poses", [[0.0, 0.0]] * 4), ("clock", "leader", [0.0] * 4), ("applied", "u", [[0.0, 0.0]] * 5),
    ("done", "poses", [[0.0, 0.0, 0.0]] * 5), ("inject", "edge", [1, 2, 3]),
])
def test_bad_length(kind: str, field: str, value: object) -> None:
    assert reason(with_(kind, **{field: value}), kind) == "bad_length"


def test_extra_fields_ignored() -> None:
    assert decode(with_("state", future_field=[1, 2]), wire.State).id == 2


# ----------------------------------------------------------------------------- fuzz
_KINDS = [None, "state", "clock", "inject", "report", "control", "applied", "done"]


@given(st.binary(max_size=256))
@settings(max_examples=500, deadline=None)
def test_random_bytes_only_wire_error(payload: bytes) -> None:
    for kind in _KINDS:
        try:
            reason(payload, kind)
        except AssertionError:  # it decoded: possible only for valid messages
            pass


_scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70), st.floats(), st.text(max_size=5), st.binary(max_size=5))
_values = st.recursive(_scalars, lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)),
                       max_leaves=12)
_fields = st.sampled_from(sorted({f.name for _c, fl, _w in wire.SCHEMAS.values() for f in fl} | {"v", "kind"}))


@given(st.dictionaries(_fields, _values, max_size=10), st.sampled_from(sorted(wire.KINDS)))
@settings(max_examples=500, deadline=None)
def test_random_maps_only_wire_error(fields: dict, kind: str) -> None:
    fields.setdefault("v", 2)
    fields.setdefault("kind", kind)
    try:
        payload = msgpack.packb(fields, use_bin_type=True)
    except (OverflowError, TypeError, ValueError):
        return
    try:
        decode(payload, cls_of(kind), CTX)
    except WireError as exc:
        assert exc.reason in wire.REASONS


# ----------------------------------------------------------------------------- JSON Schema
def test_json_schema_describes_every_kind_and_field() -> None:
    schema = wire.json_schema()
    assert set(schema["$defs"]) == set(wire.KINDS)
    for kind, (_cls, flds, _what) in wire.SCHEMAS.items():
        props = schema["$defs"][kind]["properties"]
        assert {f.name for f in flds} <= set(props)
        assert props["kind"] == {"const": kind}
    assert "unit: m, m, rad" in schema["$defs"]["clock"]["properties"]["poses"]["description"]


def test_every_valid_message_validates_against_its_json_schema() -> None:
    jsonschema = pytest.importorskip("jsonschema")
    schema = wire.json_schema()
    for kind, msg in valid_messages().items():
        obj = msgpack.unpackb(encode(msg), raw=False)
        jsonschema.validate(obj, {**schema["$defs"][kind], "$defs": schema["$defs"]})
