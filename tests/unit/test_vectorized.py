"""The vectorised engine reproduces the per-agent reference bit for bit, or refuses.

Every comparison runs both engines on the same parsed scenario and checks the trajectory
hash, every command and applied control, every link state and every event.
"""

from __future__ import annotations

import dataclasses
import itertools
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from chatterfree.consensus import vectorized
from chatterfree.consensus.engine import run_inproc
from chatterfree.consensus.scenario import builtin_names, builtin_text, parse_scenario
from chatterfree.consensus.summary import build_summary, strip_wall
from chatterfree.consensus.topology import LinkEvent, LossModel, TopologyTimeline
from chatterfree.consensus.trace import trajectory_sha256
from chatterfree.consensus.vectorized import VectorizedUnsupported, check_supported, run_vectorized
from chatterfree.orchestrator.analysis.benchcosim import ring_scenario_toml
from chatterfree.orchestrator.cli import main


def short(name: str, duration: float = 6.0, **subs: str) -> str:
    """Built-in TOML text with ``duration`` replaced and ``key = value`` lines substituted."""
    text, count = re.subn(r"(?m)^duration = .*$", f"duration = {duration!r}", builtin_text(name))
    assert count == 1
    for key, value in subs.items():
        text, count = re.subn(rf"(?m)^{key} = .*$", f"{key} = {value}", text)
        assert count >= 1, key
    return text


def assert_same_run(sc) -> None:
    a, b = run_inproc(sc), run_vectorized(sc)
    assert trajectory_sha256(a.poses) == trajectory_sha256(b.poses)
    assert np.array_equal(a.poses, b.poses)
    assert np.array_equal(a.commanded, b.commanded, equal_nan=True)
    assert np.array_equal(a.applied, b.applied)
    assert np.array_equal(a.edge_up, b.edge_up) and np.array_equal(a.pin_up, b.pin_up)
    assert a.events == b.events


def test_numpy_matches_math_on_this_machine():
    assert vectorized.numpy_mismatch() is None


@pytest.mark.parametrize("name", builtin_names())
def test_every_builtin_gives_the_reference_trajectory(name):
    sc = parse_scenario(short(name), name)
    a, b = run_inproc(sc), run_vectorized(sc)
    assert trajectory_sha256(a.poses) == trajectory_sha256(b.poses)
    assert np.array_equal(a.commanded, b.commanded) and np.array_equal(a.applied, b.applied)
    assert np.array_equal(a.edge_up, b.edge_up) and np.array_equal(a.pin_up, b.pin_up)
    assert a.events == b.events
    sa, sb = strip_wall(build_summary(sc, a, engine="x")), strip_wall(build_summary(sc, b, engine="x"))
    assert sa == sb


def test_switching_loss_and_events_are_exercised_by_the_builtins():
    """The built-in comparison above covers what it claims: switches, losses, an isolation."""
    runs = {name: run_vectorized(parse_scenario(short(name, 12.0), name)) for name in ("paper-switching", "lossy", "partition")}
    assert sum(e["type"] == "topology" for e in runs["paper-switching"].events) >= 3
    assert 0.1 < 1.0 - runs["lossy"].edge_up.mean() < 0.3
    assert not runs["partition"].edge_up[-1].all() and runs["partition"].edge_up[0].all()


LAW_CASES = list(itertools.product(("continuous", "sign", "linear", "fixed_time"), ("explicit", "implicit", "implicit-network"),
                                   ("broadcast", "estimated"), ("paper", "straight-line")))


@pytest.mark.parametrize("kind,disc,ff,name", LAW_CASES)
def test_every_law_discretisation_and_feedforward(kind, disc, ff, name):
    text = short(name, 1.5, discretisation=f'"{disc}"', feedforward=f'"{ff}"')
    text = re.sub(r'(?m)^kind = "continuous".*$', f'kind = "{kind}"', text)
    assert_same_run(parse_scenario(text, name))


@pytest.mark.parametrize("gamma", [0.3, 0.7])
@pytest.mark.parametrize("disc", ["implicit", "implicit-network"])
def test_newton_root_for_other_exponents(gamma, disc):
    assert_same_run(parse_scenario(short("lossy", 3.0, gamma=str(gamma), discretisation=f'"{disc}"'), "lossy"))


