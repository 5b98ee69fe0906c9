"""The wire format: msgpack maps with ``"v": 2`` and ``"kind"``, decoded into typed messages.

Pure module (no Zenoh). Each message kind is declared once, as a class whose fields name
their wire type (:mod:`chatterfree.transport.wiretypes`), unit, frame and meaning. From that
one declaration come the frozen dataclass, its entry in :data:`SCHEMAS`, its constructor
(``wire.clock(...)``: numpy and Python numbers to plain values, bad input refused), its strict
decoder, its JSON Schema (:func:`json_schema`) and its section of ``docs/wire.md``.

* :func:`encode` packs a message into bytes;
* :func:`decode` unpacks and validates bytes into the class of the expected kind, or raises
  :class:`WireError` whose ``reason`` is one of :data:`REASONS`.

Rules:

* float fields are msgpack float64 and finite; an int where a float is expected is
  ``bad_type`` (constructors convert numpy and Python numbers for you);
* int fields (``k``, ``id``, edge ends) are ints, never bools;
* a value of the right type outside its domain (negative ``k``, unknown ``level`` or ``op``,
  negative ``duration``, a malformed ``sha256``) is ``bad_type``; an id outside its range is
  ``bad_id``; a list of the wrong length is ``bad_length``;
* unknown extra fields are ignored (forward compatible within one version);
* a field marked ``omitted_when_none`` is left out of the map when it is None, so a message
  that does not use it is byte for byte what it was before the field existed.

Tick filtering (stale or future ``k``) is the receiver's business.

Why not msgspec (0.23) for the classes and the decoder: its strict decoding turns an int into
a float where a float is expected (``bad_type`` here), it validates the first object before it
sees trailing bytes (``{"v": 2}`` plus a byte is ``missing_field`` there, ``not_msgpack``
here), it skips unknown fields without checking them (an int map key inside one is
``not_msgpack`` here), and a field left out only when None would be ``UNSET``, not None.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from operator import attrgetter
from typing import Any, ClassVar, TypeVar, dataclass_transform

import msgpack

from . import wiretypes as wt
from .wiretypes import LEVELS, MAX_PAYLOAD, NO_CTX, OPS, PAYLOAD_BASE, PAYLOAD_PER_EDGE, PAYLOAD_PER_ROBOT, SOURCES, Ctx, WireError

__all__ = [
    "VERSION", "KINDS", "REASONS", "LEVELS", "OPS", "WireError", "Ctx", "NO_CTX", "Message", "Clock", "Control",
    "LeaderRef", "Applied", "State", "Event", "Inject", "Done", "Report", "RunConfig", "SCHEMAS", "SOURCES",
    "encode", "decode", "decode_any", "encoding_of", "json_schema", "MAX_PAYLOAD", "FRAMES", "Field", "to_map",
    "PAYLOAD_BASE", "PAYLOAD_PER_ROBOT", "PAYLOAD_PER_EDGE", "clock", "control", "leader", "applied", "state", "event",
    "inject", "done", "report", "run_config",
]

VERSION = 2
REASONS = frozenset({
    "too_large", "not_msgpack", "not_a_map", "bad_version", "wrong_kind",
    "missing_field", "bad_type", "non_finite", "bad_id", "bad_length",
})

#: The frames wire fields are given in (``docs/wire.md`` explains each).
FRAMES: dict[str, str] = {
    "world": "the plane of the run: x and y in m, theta in rad counter-clockwise from +x, not wrapped (it accumulates turns)",
    "body": "the robot's own unicycle inputs: v along its heading (m/s), omega about the vertical (rad/s, counter-clockwise)",
    "leader body": "the virtual leader's unicycle velocity [v0 (m/s), omega0 (rad/s)]",
    "consensus": "the formation's consensus coordinates c in which eq. (6) runs; chained (eqs. 26-27): "
                 "c = (theta, xi2), u = (omega, u2); point-ahead: c = the point lookahead ahead of the axle minus "
                 "the robot's offset, in world metres, u = its velocity",
}


# --------------------------------------------------------------------------- declaring fields
@dataclass(frozen=True)
class Field:
    """One field of a message: its check, JSON Schema, unit and meaning, and how its
    constructor takes it (``keyword``: keyword-only)."""

    name: str
    check: wt.Check
    schema: dict[str, Any]
    unit: str = ""
    what: str = ""
    required: bool = True
    frame: str = ""  # a key of FRAMES (or several, comma-separated): what the numbers are measured in
    omitted_when_none: bool = False
    convert: wt.Convert = dataclasses.field(default=lambda x, name: x, repr=False, compare=False)
    keyword: bool = False


_WIRE = "chatterfree.wire"


def wf(t: wt.WireType, unit: str = "", what: str = "", *, required: bool = True, frame: str = "",
       omitted_when_none: bool = False, keyword: bool = False, default: Any = dataclasses.MISSING) -> Any:
    """Declare a message field of wire type ``t``; ``default`` also makes it optional in the
    constructor (a map default is a fresh ``{}`` per message)."""
    spec = {"check": t.check, "schema": t.schema, "convert": t.convert, "unit": unit, "what": what, "required": required,
            "frame": frame, "omitted_when_none": omitted_when_none, "keyword": keyword}
    if isinstance(default, dict):
        return dataclasses.field(default_factory=dict, metadata={_WIRE: spec})
    return dataclasses.field(default=default, metadata={_WIRE: spec})


def tick() -> Any:
    """The tick index ``k`` every per-tick message starts with."""
    return wf(wt.TICK, "tick", "tick index; sim time t = k * dt")


@dataclass(frozen=True)
class Message:
    """Base of every wire message; ``KIND`` names it on the wire."""

    KIND: ClassVar[str] = ""


M = TypeVar("M", bound=Message)
Validate = Callable[[dict[str, Any]], None]

#: kind -> (class, fields, direction): the one table of every message.
SCHEMAS: dict[str, tuple[type[Message], tuple[Field, ...], str]] = {}
_VALIDATE: dict[str, Validate] = {}
_LAYOUT: dict[str, tuple[tuple[str, ...], Callable[[Any], Any], tuple[str, ...]]] = {}  # names, getter, omitted


@dataclass_transform(kw_only_default=True, frozen_default=True, field_specifiers=(wf,))
def message(kind: str, what: str, *, validate: Validate | None = None) -> Callable[[type[M]], type[M]]:
    """Make the class a frozen wire message of ``kind`` (``what``: who sends it to whom)."""
    def declare(cls: type[M]) -> type[M]:
        cls.KIND = kind
        cls = dataclass(frozen=True, kw_only=True)(cls)
        flds = tuple(Field(f.name, **f.metadata[_WIRE]) for f in dataclasses.fields(cls))
        names = tuple(f.name for f in flds)
        SCHEMAS[kind] = (cls, flds, what)
        if validate is not None:
            _VALIDATE[kind] = validate
        getter = attrgetter(*names) if len(names) > 1 else (lambda msg: (getattr(msg, names[0]),))
        _LAYOUT[kind] = (names, getter, tuple(f.name for f in flds if f.omitted_when_none))
        return cls
    return declare


def constructor(cls: type[M]) -> Callable[..., M]:
    """The constructor of a message class: the fields not marked ``keyword`` positionally, in
    their order, then the keyword-only ones; each argument through its field's conversion."""
    _cls, flds, _what = SCHEMAS[cls.KIND]
    missing = dataclasses.MISSING
    fields_of = {f.name: f for f in dataclasses.fields(cls)}
    # (name, conversion, default or MISSING, default factory or MISSING) in field order
    plan = tuple((f.name, f.convert, fields_of[f.name].default, fields_of[f.name].default_factory) for f in flds)
    positional = tuple(f.name for f in flds if not f.keyword)
    known = frozenset(f.name for f in flds)

    def build(*args: Any, **kwargs: Any) -> M:
        if len(args) > len(positional):
            raise TypeError(f"{cls.KIND}() takes {len(positional)} positional arguments, got {len(args)}")
        values = dict(zip(positional, args))
        if kwargs:
            if not known.issuperset(kwargs) or not values.keys().isdisjoint(kwargs):
                raise TypeError(f"{cls.KIND}() got an unexpected or repeated argument among {sorted(kwargs)}")
            values.update(kwargs)
        out: dict[str, Any] = {}
        for name, convert, default, factory in plan:
            if name in values:
                out[name] = convert(values[name], name)
            elif default is not missing:
                out[name] = convert(default, name)
            elif factory is not missing:
                out[name] = convert(factory(), name)
            else:
                raise TypeError(f"{cls.KIND}() needs the argument {name!r}")
        return cls(**out)

    build.__name__ = build.__qualname__ = cls.KIND
    build.__doc__ = f"A :class:`{cls.__name__}` from plain or numpy values (ValueError on bad input)."
    return build


