"""Scenarios: TOML files loaded into frozen dataclasses, with errors that name the key.

A scenario is the whole experiment: robots (initial pose, formation offset, pinning weight),
the graph and its changes over time, the leader, the law and its gains, and sampling.
``load_scenario`` accepts a built-in name (see ``builtin_names``) or a path to a file and
reads it; ``parse_scenario`` takes the text. Every error is a :class:`ScenarioError` whose
message names the file, the key and what was expected, on one line.

This module holds :class:`Scenario` and the loaders; the parts are in :mod:`.scenarioparts`,
the checked table access in :mod:`.scenarioreader`, the sections in :mod:`.scenarioparse`,
the dotted-key edits in :mod:`.scenarioedits` and the TOML writer in :mod:`.scenariobuild`.
A scenario with a python law imports the user's module when it is parsed (:mod:`.userlaw`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from . import scenarioparse as parse
from .agent import AgentConfig
from .formation import FormationMode
from .graph import Edge
from .kinematics import Limits
from .leader import omega_crosses_zero
from .references import leader_trajectory
from .scenarioedits import MAX_CHANGES, changes_text, edited_text, origin_search, parse_key
from .scenarioparts import (
    LEADER_KINDS,
    MAX_EDGES,
    MAX_MAGNITUDE,
    MAX_ROBOT_TICKS,
    MAX_ROBOTS,
    MAX_TEXT_BYTES,
    MAX_TICKS,
    USER_DISCRETISATIONS,
    USER_LAW,
    Analysis,
    LawSpec,
    LeaderSpec,
    Obstacle,
    Robot,
    ScenarioError,
)
from .scenarioreader import suggest
from .topology import TopologySpec, union_edges

__all__ = ["Scenario", "ScenarioError", "Robot", "Obstacle", "LeaderSpec", "LawSpec", "Analysis", "parse_scenario",
           "load_scenario", "builtin_names", "builtin_text", "with_changes", "parse_key", "origin_search",
           "check_leader_for_formation", "suggest", "LEADER_KINDS", "USER_LAW", "USER_DISCRETISATIONS", "MAX_TEXT_BYTES",
           "MAX_MAGNITUDE", "MAX_ROBOTS", "MAX_TICKS", "MAX_ROBOT_TICKS", "MAX_EDGES", "MAX_CHANGES"]


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    dt: float
    duration: float
    seed: int
    robots: tuple[Robot, ...]
    topology: TopologySpec
    formation: FormationMode
    feedforward: str
    law: LawSpec
    leader: LeaderSpec
    limits: Limits
    obstacles: tuple[Obstacle, ...]
    analysis: Analysis
    source: str = field(default="", compare=False)  # the TOML text it was loaded from
    origin: str = field(default="", compare=False)  # built-in name or file path

    @property
    def n(self) -> int:
        return len(self.robots)

    @property
    def ticks(self) -> int:
        return int(round(self.duration / self.dt))

    @property
    def edge_list(self) -> tuple[tuple[int, int], ...]:
        return union_edges(self.topology)

    @property
    def offsets(self) -> tuple[tuple[float, float], ...]:
        return tuple(r.offset for r in self.robots)

    @property
    def base_edges(self) -> tuple[Edge, ...]:
        return self.topology.segments[0].graph.edges

    @property
    def base_pins(self) -> tuple[float, ...]:
        return self.topology.segments[0].graph.pins

    def neighbours(self, i: int) -> tuple[int, ...]:
        """Every robot that is robot i's neighbour in any segment (what it subscribes to)."""
        return tuple(sorted({j if a == i else a for a, j in self.edge_list if i in (a, j)}))

    def ever_pinned(self, i: int) -> bool:
        return any(seg.graph.pins[i - 1] > 0 for seg in self.topology.segments)

    def agent_config(self, i: int) -> AgentConfig:
        return AgentConfig(
            id=i,
            offset=self.robots[i - 1].offset,
            neighbour_offsets={j: self.robots[j - 1].offset for j in self.neighbours(i)},
            formation=self.formation,
            laws=self.law.laws() if self.law.builtin else None,
            discretisation=self.law.discretisation,
            dt=self.dt,
            feedforward=self.feedforward,
            user_law=self.law.user,
        )

    def with_changes(self, changes: dict[str, Any]) -> Scenario:
        """This scenario with ``changes`` = {dotted key: value} applied, validated like a file.

        ``sc.with_changes({"law.gamma": 0.7, "dt": 0.05})``; see :func:`with_changes`.
        """
        return with_changes(self, changes)