def test_gilbert_elliott_loss_events_and_an_irregular_graph_with_estimated_feedforward():
    """N = 12, degrees 1 to 7 (a hub plus a ring plus chords), so the padded neighbour table
    has partial columns; bursty loss on every link, a scripted drop and an isolation."""
    n = 12
    text = ring_scenario_toml(n, 3.0, formation="point-ahead", discretisation="implicit")
    extra = [(1, k) for k in (3, 5, 7, 9, 11)] + [(2, 8), (4, 10)]
    text = text.replace("edges = [", "edges = [" + ", ".join(f"[{a}, {b}]" for a, b in extra) + ", ")
    text = text.replace('feedforward = "broadcast"', 'feedforward = "estimated"')
    text += ('\n[topology.loss]\nmodel = "gilbert-elliott"\np_good_to_bad = 0.05\np_bad_to_good = 0.3\nloss_good = 0.02\n'
             '\n[[topology.events]]\nop = "drop"\nedge = [1, 5]\nfrom = 0.5\nuntil = 1.5\n'
             '\n[[topology.events]]\nop = "isolate"\nrobot = 6\nfrom = 1.0\n'
             '\n[[topology.events]]\nop = "drop_leader"\nrobot = 1\nfrom = 2.0\nuntil = 2.5\n')
    sc = parse_scenario(text, "<irregular>")
    degrees = [len(sc.neighbours(i)) for i in range(1, n + 1)]
    assert min(degrees) < max(degrees) == 7
    assert_same_run(sc)


def test_actuator_limits_clip_in_both_engines_alike():
    sc = parse_scenario(short("paper-limits", 4.0), "paper-limits")
    a = run_vectorized(sc)
    assert any(e["type"] == "clip" for e in a.events)
    assert_same_run(sc)


# ------------------------------------------------------------------------------ advance_many
def _spec(loss: LossModel, events: tuple[LinkEvent, ...] = (), name: str = "paper-switching"):
    base = parse_scenario(builtin_text(name), name).topology
    return dataclasses.replace(base, loss=loss, events=events)


LOSSES = [LossModel(), LossModel("bernoulli", p=0.3), LossModel("bernoulli", p=0.2, leader_links=False),
          LossModel("gilbert-elliott", p_good_to_bad=0.1, p_bad_to_good=0.3, loss_good=0.05, loss_bad=0.9)]


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(LOSSES), st.lists(st.integers(0, 700), min_size=1, max_size=6), st.integers(0, 2**32),
       st.sampled_from(["paper", "paper-switching"]))
def test_advance_many_equals_advance_tick_by_tick(loss, chunks, seed, name):
    """Blocks of any size, interleaved with single ticks and an injected outage, give the
    states, events and random draws of advance() called tick by tick."""
    events = (LinkEvent("isolate", 0.5, 1.2, robot=2), LinkEvent("drop", 1.0, None, edge=(3, 4)), LinkEvent("drop_leader", 2.0, 3.0, robot=1))
    spec = _spec(loss, events, name)
    one, many = TopologyTimeline(spec, 4, 0.01, seed), TopologyTimeline(spec, 4, 0.01, seed)
    one.inject(40, LinkEvent("drop", 0.0, 0.3, edge=(1, 2)))
    many.inject(40, LinkEvent("drop", 0.0, 0.3, edge=(1, 2)))
    for size in chunks:
        states, changes = [], []
        for _ in range(size):
            states.append(one.advance())
            if one.change is not None:
                changes.append(one.change)
        block = many.advance_many(size)
        assert block.segment.tolist() == [s.segment for s in states]
        assert block.edge_up.tolist() == [list(s.edge_up) for s in states]
        assert block.pin_up.tolist() == [list(s.pin_up) for s in states]
        assert block.changes == changes
        if size:
            assert many.change == one.change and many.planned == one.planned
        single = one.advance(), many.advance()
        assert single[0] == single[1] and one.change == many.change