def _robots(ctx: Ctx) -> int | None:
    return ctx.robots


def _edges(ctx: Ctx) -> int | None:
    return ctx.edges


_PER_S = "consensus coordinates per s"
_EDGE_FLAGS = wt.flags(_edges, "one per scenario edge, in edge-list order")
_ROBOT_FLAGS = wt.flags(_robots, "one per robot, ids 1..N")


# --------------------------------------------------------------------------- the messages
@message("clock", "world -> every role: the start of tick k")
class Clock(Message):
    """Tick k begins: everything a follower needs to compute its control for tick k."""

    k: int = tick()
    t: float = wf(wt.FLOAT, "s", "sim time of tick k")
    segment: int = wf(wt.NONNEG_INT, "", "topology segment in force", keyword=True, default=0)
    edges_up: tuple[bool, ...] = wf(_EDGE_FLAGS, "", "link state of each scenario edge during tick k")
    pins_up: tuple[bool, ...] = wf(_ROBOT_FLAGS, "", "whether robot i hears the leader during tick k")
    alive: tuple[bool, ...] = wf(_ROBOT_FLAGS, "", "robots the world waits for")
    poses: tuple[tuple[float, float, float], ...] = wf(wt.rows(3), "m, m, rad", "world pose [x, y, theta] of every robot at tick k",
                                                       frame="world")
    leader: tuple[float, ...] = wf(wt.vec(5), "m, m, rad, m/s, rad/s", "leader [x0, y0, theta0, v0, omega0] at tick k",
                                   frame="world, leader body")
    u0: tuple[float, float] = wf(wt.vec(2), _PER_S, "the leader's velocity u_0 (eq. 29 feed-forward)", frame="consensus")
    hats: tuple[tuple[float, float] | None, ...] | None = wf(
        wt.optional(wt.rows(2, optional_rows=True)), _PER_S, "estimated mode: each follower's u_0 estimate of tick k-1",
        required=False, frame="consensus", keyword=True, default=None)
    delays: tuple[int, ...] | None = wf(
        wt.DELAYS, "ticks", "with a delay model only: d_ij(k), follower i uses j's state of tick k - d_ij(k)", required=False,
        omitted_when_none=True, keyword=True, default=None)

    def pose(self, i: int) -> tuple[float, float, float]:
        return self.poses[i - 1]


