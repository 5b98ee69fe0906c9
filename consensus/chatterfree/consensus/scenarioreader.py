"""Typed, validating access to the tables of a scenario's TOML, with errors that name the key.

A :class:`Reader` wraps one table: every getter checks type, finiteness and size
(:data:`~.scenarioparts.MAX_MAGNITUDE`) and records the key as used, so that :meth:`Reader.done`
can refuse the first key nobody asked for, with the closest known one as a hint.
"""

from __future__ import annotations

import difflib
import math
from types import EllipsisType
from typing import Any, Literal, overload

from .scenarioparts import MAX_MAGNITUDE, ScenarioError


class Reader:
    """Typed access to a TOML table that records which keys were used."""

    def __init__(self, data: dict[str, Any], where: str, src: str) -> None:
        if not isinstance(data, dict):
            raise ScenarioError(f"{src}: {where or 'top level'}: expected a table, got {type(data).__name__}")
        self.data = data
        self.where = where
        self.src = src
        self.used: set[str] = set()

    def full_key(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def fail(self, key: str, expected: str, got: Any = None) -> ScenarioError:
        shown = repr(got)
        tail = "" if got is None else f", got {shown if len(shown) <= 80 else shown[:77] + '...'}"
        return ScenarioError(f"{self.src}: {self.full_key(key)}: expected {expected}{tail}")

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                close = difflib.get_close_matches(key, [str(k) for k in self.data if k not in self.used], n=1)
                hint = f"; is {close[0]!r} a misspelling of it?" if close else ""
                raise ScenarioError(f"{self.src}: {self.full_key(key)}: missing (required{hint})")
            return default
        return self.data[key]

    @overload
    def number(self, key: str, default: None, *, positive: bool = False, nonneg: bool = False) -> float | None: ...

    @overload
    def number(self, key: str, default: float | EllipsisType = ..., *, positive: bool = False, nonneg: bool = False) -> float: ...

    def number(self, key: str, default: float | EllipsisType | None = ..., *, positive: bool = False, nonneg: bool = False) -> float | None:
        """The number at ``key`` as a float, ``default`` if absent (``...``: required); None only for a None default."""
        v = self.raw(key, default)
        if v is None:
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(key, "a number", v)
        v = float(v)
        if not math.isfinite(v) or abs(v) > MAX_MAGNITUDE:
            raise self.fail(key, f"a finite number of magnitude at most {MAX_MAGNITUDE:g}", v)
        if positive and not v > 0:
            raise self.fail(key, "a number > 0", v)
        if nonneg and v < 0:
            raise self.fail(key, "a number >= 0", v)
        return v

    def integer(self, key: str, default: Any = ...) -> int:
        v = self.raw(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(key, "an integer", v)
        return v

    def string(self, key: str, default: Any = ..., *, choices: tuple[str, ...] | None = None) -> str:
        v = self.raw(key, default)
        if not isinstance(v, str):
            raise self.fail(key, "a string", v)
        if choices is not None and v not in choices:
            raise self.fail(key, "one of " + ", ".join(repr(c) for c in choices), v)
        return v

    def boolean(self, key: str, default: Any = ...) -> bool:
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise self.fail(key, "true or false", v)
        return v

    @overload
    def vector(self, key: str, length: Literal[2], default: Any = ...) -> tuple[float, float]: ...

    @overload
    def vector(self, key: str, length: Literal[3], default: Any = ...) -> tuple[float, float, float]: ...

    @overload
    def vector(self, key: str, length: int | None, default: Any = ...) -> tuple[float, ...]: ...

    def vector(self, key: str, length: int | None, default: Any = ...) -> tuple[float, ...]:
        """A list of ``length`` finite numbers (any length for None) as a tuple of floats."""
        v = self.raw(key, default)
        if not isinstance(v, list) or (length is not None and len(v) != length):
            what = f"a list of {length} numbers" if length else "a list of numbers"
            raise self.fail(key, what, v)
        out = []
        for x in v:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(float(x)) or abs(float(x)) > MAX_MAGNITUDE:
                what = f"a list of {length} finite numbers" if length else "finite numbers"
                raise self.fail(key, f"{what} of magnitude at most {MAX_MAGNITUDE:g}", v)
            out.append(float(x))
        return tuple(out)

    def table(self, key: str, required: bool = False) -> Reader:
        v = self.raw(key, ... if required else {})
        if not isinstance(v, dict):
            raise self.fail(key, "a table", v)
        return Reader(v, self.full_key(key), self.src)

    def tables(self, key: str, required: bool = False) -> list[Reader]:
        v = self.raw(key, ... if required else [])
        if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
            raise self.fail(key, "an array of tables", v)
        return [Reader(x, f"{self.full_key(key)}[{i}]", self.src) for i, x in enumerate(v)]

    def done(self) -> None:
        """Refuse the first key no reader asked for, suggesting the closest one that was."""
        extra = sorted(set(self.data) - self.used)
        if extra:
            raise ScenarioError(f"{self.src}: {self.full_key(extra[0])}: unknown key{suggest(extra[0], self.used)}")


def suggest(key: str, known: Any) -> str:
    """`` (did you mean 'dt'?)`` for the closest of ``known`` (difflib), or ``""``."""
    close = difflib.get_close_matches(key, sorted(set(known)), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""
