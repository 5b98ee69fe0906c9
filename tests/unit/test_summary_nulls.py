"""summary.json says null where the data cannot give a number, never 0.0; runs, not tick lists.

Every engine's summary comes from ``summary.build_summary``: the in-process engines call it on
their trace, the recorder and ``chatterfree summarize`` on the trace rebuilt from the log
(tests/integration/test_empty_logs.py covers that path). Here the traces of both in-process
engines, cut to 0, 1 and 2 ticks, and a trace with missed controls.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from chatterfree.consensus.engine import run_inproc
from chatterfree.consensus.scenario import load_scenario
from chatterfree.consensus.summary import RUNS_KEPT, build_summary, tick_runs
from chatterfree.consensus.trace import Trace
from chatterfree.consensus.vectorized import run_vectorized

SC = load_scenario("paper").with_changes({"duration": 0.05})


def cut(trace: Trace, k: int) -> Trace:
    return replace(trace, poses=trace.poses[:k + 1], commanded=trace.commanded[:k], applied=trace.applied[:k], leader=trace.leader[:k + 1],
                   edge_up=trace.edge_up[:k], pin_up=trace.pin_up[:k], events=[e for e in trace.events if e["k"] <= k],
                   delay=None if trace.delay is None else trace.delay[:k])


@pytest.mark.parametrize("engine", [run_inproc, run_vectorized], ids=["inproc", "vectorized"])
def test_no_tick_and_one_tick_give_null_for_what_they_cannot_measure(engine):
    full = engine(SC)
    none = build_summary(SC, cut(full, 0), engine="x")
    assert none["ticks"] == 0
    for key in ("no_slip_residual", "steady_window_s", "max_abs_v", "max_abs_omega"):
        assert none[key] is None, key
    assert none["tv_per_s"] == {"v": None, "omega": None} and none["hf_power_share"] == {"v": None, "omega": None}
    assert none["tv_per_s_per_robot"] == {"v": [None] * SC.n, "omega": [None] * SC.n}
    assert none["clipped_s"] == [None] * SC.n
    one = build_summary(SC, cut(full, 1), engine="x")  # one input per robot: no variation to measure
    assert one["tv_per_s"] == {"v": None, "omega": None} and one["hf_power_share"] == {"v": None, "omega": None}
    assert one["no_slip_residual"] is not None and one["max_abs_v"] is not None and one["clipped_s"] == [0.0] * SC.n
    two = build_summary(SC, cut(full, 2), engine="x")
    assert two["tv_per_s"]["v"] is not None and two["tv_per_s"]["v"] > 0
    for s in (none, one, two):
        json.dumps(s, allow_nan=False)  # JSON proper: no NaN or Infinity stands in for null


def test_a_flat_input_has_no_high_frequency_share():
    tr = run_inproc(SC)
    flat = replace(tr, applied=np.ones_like(tr.applied), commanded=np.ones_like(tr.commanded))
    s = build_summary(SC, flat, engine="x")
    assert s["tv_per_s"] == {"v": 0.0, "omega": 0.0}  # measured: nothing varies
    assert s["hf_power_share"] == {"v": None, "omega": None}  # a share of no power is not a number


def test_missed_controls_are_runs_per_robot_with_the_total():
    mask = np.zeros((20, 3), dtype=bool)
    mask[2:5, 0] = True
    mask[9, 0] = True
    mask[0:20, 2] = True
    got = tick_runs(mask)
    assert got == {"count": 24, "runs_total": 3, "runs": [
        {"robot": 1, "from_tick": 2, "to_tick": 5, "count": 3},
        {"robot": 1, "from_tick": 9, "to_tick": 10, "count": 1},
        {"robot": 3, "from_tick": 0, "to_tick": 20, "count": 20},
    ]}
    # a flapping robot: the list stops at RUNS_KEPT, the totals count everything
    flap = np.zeros((4 * RUNS_KEPT, 1), dtype=bool)
    flap[::2, 0] = True
    many = tick_runs(flap)
    assert len(many["runs"]) == RUNS_KEPT and many["runs_total"] == 2 * RUNS_KEPT and many["count"] == 2 * RUNS_KEPT


def test_a_summary_lists_missed_controls_as_runs():
    tr = run_inproc(SC)
    commanded = tr.commanded.copy()
    commanded[1:4, 1] = np.nan  # robot 2 missed ticks 1, 2, 3
    s = build_summary(SC, replace(tr, commanded=commanded), engine="x")
    assert s["missed_controls"] == {"count": 3, "runs_total": 1, "runs": [{"robot": 2, "from_tick": 1, "to_tick": 4, "count": 3}]}