@message("control", "follower i -> world")
class Control(Message):
    """Follower ``id``'s control for tick k, and its feed-forward estimate (estimated mode)."""

    k: int = tick()
    id: int = wf(wt.ROBOT_ID, "", "robot id")
    u: tuple[float, float] = wf(wt.vec(2), "m/s, rad/s", "commanded [v, omega] for tick k", frame="body")
    u0_hat: tuple[float, float] | None = wf(wt.optional(wt.vec(2)), _PER_S, "estimated mode: this follower's u_0 estimate",
                                            required=False, frame="consensus", default=None)


@message("leader", "leader -> world")
class LeaderRef(Message):
    """The virtual leader's reference for tick k, published by the leader, relayed by the clock."""

    k: int = tick()
    pose: tuple[float, float, float] = wf(wt.vec(3), "m, m, rad", "leader pose", frame="world")
    vel: tuple[float, float] = wf(wt.vec(2), "m/s, rad/s", "leader [v0, omega0]", frame="leader body")
    u0: tuple[float, float] = wf(wt.vec(2), _PER_S, "feed-forward in the formation's coordinates", frame="consensus")


@message("applied", "world -> recorder")
class Applied(Message):
    """What the world integrated over tick k, and what each follower commanded (None: missing)."""

    k: int = tick()
    u: tuple[tuple[float, float], ...] = wf(wt.rows(2), "m/s, rad/s", "[v, omega] integrated over tick k, after faults and limits",
                                            frame="body")
    cmd: tuple[tuple[float, float] | None, ...] = wf(
        wt.rows(2, optional_rows=True), "m/s, rad/s",
        "what each follower commanded for tick k (null: no control of tick k arrived in time)", frame="body")
    source: tuple[str, ...] | None = wf(
        wt.SOURCE_LIST, "", "real-time mode only, per robot: on_time (its control of tick k), late (a control of an earlier "
        "tick that arrived after its own boundary), held (nothing new: the last applied control again), stopped (dead, or "
        "no control yet: v = omega = 0)", required=False, omitted_when_none=True, keyword=True, default=None)
    control_tick: tuple[int | None, ...] | None = wf(
        wt.CONTROL_TICKS, "tick", "real-time mode only, per robot: the tick whose control was applied (null: stopped)",
        required=False, omitted_when_none=True, keyword=True, default=None)


