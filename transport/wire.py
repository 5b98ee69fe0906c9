"""Wire format of chatterfree: msgpack maps with schema version ``"v": 1``.

Pure module (no Zenoh). ``encode`` packs a message dict; ``decode`` unpacks
and validates it strictly, raising :class:`WireError` whose ``reason`` is one
of :data:`REASONS`.  The ``*_msg`` constructors build valid messages from
numpy or Python numbers (converted to plain ``float``/``int``).

Domain rules worth knowing:

* float fields must be Python ``float`` (msgpack float64) and finite; an int
  where a float is expected is ``bad_type`` (constructors convert for you);
* int fields (``k``, ``id``, edge ends) must be ``int`` and not ``bool``;
* a value of the right type outside its domain (negative ``k``, unknown
  ``level``/``op``, negative ``duration``, malformed ``sha256``) is
  ``bad_type``; an id outside ``1..robots`` is ``bad_id``;
* unknown extra fields are ignored (forward compatible within ``v: 1``).

Tick filtering (stale/future ``k``) is the caller's business.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import msgpack

__all__ = [
    "VERSION", "KINDS", "REASONS", "LEVELS", "OPS", "WireError",
    "encode", "decode",
    "clock_msg", "state_msg", "leader_msg", "feedforward_msg", "control_msg", "share_msg",
    "applied_msg",
    "event_msg", "inject_msg", "done_msg", "report_msg",
]

VERSION = 1
KINDS = frozenset(
    {"clock", "state", "leader", "feedforward", "control", "share", "applied", "event", "inject",
     "done", "report"}
)
REASONS = frozenset({
    "too_large", "not_msgpack", "not_a_map", "bad_version", "wrong_kind",
    "missing_field", "bad_type", "non_finite", "bad_id", "bad_length",
})
LEVELS = frozenset({"info", "warn", "error"})
OPS = frozenset({"drop", "isolate", "drop_leader", "restore"})
_HEX = frozenset("0123456789abcdef")
_MAX_DEPTH = 8


class WireError(ValueError):
    """A payload failed validation; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


# --------------------------------------------------------------------------- encode

def encode(msg: Mapping[str, Any]) -> bytes:
    """Pack a message dict (float64 kept exactly, bin type for bytes)."""
    return msgpack.packb(msg, use_bin_type=True, use_single_float=False)


# --------------------------------------------------------------------------- checkers
# Each checker returns the (possibly unchanged) value or raises WireError.
# ``ctx`` carries ``robots`` and ``edges`` (either may be None).

_Check = Callable[[Any, dict], Any]


def _float(x: Any, ctx: dict) -> float:
    if type(x) is not float:
        raise WireError("bad_type", "expected float")
    if not math.isfinite(x):
        raise WireError("non_finite")
    return x


def _vec(n: int) -> _Check:
    def check(x: Any, ctx: dict) -> list:
        if type(x) is not list:
            raise WireError("bad_type", "expected list")
        if len(x) != n:
            raise WireError("bad_length", f"expected {n} items")
        for v in x:
            if type(v) is not float:
                raise WireError("bad_type", "expected float")
            if not math.isfinite(v):
                raise WireError("non_finite")
        return x
    return check


def _tick(x: Any, ctx: dict) -> int:
    if type(x) is not int or x < 0:
        raise WireError("bad_type", "k must be int >= 0")
    return x


def _robot_id(x: Any, ctx: dict) -> int:
    if type(x) is not int:
        raise WireError("bad_type", "id must be int")
    robots = ctx["robots"]
    if x < 1 or (robots is not None and x > robots):
        raise WireError("bad_id", f"id {x} outside 1..{robots}")
    return x


def _report_id(x: Any, ctx: dict) -> int:
    if type(x) is not int:
        raise WireError("bad_type", "id must be int")
    robots = ctx["robots"]
    if x < 0 or (robots is not None and x > robots):
        raise WireError("bad_id", f"id {x} outside 0..{robots}")
    return x


def _str(x: Any, ctx: dict) -> str:
    if type(x) is not str:
        raise WireError("bad_type", "expected str")
    return x


def _level(x: Any, ctx: dict) -> str:
    if type(x) is not str or x not in LEVELS:
        raise WireError("bad_type", "level must be info|warn|error")
    return x


def _sha256(x: Any, ctx: dict) -> str:
    if type(x) is not str or len(x) != 64 or not _HEX.issuperset(x):
        raise WireError("bad_type", "sha256 must be 64 lowercase hex chars")
    return x


