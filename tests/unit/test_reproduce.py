"""The exact replay of a fault history (consensus/replay.py through run_inproc(history=...)),
on hand-written histories: links, robot outages, rejoins and the re-seeded estimate."""

from __future__ import annotations

import numpy as np
import pytest

from chatterfree.consensus.engine import run_inproc
from chatterfree.consensus.replay import FaultHistory, RobotOutage, outages_from
from chatterfree.consensus.resume import Outage, ResumeRefused
from chatterfree.consensus.scenario import load_scenario, with_changes
from chatterfree.consensus.trace import trajectory_sha256
from chatterfree.orchestrator.reproduce import first_divergence, reproduce
from chatterfree.runtime.exits import UsageError


def short(name: str = "paper", **changes: object):
    return with_changes(load_scenario(name), {"duration": 8.0, **changes})


@pytest.mark.parametrize("name", ["paper", "lossy"])
def test_the_recorded_links_alone_give_the_engines_hash(name):
    """No robot outage: replaying the link states a run had (random losses, an injected
    isolation) gives that run's trajectory bit for bit."""
    sc = short(name)
    run = run_inproc(sc, outages=[Outage(200, 350, "isolate", robot=2)])
    again = run_inproc(sc, history=FaultHistory(run.edge_up, run.pin_up))
    assert trajectory_sha256(again.poses) == trajectory_sha256(run.poses)
    assert not run.edge_up.all()  # the isolation is in the history, so it was replayed


def test_a_robot_out_stands_still_and_is_not_stepped_and_moves_again_at_its_rejoin():
    sc = short()
    free = run_inproc(sc)
    hist = FaultHistory(free.edge_up, free.pin_up, (RobotOutage(2, 300, 500),))
    r = run_inproc(sc, history=hist)
    assert (r.poses[300:501, 1] == r.poses[300, 1]).all()  # still from tick 300 through the integration of tick 499
    assert (r.applied[300:500, 1] == 0.0).all() and np.isnan(r.commanded[300:500, 1]).all()
    assert not (r.poses[501, 1] == r.poses[500, 1]).all()  # readmitted at tick 500: it moves over it
    # the neighbours saw it in tick 300's clock (it was marked dead during that tick), so robot 1's command is the free run's
    assert (r.commanded[:301, 0] == free.commanded[:301, 0]).all()
    assert not (r.commanded[301, 0] == free.commanded[301, 0]).all()
    assert first_divergence(free.poses, r.poses) == 301


def test_a_robot_out_to_the_end_never_moves_again():
    sc = short()
    free = run_inproc(sc)
    r = run_inproc(sc, history=FaultHistory(free.edge_up, free.pin_up, (RobotOutage(3, 100),)))
    assert (r.poses[100:, 2] == r.poses[100, 2]).all()


def test_what_the_clock_marks_alive_and_who_moves():
    hist = FaultHistory(np.ones((10, 3), dtype=bool), np.ones((10, 4), dtype=bool), (RobotOutage(2, 3, 6), RobotOutage(4, 8)))
    assert [tuple(hist.moving(k, 4)) for k in (2, 3, 5, 6, 8)] == [
        (True, True, True, True), (True, False, True, True), (True, False, True, True), (True, True, True, True),
        (True, True, True, False)]
    assert [hist.seen(k, 4) for k in (3, 4, 5, 6, 8, 9)] == [
        (True, True, True, True), (True, False, True, True), (True, False, True, True), (True, True, True, True),
        (True, True, True, True), (True, True, True, False)]
    assert hist.rejoining(6) == [2] and hist.rejoining(5) == []


def test_faults_and_rejoins_become_outages():
    assert outages_from([(2, 10), (2, 40), (3, 5)], [(2, 10, 20)]) == (RobotOutage(3, 5), RobotOutage(2, 10, 20), RobotOutage(2, 40))


def test_the_estimate_of_a_rejoined_robot_is_re_seeded():
    """estimated feed-forward: the new controller starts from the seed; a different seed changes
    the run from the rejoin on, and nothing before it."""
    sc = short(**{"formation.feedforward": "estimated"})
    free = run_inproc(sc)
    out = (RobotOutage(3, 200, 400),)
    a = run_inproc(sc, history=FaultHistory(free.edge_up, free.pin_up, out, {(3, 400): (0.5, 0.0)}))
    b = run_inproc(sc, history=FaultHistory(free.edge_up, free.pin_up, out, {(3, 400): (0.0, 0.0)}))
    assert first_divergence(a.poses, b.poses) == 401


def test_a_history_that_does_not_fit_is_refused():
    sc = short()
    with pytest.raises(ValueError, match="link states"):
        run_inproc(sc, history=FaultHistory(np.ones((5, 3), dtype=bool), np.ones((5, 4), dtype=bool)))
    free = run_inproc(sc)
    with pytest.raises(ValueError, match="outage"):
        run_inproc(sc, history=FaultHistory(free.edge_up, free.pin_up, (RobotOutage(9, 3),)))
    with pytest.raises(ResumeRefused):
        run_inproc(sc, history=FaultHistory(free.edge_up, free.pin_up), outages=[Outage(5, 9, "isolate", robot=1)])


def test_reproduce_without_a_log_is_bad_input(tmp_path):
    with pytest.raises(UsageError, match="no run.mcap"):
        reproduce(tmp_path)


def test_first_divergence():
    a = np.zeros((5, 2, 3))
    b = a.copy()
    assert first_divergence(a, b) is None
    b[3, 1, 2] = -0.0  # another bit pattern of the same number is a difference
    assert first_divergence(a, b) == 3
    assert first_divergence(a, a[:4]) == 4
