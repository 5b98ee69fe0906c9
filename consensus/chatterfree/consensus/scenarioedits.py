"""Changing a scenario by dotted key (``law.gamma``, ``robots[2].pin``): edit its TOML data, write it back.

:func:`edited_text` applies ``{dotted key: value}`` to a scenario's TOML text and writes the
result with :func:`~.scenariobuild.scenario_text`; :func:`~chatterfree.consensus.scenario.with_changes`
parses that text, so a changed value is validated exactly like one in a file.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from .scenariobuild import scenario_text
from .scenarioparse import toml_table
from .scenarioparts import ScenarioError

_KEY_PART = re.compile(r"^([A-Za-z0-9_-]+)((?:\[\d+\])*)$")
MAX_CHANGES = 256


def parse_key(key: str) -> list[str | int]:
    """``"robots[2].pin"`` -> ["robots", 2, "pin"]; ScenarioError naming the key if malformed."""
    if not isinstance(key, str) or not key or len(key) > 200:
        raise ScenarioError(f"key {key!r}: expected a dotted scenario key such as law.gamma or robots[0].pin")
    path: list[str | int] = []
    for part in key.split("."):
        m = _KEY_PART.match(part)
        if m is None:
            raise ScenarioError(f"key {key!r}: expected a dotted scenario key such as law.gamma or robots[0].pin")
        path.append(m.group(1))
        path.extend(int(i) for i in re.findall(r"\[(\d+)\]", m.group(2)))
    return path


def set_key(data: dict[str, Any], key: str, value: Any) -> None:
    node: Any = data
    path = parse_key(key)
    for depth, part in enumerate(path[:-1]):
        where = key_text(path[: depth + 1])
        nxt = path[depth + 1]
        if isinstance(part, int):
            if not isinstance(node, list) or part >= len(node):
                size = len(node) if isinstance(node, list) else 0
                raise ScenarioError(f"key {key!r}: {where} does not exist (the array has {size} entries)")
            node = node[part]
        else:
            if not isinstance(node, dict):
                raise ScenarioError(f"key {key!r}: {key_text(path[:depth])} is not a table")
            if part not in node:
                if isinstance(nxt, int):
                    raise ScenarioError(f"key {key!r}: {where} does not exist")
                node[part] = {}
            node = node[part]
    last = path[-1]
    if isinstance(last, int):
        if not isinstance(node, list) or last >= len(node):
            raise ScenarioError(f"key {key!r}: {key_text(path)} does not exist")
        node[last] = value
    else:
        if not isinstance(node, dict):
            raise ScenarioError(f"key {key!r}: {key_text(path[:-1])} is not a table")
        node[last] = value


def key_text(path: list[str | int]) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out or "top level"



def edited_text(text: str, changes: dict[str, Any], origin: str) -> str:
    """``text`` with ``changes`` = {dotted key: value} applied, as TOML.

    Keys reach nested tables (``topology.loss.p``), inline tables (``law.u2.beta``) and arrays
    of tables (``robots[2].pin``); a missing table on the way is created. Raises
    :class:`ScenarioError` naming ``origin`` and the key for a key that cannot be set or a
    value that cannot be written as TOML; the values themselves are checked by the parser.
    """
    if len(changes) > MAX_CHANGES:
        raise ScenarioError(f"{origin}: {len(changes)} changes: at most {MAX_CHANGES}")
    data = toml_table(text, origin)
    for key, value in changes.items():
        set_key(data, key, value)
    try:
        return scenario_text(data)
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"{origin}: with {changes_text(changes)}: a value cannot be written as TOML ({exc})") from None


def changes_text(changes: dict[str, Any]) -> str:
    """``law.gamma = 0.7, dt = 0.05``: the changes as an error message names them."""
    return ", ".join(f"{k} = {v!r}" for k, v in changes.items())


def origin_search(origin: str) -> tuple[str, ...]:
    """The directory of a scenario file named by ``origin`` (where its user law may live), if it is one."""
    path = Path(origin)
    try:
        return (str(path.resolve().parent),) if origin and path.suffix == ".toml" and path.is_file() else ()
    except OSError:
        return ()