@message("state", "world -> observers")
class State(Message):
    """Pose of one robot at tick k, for outside observers."""

    k: int = tick()
    id: int = wf(wt.ROBOT_ID, "", "robot id")
    pose: tuple[float, float, float] = wf(wt.vec(3), "m, m, rad", "world pose [x, y, theta]", frame="world")


@message("event", "world -> recorder, observers")
class Event(Message):
    """Something happened at tick k: a topology change, a fault, a rejoin, an intrusion, an injection."""

    k: int = tick()
    type: str = wf(wt.STR, "", "topology, fault, rejoined, intrusion, inject, ...")
    level: str = wf(wt.LEVEL, "", "severity")
    detail: dict[str, Any] = wf(wt.MAP, "", "event fields", required=False, default={})


def _check_inject(v: dict[str, Any]) -> None:
    """drop needs ``edge``; isolate and drop_leader need ``robot``; restore takes either or none."""
    op, edge, robot = v["op"], v.get("edge"), v.get("robot")
    if edge is not None and robot is not None:
        raise WireError("bad_type", "give edge or robot, not both")
    if op == "drop" and edge is None:
        raise WireError("missing_field", "edge")
    if op in ("isolate", "drop_leader") and robot is None:
        raise WireError("missing_field", "robot")


@message("inject", "operator -> world", validate=_check_inject)
class Inject(Message):
    """A command to take links down from the next tick: drop an edge, isolate a robot, cut its leader link."""

    cmd_id: str = wf(wt.STR, "", "the sender's id of this command")
    op: str = wf(wt.OP, "", "what to take down (restore: bring back)")
    duration: float | None = wf(wt.optional(wt.NONNEG_FLOAT), "s", "outage length (null: to the end)", keyword=True, default=None)
    edge: tuple[int, int] | None = wf(wt.optional(wt.EDGE), "", "drop: [i, j]", required=False, keyword=True, default=None)
    robot: int | None = wf(wt.optional(wt.ROBOT_ID), "", "isolate, drop_leader: robot id", required=False, keyword=True,
                           default=None)


@message("done", "world -> everyone")
class Done(Message):
    """End of the run after k ticks: the reason, the trajectory hash, the final poses."""

    k: int = tick()
    sha256: str = wf(wt.SHA256, "", "trajectory hash of ticks 0..k")
    reason: str = wf(wt.STR, "", "completed, interrupted, leader_lost, startup_timeout, ...")
    poses: tuple[tuple[float, float, float], ...] = wf(wt.rows(3), "m, m, rad", "poses at tick k", frame="world")
    leader: tuple[float, ...] = wf(wt.vec(5), "m, m, rad, m/s, rad/s", "leader at tick k", frame="world, leader body")
    code: int = wf(wt.EXIT_CODE, "", "the run's exit code as the world sees it", default=0)  # 0 ok, 3 degraded, 4 aborted, 5 interrupted


@message("report", "each process -> recorder, at its end")
class Report(Message):
    """One process's end-of-run report: what it rejected, and figures of its role."""

    role: str = wf(wt.STR, "", "the reporting process's role: world, leader, follower, record")
    id: int = wf(wt.REPORT_ID, "", "its id: the robot id of a follower, else 0")
    rejected: dict[str, int] = wf(wt.COUNTS, "", "rejected messages by reason", required=False, default={})
    extra: dict[str, Any] = wf(wt.MAP, "", "role-specific figures", required=False, default={})


@message("run_config", "orchestrator -> every role (queryable)")
class RunConfig(Message):
    """The run as the orchestrator serves it: the scenario text and the run's settings."""

    toml: str = wf(wt.SCENARIO_TEXT, "", "the scenario TOML")
    origin: str = wf(wt.STR, "", "built-in name or file path")
    record: bool = wf(wt.BOOL, "", "whether a recorder takes part", keyword=True)
    settings: dict[str, Any] = wf(wt.MAP, "", "run settings (deadline, ...)", required=False, keyword=True, default={})


clock = constructor(Clock)
control = constructor(Control)
leader = constructor(LeaderRef)
applied = constructor(Applied)
state = constructor(State)
event = constructor(Event)
inject = constructor(Inject)
done = constructor(Done)
report = constructor(Report)
run_config = constructor(RunConfig)

KINDS = frozenset(SCHEMAS)


