"""The grid of ``chatterfree sweep``: ``--set KEY=VALUES`` parsed, and every run of the grid x seeds planned.

Every VALUES item is a TOML value (a bare word is a string); ``start:stop:count`` is a range
with both ends. :func:`plan_runs` makes each run's scenario with
:func:`~chatterfree.consensus.scenario.with_changes` and loads it (and, for the vectorised
engine, checks it) before anything runs: one bad value refuses the whole sweep (exit 2).
"""

from __future__ import annotations

import hashlib
import itertools
import math
import re
import tomllib
from dataclasses import dataclass
from typing import Any

from chatterfree.runtime.exits import UsageError

MAX_RUNS = 100_000
MAX_VALUES = 10_000
MAX_SET_TEXT = 100_000


@dataclass(frozen=True)
class Sweep:
    key: str
    values: tuple[Any, ...]


def _toml_value(item: str) -> Any:
    """One VALUES item as a TOML value (0.5, 3, true, "x", [1, 2]); a bare word is a string."""
    try:
        return tomllib.loads(f"v = {item}")["v"]
    except tomllib.TOMLDecodeError:
        if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.+-]*", item):
            return item
        raise UsageError(f"value {item!r} is neither a TOML value nor a bare word") from None


def _split_top(text: str) -> list[str]:
    """Split at commas outside brackets and quotes."""
    parts: list[str] = []
    cur: list[str] = []
    depth, quote = 0, ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur).strip())
    return parts


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def parse_set(text: str) -> Sweep:
    """``KEY=VALUES`` with VALUES a comma list or ``start:stop:count`` (count values, ends included)."""
    from chatterfree.consensus.scenario import ScenarioError, parse_key

    if len(text) > MAX_SET_TEXT or "=" not in text:
        raise UsageError(f"--set {text[:80]!r}: expected KEY=VALUES, e.g. law.gamma=0.3,0.5 or topology.loss.p=0:0.6:13")
    key, _, spec = text.partition("=")
    key, spec = key.strip(), spec.strip()
    try:
        parse_key(key)
    except ScenarioError as exc:
        raise UsageError(f"--set {text}: {exc}") from None
    m = re.fullmatch(rf"({_NUM}):({_NUM}):(\d+)", spec)
    if m:
        start, stop, count = m.group(1), m.group(2), int(m.group(3))
        if not 1 <= count <= MAX_VALUES:
            raise UsageError(f"--set {key}: count {count}: expected 1..{MAX_VALUES}")
        ints = all(re.fullmatch(r"[-+]?\d+", s) for s in (start, stop))
        a, b = float(start), float(stop)
        if count == 1:
            vals: list[Any] = [int(start) if ints else a]
        else:
            step = (b - a) / (count - 1)
            vals = [float(f"{a + i * step:.12g}") for i in range(count)]  # 12 digits: 0.15, not 0.15000000000000002
            if ints and all(v == int(v) for v in vals):
                vals = [int(v) for v in vals]
    else:
        items = _split_top(spec)
        if not spec or any(not it for it in items):
            raise UsageError(f"--set {key}: empty value in {spec!r}")
        if len(items) > MAX_VALUES:
            raise UsageError(f"--set {key}: {len(items)} values: at most {MAX_VALUES}")
        vals = [_toml_value(it) for it in items]
    return Sweep(key, tuple(vals))


Params = tuple[tuple[str, Any], ...]  # (key, value) of the point, in the order of the --set options


@dataclass(frozen=True)
class Run:
    """One run of the sweep: its index, its grid point, the point's values, its seed and its scenario's text."""

    index: int
    point: int
    params: Params
    seed: int
    text: str

    @property
    def run_id(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()[:16]


def plan_runs(base_text: str, origin: str, sweeps: list[Sweep], seeds: int | None, engine: str) -> list[Run]:
    """Every run of the grid x seeds, each scenario loaded (and checked for the engine).

    Raises UsageError naming the key and value of the first point the loader refuses.
    """
    from chatterfree.consensus.scenario import ScenarioError, parse_scenario, with_changes

    keys = [s.key for s in sweeps]
    if len(set(keys)) != len(keys):
        raise UsageError(f"--set: key {next(k for k in keys if keys.count(k) > 1)!r} is given twice")
    if seeds is not None and "seed" in keys:
        raise UsageError("--seeds N and --set seed=... both choose the seed: use one")
    base = parse_scenario(base_text, origin)
    seed_list = [base.seed + i for i in range(seeds)] if seeds else [None]
    total = math.prod(len(s.values) for s in sweeps) * len(seed_list)
    if total > MAX_RUNS:
        raise UsageError(f"{total} runs: a sweep is at most {MAX_RUNS} runs")
    runs: list[Run] = []
    for point, combo in enumerate(itertools.product(*(s.values for s in sweeps))):
        params = dict(zip(keys, combo))
        for seed in seed_list:
            changes = dict(params) if seed is None else {**params, "seed": seed}
            try:
                sc = with_changes(base_text, changes, origin)
            except ScenarioError as exc:
                raise UsageError(_blame(base_text, origin, changes, exc)) from None
            if engine == "vectorized" and seed == seed_list[0]:
                from chatterfree.consensus.vectorized import unsupported_reasons

                why = unsupported_reasons(sc)
                if why:
                    raise UsageError(f"--engine vectorized cannot run the point {_fmt_params(params)} exactly: {'; '.join(why)}"
                                     " (use --engine inproc)")
            runs.append(Run(len(runs), point, tuple(params.items()), sc.seed, sc.source))
    return runs


def _blame(base_text: str, origin: str, changes: dict[str, Any], exc: Exception) -> str:
    """The loader's message, led by the one --set value it refuses on its own (if any)."""
    from chatterfree.consensus.scenario import ScenarioError, with_changes

    for key, value in changes.items():
        try:
            with_changes(base_text, {key: value}, origin)
        except ScenarioError as alone:
            return f"--set {key}: value {value!r} is refused: {alone}"
    return f"the point {_fmt_params(changes)} is refused: {exc}"


def _fmt_params(params: dict[str, Any]) -> str:
    return ", ".join(f"{k} = {v!r}" for k, v in params.items())
