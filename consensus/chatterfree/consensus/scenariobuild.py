"""Scenario TOML written from data (tomli_w): the one way a tool or a test makes a scenario file.

The text is checked only when it is parsed (:func:`~chatterfree.consensus.scenario.parse_scenario`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["scenario_text"]


def scenario_text(data: Mapping[str, Any]) -> str:
    """``data`` (a scenario's top-level table) as TOML text; TypeError or ValueError for a value TOML cannot hold."""
    import tomli_w  # here, not at import: a role process parses scenarios but never writes one

    return tomli_w.dumps(dict(data))
