"""Scenario TOML written from data (tomli_w): the one way a tool or a test makes a scenario file.

``scenario_text`` writes any scenario table; ``ring_scenario_text`` is the ring that the
benchmarks and the soaks run (robot 1 pinned, the paper's circle leader and gains), with the
robots' poses and offsets given by the caller. The text is checked only when it is parsed
(:func:`~chatterfree.consensus.scenario.parse_scenario`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["scenario_text", "ring_edges", "ring_scenario_text"]


def scenario_text(data: Mapping[str, Any]) -> str:
    """``data`` (a scenario's top-level table) as TOML text; TypeError or ValueError for a value TOML cannot hold."""
    import tomli_w  # here, not at import: a role process parses scenarios but never writes one

    return tomli_w.dumps(dict(data))


def ring_edges(n: int) -> list[list[int]]:
    """The ring 1-2-...-N-1 (a path for N = 2, no edge for N = 1)."""
    if n < 1:
        raise ValueError("n must be >= 1")
    if n == 1:
        return []
    if n == 2:
        return [[1, 2]]
    return [[i, i % n + 1] for i in range(1, n + 1)]


def ring_scenario_text(robots: Sequence[tuple[Sequence[float], Sequence[float]]], duration: float, *, name: str,
                       description: str, dt: float = 0.01, seed: int = 1, formation: str = "chained", law: str = "continuous",
                       discretisation: str = "implicit-network") -> str:
    """N = len(robots) followers on :func:`ring_edges`, robot 1 pinned, following a circle leader
    (radius 12 m, omega 1/3 rad/s: it starts at (0, -12) heading 0) with gamma = 0.5 and the
    paper's gains (u1: alpha = beta = 3.5; u2: alpha = beta = 0.5). ``robots``: each one's
    (pose, offset), in the order of their ids."""
    table: list[dict[str, Any]] = []
    for i, (pose, offset) in enumerate(robots):
        table.append({"pose": [float(x) for x in pose], "offset": [float(x) for x in offset], **({"pin": 1.0} if i == 0 else {})})
    return scenario_text({
        "name": name,
        "description": description,
        "dt": dt,
        "duration": duration,
        "seed": seed,
        "formation": {"kind": formation, "feedforward": "broadcast"},
        "law": {"kind": law, "gamma": 0.5, "discretisation": discretisation, "u1": {"alpha": 3.5, "beta": 3.5},
                "u2": {"alpha": 0.5, "beta": 0.5}},
        "leader": {"kind": "circle", "radius": 12.0, "omega": 1.0 / 3.0},
        "graph": {"edges": ring_edges(len(robots))},
        "robots": table,
    })