# ------------------------------------------------------------------------------ refusals
def test_refuses_a_numpy_that_differs_from_math(monkeypatch):
    monkeypatch.setattr(vectorized, "numpy_mismatch", lambda: "numpy's sin differs from the math module in 3 of 5000 probes")
    sc = parse_scenario(short("paper", 1.0), "paper")
    with pytest.raises(VectorizedUnsupported, match="sin differs.*use the inproc engine"):
        run_vectorized(sc)


def test_refuses_features_it_does_not_know():
    sc = parse_scenario(short("paper", 1.0), "paper")
    bogus = dataclasses.replace(sc, formation=dataclasses.replace(sc.formation, kind="spiral"),
                                law=dataclasses.replace(sc.law, kind="pid"), feedforward="gossip")
    with pytest.raises(VectorizedUnsupported) as exc:
        check_supported(bogus)
    for word in ("formation kind 'spiral'", "law kind 'pid'", "feedforward 'gossip'"):
        assert word in str(exc.value)


def test_cli_refusal_is_one_line_with_exit_2_and_writes_nothing(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(vectorized, "numpy_mismatch", lambda: "numpy's cos differs from the math module in 1 of 5000 probes")
    out = tmp_path / "never"
    code = main(["run", "paper", "--engine", "vectorized", "--out", str(out), "--quiet", "--no-figures"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and "cos differs" in err and "Traceback" not in err
    assert not out.exists()


def test_cli_vectorized_run_writes_the_inproc_summary(tmp_path, capsys):
    path = tmp_path / "short.toml"
    path.write_text(short("lossy", 2.0))
    assert main(["run", str(path), "--engine", "vectorized", "--out", str(tmp_path / "v"), "--quiet", "--no-figures"]) == 0
    assert main(["run", str(path), "--engine", "inproc", "--out", str(tmp_path / "i"), "--quiet", "--no-figures"]) == 0
    import json

    sv, si = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("v", "i"))
    assert sv["engine"] == "vectorized" and si["engine"] == "inproc"
    assert {k: v for k, v in strip_wall(sv).items() if k != "engine"} == {k: v for k, v in strip_wall(si).items() if k != "engine"}
    assert (tmp_path / "v" / "scenario.toml").read_text() == path.read_text()


def test_a_diverging_run_stops_at_the_same_tick_in_both_engines():
    """fixed_time with p = 3 sampled explicitly at dt = 0.1 overflows within a second."""
    text = short("paper", 10.0, dt="0.1", discretisation='"explicit"')
    text = re.sub(r'(?m)^kind = "continuous".*$', 'kind = "fixed_time"\np = 3.0', text)
    sc = parse_scenario(text, "paper")
    reached: dict[str, list[int]] = {"ref": [], "vec": []}
    from chatterfree.consensus.trace import Diverged

    with pytest.raises(Diverged, match="diverged at tick") as ref:
        run_inproc(sc, progress=reached["ref"].append)
    with pytest.raises(Diverged, match="diverged at tick") as vec:
        run_vectorized(sc, progress=reached["vec"].append)
    assert reached["ref"] == reached["vec"] and 0 < len(reached["vec"]) < sc.ticks
    assert ref.value.k == vec.value.k == len(reached["vec"])


@pytest.mark.parametrize("scheme", ["implicit", "implicit-network"])
def test_array_laws_agree_where_the_root_lies_below_the_smallest_float(scheme):
    """The array form takes the same exit as Law.evaluate when psi at the underflowed root overshoots."""
    import numpy as np

    from chatterfree.consensus.laws import make_law
    from chatterfree.consensus.vectorized import LawArrays

    law = make_law("fixed_time", 1.0, 10.0, p=2.0, q=0.05)
    arr = LawArrays((law, law), scheme, 0.1875)
    kappa, gersh = np.array([1.0, 2.0, 0.5]), np.array([1.0, 3.0, 0.5])
    arr.prepare(kappa, gersh)
    e = np.array([[1.0532606199281326e-265, -6.1e-5, 0.3], [-2e-300, 1e-200, 4.0]])
    got = arr.evaluate(e)
    for ch in range(2):
        for i in range(3):
            want = law.evaluate(float(e[ch, i]), 0.1875, float(kappa[i]), float(gersh[i]), scheme)
            assert got[ch, i] == want, (ch, i)
