"""Changing a scenario by dotted key (scenario.with_changes), the sweep's VALUES syntax, and the scenario builder."""

from __future__ import annotations

import tomllib

import pytest

from chatterfree.consensus.engine import run_inproc
from chatterfree.consensus.scenario import ScenarioError, builtin_text, load_scenario, parse_key, parse_scenario, with_changes
from chatterfree.consensus.scenariobuild import ring_edges, ring_scenario_text, scenario_text
from chatterfree.consensus.trace import trajectory_sha256
from chatterfree.orchestrator.analysis.sweepgrid import parse_set, plan_runs
from chatterfree.runtime.exits import UsageError


def test_nested_inline_and_array_keys_are_changed_and_validated():
    sc = load_scenario("paper")
    new = with_changes(sc, {"law.gamma": 0.7, "law.u2.beta": 0.8, "topology.loss.model": "bernoulli", "topology.loss.p": 0.1,
                            "dt": 0.05, "seed": 3, "robots[2].pin": 0.5, "robots[0].pose": [0.0, -9.0, 0.1]})
    assert new.law.gamma == 0.7 and new.law.u2 == (0.5, 0.8) and new.law.u1 == sc.law.u1
    assert new.topology.loss.kind == "bernoulli" and new.topology.loss.p == 0.1
    assert (new.dt, new.seed, new.robots[2].pin, new.robots[0].pose) == (0.05, 3, 0.5, (0.0, -9.0, 0.1))
    assert new.base_pins[2] == 0.5  # the loader derived the graph from the changed robot
    assert tomllib.loads(new.source)["law"]["gamma"] == 0.7  # source is the text that was parsed
    assert new.origin == sc.origin


def test_no_change_is_the_same_scenario_and_the_same_run():
    sc = load_scenario("paper-switching")
    short = with_changes(sc, {"duration": 2.0})
    again = with_changes(short.source, {})
    assert again == short
    assert trajectory_sha256(run_inproc(again).poses) == trajectory_sha256(run_inproc(short).poses)


@pytest.mark.parametrize("changes,words", [
    ({"law.gamma": 1.5}, ["law", "gamma", "1.5"]),
    ({"topology.loss.p": 0.1}, ["topology.loss.model", "missing"]),
    ({"robots[7].pin": 1.0}, ["robots[7]", "does not exist"]),
    ({"law.gamma.x": 1}, ["law.gamma", "not a table"]),
    ({"lawz.gamma": 1}, ["lawz", "unknown key"]),
    ({"dt": "fast"}, ["dt", "a number", "fast"]),
    ({"a..b": 1}, ["a..b"]),
    ({"robots[0].pose": [1.0, 2.0]}, ["robots[0].pose", "3 numbers"]),
])
def test_refusals_name_the_key(changes, words):
    with pytest.raises(ScenarioError) as exc:
        with_changes(builtin_text("paper"), changes, "paper")
    for w in words:
        assert w in str(exc.value)
    assert "\n" not in str(exc.value)


def test_parse_key():
    assert parse_key("robots[2].pin") == ["robots", 2, "pin"]
    assert parse_key("topology.switching.graphs[1].edges") == ["topology", "switching", "graphs", 1, "edges"]
    for bad in ("", "a.", ".a", "a[x]", "a b", "a[-1]"):
        with pytest.raises(ScenarioError):
            parse_key(bad)


def test_values_lists_ranges_and_words():
    assert parse_set("law.gamma=0.3,0.5,0.7").values == (0.3, 0.5, 0.7)
    assert parse_set("topology.loss.p=0:0.6:13").values == tuple(round(0.05 * i, 12) for i in range(13))
    assert parse_set("seed=1:10:10").values == tuple(range(1, 11))
    assert parse_set("law.discretisation=explicit,implicit-network").values == ("explicit", "implicit-network")
    assert parse_set("robots[0].pose=[0, 1, 0.5],[1, 1, 0]").values == ([0, 1, 0.5], [1, 1, 0])
    assert parse_set("law.kind=\"sign\"").values == ("sign",)
    for bad in ("law.gamma", "law.gamma=", "law.gamma=0.1,,0.2", "x=1:2:0", "law.gamma=@"):
        with pytest.raises(UsageError):
            parse_set(bad)


def test_plan_names_the_bad_value_and_counts_the_grid():
    text = builtin_text("lossy")
    runs = plan_runs(text, "lossy", [parse_set("law.gamma=0.4,0.6"), parse_set("topology.loss.p=0.1:0.3:3")], 4, "vectorized")
    assert len(runs) == 2 * 3 * 4 and len({r.run_id for r in runs}) == 24
    assert [r.seed for r in runs[:4]] == [1, 2, 3, 4]
    with pytest.raises(UsageError, match=r"--set law\.gamma: value 1\.0 is refused"):
        plan_runs(text, "lossy", [parse_set("law.gamma=0.5,1.0")], None, "inproc")
    with pytest.raises(UsageError, match="--seeds"):
        plan_runs(text, "lossy", [parse_set("seed=1,2")], 2, "inproc")


# ----------------------------------------------------------------------------- the builder
def test_scenario_text_writes_what_the_parser_reads_back():
    sc = load_scenario("hexagon")
    again = parse_scenario(scenario_text(tomllib.loads(sc.source)), "<rewritten>")
    assert again == sc  # every part equal (source and origin are not compared)


@pytest.mark.parametrize("n, edges", [(1, []), (2, [[1, 2]]), (3, [[1, 2], [2, 3], [3, 1]])])
def test_ring_edges(n, edges):
    assert ring_edges(n) == edges


def test_ring_scenario_text_is_a_valid_ring_with_robot_1_pinned():
    robots = [((float(i), -12.0, 0.0), (float(i), 0.0)) for i in range(5)]
    sc = parse_scenario(ring_scenario_text(robots, 2.0, name="r", description="d", seed=4, formation="point-ahead"), "<ring>")
    assert (sc.name, sc.n, sc.seed, sc.ticks, sc.formation.kind) == ("r", 5, 4, 200, "point-ahead")
    assert sc.base_edges == ((1, 2, 1.0), (2, 3, 1.0), (3, 4, 1.0), (4, 5, 1.0), (5, 1, 1.0))
    assert sc.base_pins == (1.0, 0.0, 0.0, 0.0, 0.0)
    assert [r.pose for r in sc.robots] == [p for p, _o in robots] and [r.offset for r in sc.robots] == [o for _p, o in robots]
    assert (sc.leader.kind, sc.leader.get("radius"), sc.leader.get("omega")) == ("circle", 12.0, 1.0 / 3.0)
    assert (sc.law.kind, sc.law.gamma, sc.law.u1, sc.law.u2) == ("continuous", 0.5, (3.5, 3.5), (0.5, 0.5))
    with pytest.raises(ValueError):
        ring_edges(0)
