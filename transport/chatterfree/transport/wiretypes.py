"""The types of wire fields: how each is checked when decoded, converted by a constructor, and
described in JSON Schema.

Pure module (no Zenoh). A :class:`WireType` is used by the field declarations of
:mod:`chatterfree.transport.wire`; nothing else needs it. Arrays reach the checks as tuples
(the decoder unpacks with ``use_list=False``), so a checked array is kept as it came.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from itertools import chain
from typing import Any

from chatterfree.consensus.delay import MAX_DELAY_TICKS
from chatterfree.consensus.scenarioparts import MAX_TEXT_BYTES

__all__ = [
    "WireError", "Ctx", "NO_CTX", "WireType", "MAX_PAYLOAD", "PAYLOAD_BASE", "PAYLOAD_PER_ROBOT", "PAYLOAD_PER_EDGE",
    "LEVELS", "OPS", "SOURCES", "TICK", "NONNEG_INT", "FLOAT", "NONNEG_FLOAT", "STR", "BOOL", "SHA256", "LEVEL", "OP",
    "EXIT_CODE", "MAP", "COUNTS", "ROBOT_ID", "REPORT_ID", "EDGE", "DELAYS", "SOURCE_LIST", "CONTROL_TICKS", "vec", "rows",
    "flags", "optional", "plainify",
]

LEVELS = frozenset({"info", "warn", "error"})
OPS = frozenset({"drop", "isolate", "drop_leader", "restore"})
SOURCES = frozenset({"on_time", "late", "held", "stopped"})  # why the world applied a robot's control (real-time mode)
MAX_PAYLOAD = 8 << 20  # no message of a run admitted by the scenario limits comes near this
# the cap of one run's payloads: a base, plus what each robot and edge can add to a clock
PAYLOAD_BASE, PAYLOAD_PER_ROBOT, PAYLOAD_PER_EDGE = 65536, 160, 16
_HEX = frozenset("0123456789abcdef")
_MAX_DEPTH = 8
_MAX_TEXT = 1 << 16


class WireError(ValueError):
    """A payload failed validation; ``reason`` is one of ``wire.REASONS``."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


@dataclass(frozen=True)
class Ctx:
    """What a receiver knows of the run: robots N, edges E (None: unknown, not checked)."""

    robots: int | None = None
    edges: int | None = None

    @property
    def max_bytes(self) -> int:
        if self.robots is None:
            return MAX_PAYLOAD
        return min(MAX_PAYLOAD, PAYLOAD_BASE + PAYLOAD_PER_ROBOT * self.robots + PAYLOAD_PER_EDGE * (self.edges or 0))


NO_CTX = Ctx()

#: A decode check takes the unpacked value and the receiver's context, and returns the value
#: to keep or raises WireError. A conversion takes a constructor's argument and the field's
#: name, and returns the plain Python value or raises ValueError.
Check = Callable[[Any, Ctx], Any]
Convert = Callable[[Any, str], Any]


@dataclass(frozen=True)
class WireType:
    """One field type: its decode check, its constructor conversion, its JSON Schema."""

    check: Check
    convert: Convert
    schema: dict[str, Any]


# --------------------------------------------------------------------------- conversions
def _f(x: Any, name: str = "value") -> float:
    v = float(x)
    if not math.isfinite(v):
        raise ValueError(f"non-finite value {v!r}")
    return v


def _fs(xs: Iterable[Any], n: int, name: str) -> tuple[float, ...]:
    out = tuple(_f(x) for x in xs)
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


def plainify(x: Any) -> Any:
    """numpy scalars and arrays, tuples and mappings to msgpack-native values."""
    if x is None or isinstance(x, (bool, str)):
        return x
    if hasattr(x, "tolist"):
        return plainify(x.tolist())
    if isinstance(x, int):
        return int(x)
    if isinstance(x, float):
        return _f(x)
    if isinstance(x, (list, tuple)):
        return [plainify(v) for v in x]
    if isinstance(x, Mapping):
        return {str(key): plainify(v) for key, v in x.items()}
    raise ValueError(f"cannot put {type(x).__name__} on the wire")


