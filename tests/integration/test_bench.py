"""The bench command runs and its ring scenario is valid (tests/unit/test_vectorized.py compares the engines).

Timings are never asserted: the machine may be shared.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from chatterfree.orchestrator.analysis.benchcosim import ring_scenario


def test_ring_scenario_is_valid_for_bench_sizes():
    for n in (4, 16, 32, 64, 1024):
        sc = ring_scenario(n, 0.05)
        assert sc.n == n and len(sc.edge_list) == n and sc.base_pins[0] == 1.0


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_bench_quick_json_smoke(tmp_path):
    """A smaller variant of ``bench --quick --json`` (N = 4, short run), parsed: the floor row,
    the ratios computed from this run's own floor and RTT, the start-up split, the load averages."""
    code = ("import sys; from chatterfree.orchestrator.analysis.bench import main; "
            "raise SystemExit(main(sys.argv[1:]))")
    cmd = [sys.executable, "-c", code, "--quick", "--json", "--n", "4", "--duration", "0.5",
           "--out", str(tmp_path / "bench")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=230, env={**os.environ, "MPLBACKEND": "Agg"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(proc.stdout)
    assert res["floor"]["two_process"]["n"] >= 2000
    rtt = res["floor"]["two_process"]["median_us"]
    assert rtt > 0
    # the lockstep floor of the same run, and every co-sim rate against it and the RTT
    [floor] = res["lockstep_floor"]
    assert floor["n"] == 4 and floor["ticks_per_s"] > 0 and floor["ticks"] >= 100
    assert floor["clock_bytes"] > floor["applied_bytes"] > 0
    assert floor["period_over_rtt"] == pytest.approx(1e6 / floor["ticks_per_s"] / rtt)
    assert {(r["n"], r["record"]) for r in res["cosim"]} == {(4, False), (4, True)}
    for r in res["cosim"]:
        assert r["completed"] == 1 and r["ticks_per_s"] > 0 and r["missed_controls"] == 0
        assert r["floor_ticks_per_s"] == floor["ticks_per_s"]
        assert r["x_floor"] == pytest.approx(r["ticks_per_s"] / floor["ticks_per_s"])
        assert r["period_over_rtt"] == pytest.approx(1e6 / r["ticks_per_s"] / rtt)
        assert len(r["loadavg_1min"]) == 1 and all(x >= 0 for x in r["loadavg_1min"][0])
    # start-up of `run paper`: the phases that must follow each other do (a token may reach
    # the bench's client after clock 0, so the tokens are not ordered against the ticks)
    st = res["startup"]
    assert st["scenario"] == "paper" and st["completed"] == 1
    ph = st["startup"]
    assert all(ph[k] is not None for k in ("spawn_first", "spawn_last", "router_up", "tokens_first", "tokens_last",
                                           "first_tick", "shutdown", "exit")), ph
    assert 0 <= ph["spawn_first"] <= ph["spawn_last"] <= ph["exit"], ph
    assert ph["router_up"] <= ph["tokens_first"] <= ph["tokens_last"] <= ph["exit"], ph
    assert ph["first_tick"] <= ph["exit"] - ph["shutdown"] <= ph["exit"], ph
    assert set(st["roles"]) == {"world", "leader", "follower", "record", "python_c_pass", "bare_import"}
    assert st["roles"]["bare_import"]["wall_s"] > 0 and st["roles"]["bare_import"]["cpu_s"] > 0
    # the same start-up forked from the fork server and spawned (--spawn), with each role process's memory
    assert st["launcher"] == "fork" and st["spawned"]["launcher"] == "spawn" and st["spawned"]["completed"] == 1
    for row in (st, st["spawned"]):
        assert row["startup"]["first_tick"] is not None
        assert 0 < row["uss_mb_follower"] <= row["pss_mb_follower"], row
        assert row["router_read_bytes_per_tick"] is None or row["router_read_bytes_per_tick"] > 0
    assert all(st["roles"][role]["modules"] > 0 for role in ("world", "leader", "follower", "record"))
    # a role process does not import the tools behind other commands
    assert all(st["roles"][role]["tool_modules"] == [] for role in ("world", "leader", "follower", "record")), st["roles"]
    assert {(r["n"], r["engine"]) for r in res["inproc"]} >= {(1024, "vectorized"), (4, "reference")}
    assert len(res["machine"]["loadavg_at_start"]) == 3 and len(res["loadavg_at_end"]) == 3
    assert (tmp_path / "bench" / "bench.png").exists()
    md = (tmp_path / "bench" / "bench.md").read_text()
    assert md.startswith("Machine:") and "**floor**" in md and "Start-up" in md