def parse_scenario(text: str, src: str = "<scenario>", *, search: tuple[str, ...] = ()) -> Scenario:
    """Parse and validate scenario TOML text.

    ``search``: directories to import a user law's entry from when ``sys.path`` lacks it
    (:func:`load_scenario` passes the scenario file's own directory).
    """
    top = parse.read_toml(text, src)
    name = top.string("name", Path(src).stem)
    description = top.string("description", "")
    dt, duration, seed = parse.timing(top)
    robots = parse.robots(top, dt, duration)
    topology = parse.topology(top, len(robots), parse.graph(top, robots), duration, dt)
    formation, feedforward = parse.formation(top)
    law = parse.law(top, search)
    leader = parse.leader(top.table("leader", required=True))
    limits = parse.limits(top)
    obstacles = parse.obstacles(top)
    analysis = parse.analysis(top)
    top.done()
    sc = Scenario(name=name, description=description, dt=dt, duration=duration, seed=seed, robots=robots, topology=topology,
                  formation=formation, feedforward=feedforward, law=law, leader=leader, limits=limits, obstacles=obstacles,
                  analysis=analysis, source=text, origin=src)
    return check_leader_for_formation(sc)


def check_leader_for_formation(sc: Scenario) -> Scenario:
    """Refuse leaders a formation mode cannot follow; fix the chained form's turning sign.

    The chained form of eqs. (26)-(27) needs omega0 != 0 with a constant sign for the whole
    run (docs/paper.md, "Model"): xi3 is only driven through |u1| and s = sign(u1) jumps.
    """
    if sc.leader.kind == "apf":
        for o in sc.obstacles:
            g = sc.leader.get("goal")
            st = sc.leader.get("start")
            if math.dist(g, o.center) <= o.radius:
                raise ScenarioError(f"{sc.origin}: leader.goal: {tuple(g)} lies inside the obstacle at {o.center} (radius {o.radius})")
            if math.dist(st, o.center) <= o.radius:
                raise ScenarioError(f"{sc.origin}: leader.start: {tuple(st)} overlaps the obstacle at {o.center} (radius {o.radius})")
        for r in sc.robots:
            for o in sc.obstacles:
                if math.dist(r.pose[:2], o.center) <= o.radius:
                    raise ScenarioError(f"{sc.origin}: robots[{r.id - 1}].pose: robot {r.id} starts inside the obstacle at {o.center}")
    if sc.formation.kind != "chained":
        return sc
    ref = leader_trajectory(sc)
    bad = omega_crosses_zero(ref)
    if bad is not None:
        raise ScenarioError(
            f"{sc.origin}: formation.kind: the chained form (eqs. 26-27) needs a leader that keeps turning one way, "
            f"but omega0 reaches 0 or changes sign at t = {bad * sc.dt:g} s ({sc.leader.kind} leader); "
            f"use formation.kind = \"point-ahead\""
        )
    sign = 1.0 if ref[0, 4] > 0 else -1.0
    if sign != sc.formation.turn_sign:
        sc = dataclasses.replace(sc, formation=dataclasses.replace(sc.formation, turn_sign=sign))
    return sc


def builtin_names() -> list[str]:
    files = resources.files("chatterfree.consensus").joinpath("scenarios")
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def builtin_text(name: str) -> str:
    f = resources.files("chatterfree.consensus").joinpath("scenarios", f"{name}.toml")
    if not f.is_file():
        raise ScenarioError(f"unknown scenario {name!r}: not a built-in ({', '.join(builtin_names())}) and not a file")
    return f.read_text(encoding="utf-8")


def load_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a TOML file by path."""
    path = Path(name_or_path)
    if name_or_path in builtin_names():
        return parse_scenario(builtin_text(name_or_path), name_or_path)
    if path.suffix == ".toml" or path.exists() or "/" in name_or_path:
        try:
            if path.stat().st_size > MAX_TEXT_BYTES:
                raise ScenarioError(f"{name_or_path}: {path.stat().st_size} bytes: a scenario is at most {MAX_TEXT_BYTES} bytes")
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ScenarioError(f"{name_or_path}: no such file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"{name_or_path}: cannot read: {exc}") from None
        return parse_scenario(text, str(path), search=(str(path.resolve().parent),))
    return parse_scenario(builtin_text(name_or_path), name_or_path)


def with_changes(base: Scenario | str, changes: dict[str, Any], src: str | None = None) -> Scenario:
    """``base`` (a scenario or its TOML text) with ``changes`` = {dotted key: value} applied.

    Keys reach nested tables (``topology.loss.p``), inline tables (``law.u2.beta``) and arrays
    of tables (``robots[2].pin``); a missing table on the way is created. The edited data is
    written as TOML and parsed by :func:`parse_scenario`, so every value is checked as in a
    file; an error names the changed keys. The result's ``source`` is the text that was parsed.
    """
    text = base.source if isinstance(base, Scenario) else base
    origin = src or (base.origin if isinstance(base, Scenario) and base.origin else "<scenario>")
    new_text = edited_text(text, changes, origin)
    try:
        return parse_scenario(new_text, origin, search=origin_search(origin))
    except ScenarioError as exc:
        raise ScenarioError(f"{exc} (with {changes_text(changes)})") from None
