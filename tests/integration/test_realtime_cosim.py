"""The real-time mode with real processes: `paper` on the wall clock converges, and says how late.

No trajectory hash is compared (who is late depends on the machine); what must hold on any
machine: the run completes, the formation converges, every tick's applied control is
accounted for per robot, and the summary (live and from the log) carries the latency fields.
"""

from __future__ import annotations

import json
import os

import pytest

from chatterfree.recorder.mcapfile import read_run_log
from chatterfree.transport import wire
from support.swarm import cosim, run_cli

pytestmark = pytest.mark.integration

MAX_OVERRUN_SHARE = 0.05  # a world that overran more ticks than this did not run in real time


@pytest.mark.timeout(300)
def test_paper_in_real_time_converges_and_reports_its_latency(tmp_path):
    out = tmp_path / "rt"
    code, s = cosim("paper", out, "--realtime", "--speed", "2", "--no-figures")
    assert code == 0 and s["completed"], s.get("end_reason")
    rt = s["realtime"]
    overruns, lateness = rt["world"]["overruns"], rt["world"]["lateness"]
    # the claim is about a machine that keeps real time, the world's ticks and the followers' controls
    # alike (a control held or applied late is a delay, and paper's unlimited law stops converging at
    # one tick of it: `chatterfree delays paper --ticks 0,1`, 0.48 m); this run measures whether it did
    stale = sum(r["applied"]["held"] + r["applied"]["late"] for r in rt["per_robot"])
    controls = s["ticks"] * len(rt["per_robot"])
    if overruns > MAX_OVERRUN_SHARE * s["ticks"] or stale > MAX_OVERRUN_SHARE * controls:
        pytest.skip(f"the machine did not keep real time in this run: {overruns} of {s['ticks']} ticks overran (the world's "
                    f"p99 lateness {lateness['p99_ms']:.1f} ms), {stale} of {controls} controls were held or late "
                    f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    assert s["final_formation_error"] < s["settle_tol"]
    assert rt["speed"] == 2.0 and rt["period_ms"] == pytest.approx(5.0)
    for r in rt["per_robot"]:
        assert sum(r["applied"].values()) == s["ticks"]
        age = r["control_age"]
        assert age["count"] > 0 and 0 < age["median_ms"] <= age["p99_ms"] <= age["max_ms"]
    assert set(rt["world"]) == {"overruns", "lateness"} and rt["world"]["lateness"]["count"] == s["ticks"]
    # the log says, tick by tick, which control was applied and why
    sources = {}
    for topic, _t, payload in read_run_log(out / "run.mcap").wire:
        if topic == "applied":
            a = wire.decode(payload, wire.Applied)
            sources[a.k] = (a.source, a.control_tick)
    assert len(sources) == s["ticks"]
    for k, (src, ticks) in sources.items():
        assert all((w == "on_time") == (t == k) for w, t in zip(src, ticks) if t is not None)
    on_time = sum(1 for src, _ in sources.values() for w in src if w == "on_time")
    assert on_time == sum(r["applied"]["on_time"] for r in rt["per_robot"])
    again = run_cli(["summarize", str(out / "run.mcap")])
    assert again.returncode == 0 and json.loads(again.stdout)["realtime"] == rt