def _member(allowed: frozenset[str]) -> Convert:
    def convert(x: Any, name: str) -> str:
        if x not in allowed:
            raise ValueError(f"{name} must be one of {sorted(allowed)}, got {x!r}")
        return str(x)
    return convert


def _int_from(lo: int) -> Convert:
    return lambda x, name: _i(x, lo, name)


def _text(x: Any, name: str) -> str:
    return str(x)


def _int_pair(x: Any) -> tuple[int, int]:
    e = tuple(_i(v, 1, "edge") for v in x)
    if len(e) != 2:
        raise ValueError("edge must be [i, j]")
    return e[0], e[1]


def _source_list(x: Iterable[str]) -> tuple[str, ...]:
    out = tuple(x)
    if not set(out) <= SOURCES:
        raise ValueError(f"source must be one of {sorted(SOURCES)}, got {sorted(set(out) - SOURCES)}")
    return out


# --------------------------------------------------------------------------- checks
def _floats(values: Iterable[Any]) -> None:
    """Every value a finite float (C-speed loops: this runs on every tick)."""
    values = tuple(values)
    if not set(map(type, values)) <= {float}:
        raise WireError("bad_type", "expected float")
    # nan and inf propagate through the sum; only an overflow of finite values needs the slow check
    if not math.isfinite(sum(map(abs, values))) and not all(map(math.isfinite, values)):
        raise WireError("non_finite")


def _float(x: Any, ctx: Ctx) -> float:
    if type(x) is not float:
        raise WireError("bad_type", "expected float")
    if not math.isfinite(x):
        raise WireError("non_finite")
    return x


def _nonneg_float(x: Any, ctx: Ctx) -> float:
    v = _float(x, ctx)
    if v < 0.0:
        raise WireError("bad_type", "duration must be >= 0")
    return v


def _nonneg(message: str) -> Check:
    def check(x: Any, ctx: Ctx) -> int:
        if type(x) is not int or x < 0:
            raise WireError("bad_type", message)
        return x
    return check


def _id_check(lo: int) -> Check:
    def check(x: Any, ctx: Ctx) -> int:
        if type(x) is not int:
            raise WireError("bad_type", "id must be int")
        if x < lo or (ctx.robots is not None and x > ctx.robots):
            raise WireError("bad_id", f"id {x} outside {lo}..{ctx.robots}")
        return x
    return check


def _string(limit: int, too_long: str) -> Check:
    def check(x: Any, ctx: Ctx) -> str:
        if type(x) is not str:
            raise WireError("bad_type", "expected str")
        if len(x) > limit:
            raise WireError("too_large", too_long)
        return x
    return check


_str = _string(_MAX_TEXT, "string too long")
#: a scenario's TOML: as long as the scenario reader admits (a 512-robot ring is 100 KB)
_scenario_text = _string(MAX_TEXT_BYTES, "scenario text too long")


def _bool(x: Any, ctx: Ctx) -> bool:
    if type(x) is not bool:
        raise WireError("bad_type", "expected bool")
    return x


def _enum(allowed: frozenset[str], message: str) -> Check:
    def check(x: Any, ctx: Ctx) -> str:
        if type(x) is not str or x not in allowed:
            raise WireError("bad_type", message)
        return x
    return check


def _sha256(x: Any, ctx: Ctx) -> str:
    if type(x) is not str or len(x) != 64 or not _HEX.issuperset(x):
        raise WireError("bad_type", "sha256 must be 64 lowercase hex chars")
    return x


def _exit_code(x: Any, ctx: Ctx) -> int:
    if type(x) is not int or x not in (0, 3, 4, 5):
        raise WireError("bad_type", "code must be 0, 3, 4 or 5")
    return x


def _plain(x: Any, depth: int) -> Any:
    """msgpack-native data (None/bool/int/finite float/str, arrays, str-keyed maps), with its
    arrays as lists again."""
    t = type(x)
    if x is None or t is bool or t is int:
        return x
    if t is str:
        if len(x) > _MAX_TEXT:
            raise WireError("too_large", "string too long")
        return x
    if t is float:
        if not math.isfinite(x):
            raise WireError("non_finite")
        return x
    if depth >= _MAX_DEPTH:
        raise WireError("bad_type", "nested too deep")
    if t is tuple:
        return [_plain(v, depth + 1) for v in x]
    if t is dict:
        for key, v in x.items():
            if type(key) is not str:
                raise WireError("bad_type", "map keys must be str")
            x[key] = _plain(v, depth + 1)
        return x
    raise WireError("bad_type", f"unsupported value {t.__name__}")