def _bools(count_key: str | None) -> _Check:
    def check(x: Any, ctx: dict) -> list:
        if type(x) is not list:
            raise WireError("bad_type", "expected list of bool")
        for v in x:
            if type(v) is not bool:
                raise WireError("bad_type", "expected bool")
        n = ctx[count_key] if count_key else None
        if n is not None and len(x) != n:
            raise WireError("bad_length", f"expected {n} flags")
        return x
    return check


def _plain(x: Any, depth: int) -> None:
    """Accept msgpack-native data: None/bool/int/finite float/str, lists, str-keyed maps."""
    t = type(x)
    if x is None or t is bool or t is int or t is str:
        return
    if t is float:
        if not math.isfinite(x):
            raise WireError("non_finite")
        return
    if depth >= _MAX_DEPTH:
        raise WireError("bad_type", "nested too deep")
    if t is list:
        for v in x:
            _plain(v, depth + 1)
        return
    if t is dict:
        for key, v in x.items():
            if type(key) is not str:
                raise WireError("bad_type", "map keys must be str")
            _plain(v, depth + 1)
        return
    raise WireError("bad_type", f"unsupported value {t.__name__}")


def _detail(x: Any, ctx: dict) -> dict:
    """str -> scalar, str, a list of scalars, or a list of such lists (e.g. edges [[i, j], ...])."""
    if type(x) is not dict:
        raise WireError("bad_type", "detail must be a map")
    for key, v in x.items():
        if type(key) is not str:
            raise WireError("bad_type", "detail keys must be str")
        if type(v) is list:
            for item in v:
                if type(item) is dict:
                    raise WireError("bad_type", "detail lists must not hold maps")
                if type(item) is list:
                    for sub in item:
                        if type(sub) in (list, dict):
                            raise WireError("bad_type", "detail lists nest at most two deep")
                        _plain(sub, 2)
                else:
                    _plain(item, 1)
        elif type(v) is dict:
            raise WireError("bad_type", "detail values must not be maps")
        else:
            _plain(v, 1)
    return x


def _extra(x: Any, ctx: dict) -> dict:
    if type(x) is not dict:
        raise WireError("bad_type", "extra must be a map")
    _plain(x, 0)
    return x


def _counts(x: Any, ctx: dict) -> dict:
    if type(x) is not dict:
        raise WireError("bad_type", "rejected must be a map")
    for key, v in x.items():
        if type(key) is not str or type(v) is not int or v < 0:
            raise WireError("bad_type", "rejected must map str -> int >= 0")
    return x


def _segment(x: Any, ctx: dict) -> int:
    if type(x) is not int:
        raise WireError("bad_type", "segment must be an int")
    if x < 0:
        raise WireError("bad_type", "segment must be >= 0")
    return x


def _per_robot_u(optional: bool) -> _Check:
    """A list with one [v, omega] per robot (None allowed where ``optional``)."""
    vec2 = _vec(2)

    def check(x: Any, ctx: dict) -> list:
        if type(x) is not list:
            raise WireError("bad_type", "expected a list per robot")
        n = ctx.get("robots")
        if n is not None and len(x) != n:
            raise WireError("bad_length", f"expected {n} entries, got {len(x)}")
        for u in x:
            if u is None and optional:
                continue
            vec2(u, ctx)
        return x

    return check


# --------------------------------------------------------------------------- schemas

_SCHEMAS: dict[str, tuple[tuple[str, _Check], ...]] = {
    "clock": (("k", _tick), ("t", _float), ("segment", _segment), ("edges_up", _bools("edges")),
              ("pins_up", _bools("robots")), ("alive", _bools("robots"))),
    "state": (("k", _tick), ("id", _robot_id), ("pose", _vec(3))),
    "leader": (("k", _tick), ("pose", _vec(3)), ("vel", _vec(2)), ("u0", _vec(2))),
    "feedforward": (("k", _tick), ("u0", _vec(2))),
    "control": (("k", _tick), ("id", _robot_id), ("u", _vec(2))),
    "applied": (("k", _tick), ("u", _per_robot_u(False)), ("cmd", _per_robot_u(True))),
    "share": (("k", _tick), ("id", _robot_id), ("u0_hat", _vec(2))),
    "event": (("k", _tick), ("type", _str), ("level", _level), ("detail", _detail)),
    "inject": (("cmd_id", _str), ("op", _str)),  # target fields checked by _check_inject
    "done": (("k", _tick), ("sha256", _sha256), ("reason", _str)),
    "report": (("role", _str), ("id", _report_id), ("rejected", _counts), ("extra", _extra)),
}