def encoding_of(kind: str) -> str:
    """The Zenoh encoding of a message kind: msgpack, with the kind and version as schema."""
    return f"application/msgpack;chatterfree.{kind}.v{VERSION}"


# --------------------------------------------------------------------------- encode
def to_map(msg: Message) -> dict[str, Any]:
    """The msgpack map of a message: ``v``, ``kind``, then the fields in declaration order."""
    names, getter, omitted = _LAYOUT[msg.KIND]
    out: dict[str, Any] = {"v": VERSION, "kind": msg.KIND}
    out.update(zip(names, getter(msg)))
    for name in omitted:
        if out[name] is None:
            del out[name]
    return out


def encode(msg: Message) -> bytes:
    """Pack a message. Tuples become msgpack arrays; float64 is kept exactly."""
    packed: bytes = msgpack.packb(to_map(msg), use_bin_type=True, use_single_float=False)
    return packed


# --------------------------------------------------------------------------- decode
def _unpack(payload: Any, max_bytes: int) -> Any:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError("not_msgpack", f"payload is {type(payload).__name__}")
    if len(payload) > max_bytes:
        raise WireError("too_large", f"{len(payload)} > {max_bytes} bytes")
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=False)
    except Exception as exc:  # ExtraData, FormatError, StackError, UnicodeDecodeError, ...
        raise WireError("not_msgpack", type(exc).__name__) from None


def _build(kind: str, raw: dict[str, Any], ctx: Ctx) -> Message:
    cls, flds, _what = SCHEMAS[kind]
    values: dict[str, Any] = {}
    for f in flds:
        if f.name in raw:
            values[f.name] = f.check(raw[f.name], ctx)
        elif f.required:
            raise WireError("missing_field", f.name)
    validate = _VALIDATE.get(kind)
    if validate is not None:
        validate(values)
    return cls(**values)


def _head(payload: Any, ctx: Ctx) -> tuple[dict[str, Any], Any]:
    """The unpacked map of a payload of this version, and its ``kind`` (not yet checked)."""
    raw = _unpack(payload, ctx.max_bytes)
    if type(raw) is not dict:
        raise WireError("not_a_map")
    v = raw.get("v")
    if type(v) is not int or v != VERSION:
        raise WireError("bad_version", repr(v)[:40])
    return raw, raw.get("kind")


def decode(payload: bytes, cls: type[M], ctx: Ctx = NO_CTX) -> M:
    """Unpack and validate one message of type ``cls``. Raises :class:`WireError` only."""
    raw, kind = _head(payload, ctx)
    if kind != cls.KIND:
        raise WireError("wrong_kind", f"{kind!r:.40} != {cls.KIND}")
    msg = _build(cls.KIND, raw, ctx)
    if not isinstance(msg, cls):  # SCHEMAS maps each KIND to its own class
        raise WireError("wrong_kind", f"{type(msg).__name__} != {cls.__name__}")
    return msg


def decode_any(payload: bytes, ctx: Ctx = NO_CTX) -> Message:
    """Unpack and validate a message of any known kind."""
    raw, kind = _head(payload, ctx)
    if type(kind) is not str or kind not in SCHEMAS:
        raise WireError("wrong_kind", repr(kind)[:40])
    return _build(kind, raw, ctx)


# --------------------------------------------------------------------------- JSON Schema
def json_schema() -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of every message kind, generated from :data:`SCHEMAS`."""
    defs: dict[str, Any] = {}
    for kind, (cls, flds, what) in SCHEMAS.items():
        props: dict[str, Any] = {"v": {"const": VERSION}, "kind": {"const": kind}}
        for f in flds:
            prop = dict(f.schema)
            text = "; ".join(x for x in (f.what, f"unit: {f.unit}" if f.unit else "", f"frame: {f.frame}" if f.frame else "") if x)
            if text:
                prop["description"] = text
            props[f.name] = prop
        defs[kind] = {
            "title": f"chatterfree {kind} v{VERSION}",
            "description": f"{(cls.__doc__ or '').strip()} ({what})".strip(),
            "type": "object",
            "properties": props,
            "required": ["v", "kind"] + [f.name for f in flds if f.required],
        }
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"https://chatterfree.invalid/wire/v{VERSION}",
        "title": f"chatterfree wire format v{VERSION} (msgpack maps)",
        "$defs": defs,
        "oneOf": [{"$ref": f"#/$defs/{k}"} for k in SCHEMAS],
    }