def _map(x: Any, ctx: Ctx) -> dict[str, Any]:
    if type(x) is not dict:
        raise WireError("bad_type", "expected a map")
    out: dict[str, Any] = _plain(x, 0)
    return out


def _counts(x: Any, ctx: Ctx) -> dict[str, int]:
    if type(x) is not dict:
        raise WireError("bad_type", "rejected must be a map")
    for key, v in x.items():
        if type(key) is not str or type(v) is not int or v < 0:
            raise WireError("bad_type", "rejected must map str -> int >= 0")
    return x


def _per_robot(ctx: Ctx, x: Any, what: str) -> None:
    if type(x) is not tuple:
        raise WireError("bad_type", f"{what} must be a list per robot")
    if ctx.robots is not None and len(x) != ctx.robots:
        raise WireError("bad_length", f"expected {ctx.robots} entries, got {len(x)}")


_robot_id = _id_check(1)


def _edge(x: Any, ctx: Ctx) -> tuple[int, int]:
    if type(x) is not tuple:
        raise WireError("bad_type", "edge must be [i, j]")
    if len(x) != 2:
        raise WireError("bad_length", "edge must be [i, j]")
    a, b = _robot_id(x[0], ctx), _robot_id(x[1], ctx)
    if a == b:
        raise WireError("bad_id", "edge ends must differ")
    return (a, b)


def _delays(x: Any, ctx: Ctx) -> tuple[int, ...] | None:
    """Delays in ticks, one per directed link (2E + N when the run's size is known)."""
    if x is None:
        return None
    if type(x) is not tuple:
        raise WireError("bad_type", "delays must be a list of int")
    if not set(map(type, x)) <= {int}:
        raise WireError("bad_type", "delays must be ints")
    if ctx.robots is not None and ctx.edges is not None and len(x) != 2 * ctx.edges + ctx.robots:
        raise WireError("bad_length", f"expected {2 * ctx.edges + ctx.robots} delays")
    if x and not 0 <= min(x) <= max(x) <= MAX_DELAY_TICKS:
        raise WireError("bad_type", f"delays must be in 0..{MAX_DELAY_TICKS}")
    return x


def _sources(x: Any, ctx: Ctx) -> Any:
    if x is None:
        return None
    _per_robot(ctx, x, "source")
    if not all(type(v) is str and v in SOURCES for v in x):
        raise WireError("bad_type", "source must be on_time|late|held|stopped")
    return x


def _control_ticks(x: Any, ctx: Ctx) -> Any:
    if x is None:
        return None
    _per_robot(ctx, x, "control_tick")
    if not all(v is None or (type(v) is int and v >= 0) for v in x):
        raise WireError("bad_type", "control_tick must be int >= 0 or null")
    return x