def _check_inject(msg: dict, ctx: dict) -> None:
    """drop needs ``edge``; isolate needs ``robot``; restore takes one, or none (= all)."""
    op = msg["op"]
    if op not in OPS:
        raise WireError("bad_type", "op must be drop|isolate|drop_leader|restore")
    has_edge, has_robot = "edge" in msg, "robot" in msg
    if has_edge and has_robot:
        raise WireError("bad_type", "give edge or robot, not both")
    if op == "drop" and not has_edge:
        raise WireError("missing_field", "edge")
    if op in ("isolate", "drop_leader") and not has_robot:
        raise WireError("missing_field", "robot")
    if has_edge:
        edge = msg["edge"]
        if type(edge) is not list:
            raise WireError("bad_type", "edge must be [i, j]")
        if len(edge) != 2:
            raise WireError("bad_length", "edge must be [i, j]")
        _robot_id(edge[0], ctx)
        _robot_id(edge[1], ctx)
        if edge[0] == edge[1]:
            raise WireError("bad_id", "edge ends must differ")
    if has_robot:
        _robot_id(msg["robot"], ctx)
    if "duration" not in msg:
        raise WireError("missing_field", "duration")
    duration = msg["duration"]
    if duration is not None:
        _float(duration, ctx)
        if duration < 0.0:
            raise WireError("bad_type", "duration must be >= 0")


# --------------------------------------------------------------------------- decode

def _unpack(payload: Any, max_bytes: int) -> Any:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError("not_msgpack", f"payload is {type(payload).__name__}")
    if len(payload) > max_bytes:
        raise WireError("too_large", f"{len(payload)} > {max_bytes} bytes")
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # ExtraData, FormatError, StackError, UnicodeDecodeError, ...
        raise WireError("not_msgpack", type(exc).__name__) from None


def decode(
    payload: bytes,
    expect_kind: str | None,
    *,
    robots: int | None = None,
    edges: int | None = None,
    max_bytes: int = 1 << 20,
) -> dict:
    """Unpack and validate one message of ``expect_kind`` (``None``: any known kind).

    ``robots`` bounds ids (``1..robots``) and fixes the length of per-robot flag
    lists; ``edges`` fixes the length of ``clock.edges_up``.  Raises
    :class:`WireError` only.
    """
    if expect_kind is not None and expect_kind not in _SCHEMAS:
        raise ValueError(f"unknown expect_kind {expect_kind!r}")
    msg = _unpack(payload, max_bytes)
    if type(msg) is not dict:
        raise WireError("not_a_map")
    v = msg.get("v")
    if type(v) is not int or v != VERSION:
        raise WireError("bad_version", repr(v)[:40])
    kind = msg.get("kind")
    if expect_kind is None:
        if type(kind) is not str or kind not in _SCHEMAS:
            raise WireError("wrong_kind", repr(kind)[:40])
    elif kind != expect_kind:
        raise WireError("wrong_kind", f"{kind!r:.40} != {expect_kind}")
    ctx = {"robots": robots, "edges": edges}
    for name, check in _SCHEMAS[kind]:
        if name not in msg:
            raise WireError("missing_field", name)
        check(msg[name], ctx)
    if kind == "inject":
        _check_inject(msg, ctx)
    return msg


# --------------------------------------------------------------------------- constructors

def _f(x: Any) -> float:
    v = float(x)
    if not math.isfinite(v):
        raise ValueError(f"non-finite value {v!r}")
    return v


def _fs(xs: Iterable[Any], n: int, name: str) -> list[float]:
    out = [_f(x) for x in xs]
    if len(out) != n:
        raise ValueError(f"{name} needs {n} values, got {len(out)}")
    return out


def _i(x: Any, lo: int, name: str) -> int:
    if isinstance(x, bool):
        raise ValueError(f"{name} must be an int, not bool")
    v = int(x)
    if v != x or v < lo:
        raise ValueError(f"{name} must be an int >= {lo}, got {x!r}")
    return v


def clock_msg(k: int, t: float, edges_up: Iterable[Any], pins_up: Iterable[Any],
              alive: Iterable[Any], segment: int = 0) -> dict:
    """World clock for tick ``k``: topology segment and link/pin/liveness flags in force."""
    return {"v": VERSION, "kind": "clock", "k": _i(k, 0, "k"), "t": _f(t),
            "segment": _i(segment, 0, "segment"),
            "edges_up": [bool(b) for b in edges_up], "pins_up": [bool(b) for b in pins_up],
            "alive": [bool(b) for b in alive]}


def feedforward_msg(k: int, u0: Iterable[Any]) -> dict:
    """The leader's velocity u_0 in consensus coordinates, broadcast to every follower (eq. 29)."""
    return {"v": VERSION, "kind": "feedforward", "k": _i(k, 0, "k"), "u0": _fs(u0, 2, "u0")}