# --------------------------------------------------------------------------- types
def _arr(items: dict[str, Any], n: int | None = None, what: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {"type": "array", "items": items}
    if n is not None:
        out["minItems"] = out["maxItems"] = n
    if what:
        out["description"] = what
    return out


_NUM = {"type": "number"}


def vec(n: int) -> WireType:
    """A list of exactly ``n`` finite floats."""
    def check(x: Any, ctx: Ctx) -> tuple[float, ...]:
        if type(x) is not tuple:
            raise WireError("bad_type", "expected list")
        if len(x) != n:
            raise WireError("bad_length", f"expected {n} items")
        _floats(x)
        return x
    return WireType(check, lambda x, name: _fs(x, n, name), _arr(_NUM, n))


def rows(width: int, *, optional_rows: bool = False) -> WireType:
    """A list with one row of ``width`` floats per robot (``None`` rows where ``optional_rows``)."""
    def check(x: Any, ctx: Ctx) -> tuple[Any, ...]:
        if type(x) is not tuple:
            raise WireError("bad_type", "expected a list per robot")
        if ctx.robots is not None and len(x) != ctx.robots:
            raise WireError("bad_length", f"expected {ctx.robots} entries, got {len(x)}")
        present = tuple(r for r in x if r is not None) if optional_rows and None in x else x
        if not set(map(type, present)) <= {tuple}:
            raise WireError("bad_type", "expected a list per robot")
        if present and set(map(len, present)) != {width}:
            raise WireError("bad_length", f"expected {width} values per robot")
        _floats(chain.from_iterable(present))
        return x

    def convert(x: Any, name: str) -> tuple[Any, ...]:
        return tuple(None if optional_rows and r is None else _fs(r, width, name) for r in x)

    row = vec(width).schema
    return WireType(check, convert, _arr({**row, "type": ["array", "null"]} if optional_rows else row))


def flags(count: Callable[[Ctx], int | None], what: str) -> WireType:
    """A list of bools, ``count(ctx)`` of them when the run's size is known."""
    def check(x: Any, ctx: Ctx) -> tuple[bool, ...]:
        if type(x) is not tuple:
            raise WireError("bad_type", "expected list of bool")
        if not set(map(type, x)) <= {bool}:
            raise WireError("bad_type", "expected bool")
        n = count(ctx)
        if n is not None and len(x) != n:
            raise WireError("bad_length", f"expected {n} flags")
        return x
    return WireType(check, lambda x, name: tuple(bool(b) for b in x), _arr({"type": "boolean"}, what=what))


def optional(t: WireType) -> WireType:
    """``t`` or null."""
    check, convert = t.check, t.convert
    kind = t.schema["type"]
    return WireType(lambda x, ctx: None if x is None else check(x, ctx),
                    lambda x, name: None if x is None else convert(x, name),
                    {**t.schema, "type": [kind, "null"]})


TICK = WireType(_nonneg("k must be int >= 0"), _int_from(0), {"type": "integer", "minimum": 0})
NONNEG_INT = WireType(_nonneg("expected int >= 0"), _int_from(0), {"type": "integer", "minimum": 0})
FLOAT = WireType(_float, _f, _NUM)
NONNEG_FLOAT = WireType(_nonneg_float, _f, {"type": "number", "minimum": 0})
STR = WireType(_str, _text, {"type": "string"})
SCENARIO_TEXT = WireType(_scenario_text, _text, {"type": "string"})
BOOL = WireType(_bool, lambda x, name: bool(x), {"type": "boolean"})
SHA256 = WireType(_sha256, _text, {"type": "string", "pattern": "^[0-9a-f]{64}$"})
LEVEL = WireType(_enum(LEVELS, "level must be info|warn|error"), _member(LEVELS), {"enum": sorted(LEVELS)})
OP = WireType(_enum(OPS, "op must be drop|isolate|drop_leader|restore"), _member(OPS), {"enum": sorted(OPS)})
EXIT_CODE = WireType(_exit_code, lambda x, name: int(x), {"enum": [0, 3, 4, 5]})
MAP = WireType(_map, lambda x, name: plainify(dict(x or {})), {"type": "object"})
COUNTS = WireType(_counts, lambda x, name: {str(r): _i(c, 0, "count") for r, c in (x or {}).items()}, {"type": "object"})
ROBOT_ID = WireType(_robot_id, _int_from(1), {"type": "integer", "minimum": 1})
REPORT_ID = WireType(_id_check(0), _int_from(0), {"type": "integer", "minimum": 0})
EDGE = WireType(_edge, lambda x, name: _int_pair(x), {"type": "array", "items": {"type": "integer", "minimum": 1},
                                                        "minItems": 2, "maxItems": 2})
DELAYS = WireType(_delays, lambda x, name: None if x is None else tuple(_i(d, 0, "delay") for d in x),
                  _arr({"type": "integer", "minimum": 0, "maximum": MAX_DELAY_TICKS},
                       what="2E + N: for edge e = (a, b) of the edge list, a <- b at 2e and b <- a at 2e + 1; "
                            "then r <- 0 (the leader link) at 2E + r - 1"))
SOURCE_LIST = WireType(_sources, lambda x, name: None if x is None else _source_list(x), _arr({"enum": sorted(SOURCES)}))
CONTROL_TICKS = WireType(_control_ticks,
                         lambda x, name: None if x is None else tuple(None if t is None else _i(t, 0, name) for t in x),
                         _arr({"type": ["integer", "null"]}))