def applied_msg(k: int, applied: Iterable[Iterable[Any]], commanded: Iterable[Any]) -> dict:
    """What the world integrated over tick ``k`` (after faults and limits), and what each
    follower commanded (None where its control was missing)."""
    return {"v": VERSION, "kind": "applied", "k": _i(k, 0, "k"),
            "u": [_fs(u, 2, "u") for u in applied],
            "cmd": [None if c is None else _fs(c, 2, "cmd") for c in commanded]}


def state_msg(k: int, id: int, pose: Iterable[Any]) -> dict:
    """Pose ``[x, y, theta]`` of robot ``id`` at tick ``k``."""
    return {"v": VERSION, "kind": "state", "k": _i(k, 0, "k"), "id": _i(id, 1, "id"),
            "pose": _fs(pose, 3, "pose")}


def leader_msg(k: int, pose: Iterable[Any], vel: Iterable[Any], u0: Iterable[Any]) -> dict:
    """Virtual leader pose, velocity and feed-forward ``u0`` at tick ``k``."""
    return {"v": VERSION, "kind": "leader", "k": _i(k, 0, "k"), "pose": _fs(pose, 3, "pose"),
            "vel": _fs(vel, 2, "vel"), "u0": _fs(u0, 2, "u0")}


def control_msg(k: int, id: int, u: Iterable[Any]) -> dict:
    """Control input ``[v, omega]`` of robot ``id`` for tick ``k``."""
    return {"v": VERSION, "kind": "control", "k": _i(k, 0, "k"), "id": _i(id, 1, "id"),
            "u": _fs(u, 2, "u")}


def share_msg(k: int, id: int, u0_hat: Iterable[Any]) -> dict:
    """Follower ``id``'s estimate of the leader feed-forward at tick ``k``."""
    return {"v": VERSION, "kind": "share", "k": _i(k, 0, "k"), "id": _i(id, 1, "id"),
            "u0_hat": _fs(u0_hat, 2, "u0_hat")}


def _plainify(x: Any) -> Any:
    """numpy scalars/arrays and tuples to msgpack-native values."""
    if x is None or isinstance(x, (bool, str)):
        return x
    if hasattr(x, "tolist"):  # numpy scalar or array
        return _plainify(x.tolist())
    if isinstance(x, int):
        return int(x)
    if isinstance(x, float):
        return _f(x)
    if isinstance(x, (list, tuple)):
        return [_plainify(v) for v in x]
    if isinstance(x, Mapping):
        return {str(key): _plainify(v) for key, v in x.items()}
    raise ValueError(f"cannot put {type(x).__name__} on the wire")


def event_msg(k: int, type: str, level: str, detail: Mapping[str, Any] | None = None) -> dict:
    """World event at tick ``k``; ``detail`` values are scalars, str or flat lists."""
    if level not in LEVELS:
        raise ValueError(f"level must be one of {sorted(LEVELS)}, got {level!r}")
    return {"v": VERSION, "kind": "event", "k": _i(k, 0, "k"), "type": str(type),
            "level": level, "detail": _plainify(dict(detail or {}))}


def inject_msg(cmd_id: str, op: str, *, edge: Iterable[Any] | None = None,
               robot: int | None = None, duration: float | None = None) -> dict:
    """Fault injection command (drop an edge, isolate a robot, restore)."""
    if op not in OPS:
        raise ValueError(f"op must be one of {sorted(OPS)}, got {op!r}")
    msg: dict[str, Any] = {"v": VERSION, "kind": "inject", "cmd_id": str(cmd_id), "op": op,
                           "duration": None if duration is None else _f(duration)}
    if edge is not None:
        msg["edge"] = [_i(e, 1, "edge") for e in edge]
    if robot is not None:
        msg["robot"] = _i(robot, 1, "robot")
    return msg


def done_msg(k: int, sha256: str, reason: str) -> dict:
    """End of run after ``k`` ticks with the final-state hash."""
    return {"v": VERSION, "kind": "done", "k": _i(k, 0, "k"), "sha256": str(sha256),
            "reason": str(reason)}


def report_msg(role: str, id: int, rejected: Mapping[str, int] | None = None,
               extra: Mapping[str, Any] | None = None) -> dict:
    """Per-process end-of-run report (``id`` 0 for singleton roles)."""
    return {"v": VERSION, "kind": "report", "role": str(role), "id": _i(id, 0, "id"),
            "rejected": {str(r): _i(c, 0, "count") for r, c in (rejected or {}).items()},
            "extra": _plainify(dict(extra or {}))}
