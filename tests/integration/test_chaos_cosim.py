"""``chatterfree chaos`` and ``chatterfree reproduce`` with real processes and real Zenoh.

A fixed-seed chaos run of paper must hold every invariant; a run whose follower an outside
script kills and restarts 8 times must be reproduced, from its log alone, on its own
trajectory hash. What was measured is printed (``pytest -s``); no timing is asserted.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest

from chatterfree.orchestrator.chaos.execute import ClockWatch
from chatterfree.orchestrator.chaos.verdict import INVARIANTS
from chatterfree.orchestrator.reproduce import reproduce
from chatterfree.runtime import exits
from support.intruder import Intruder
from support.procs import chatterfree_cmd, role_pid, run_processes, wait_gone

pytestmark = [pytest.mark.integration, pytest.mark.timeout(400)]

# What these tests check starts once the run is under way; the start-up of 7 processes on a machine
# whose load average jumps to 100-250 (other jobs) has been seen to take longer than 30 s.
STARTUP_S = 120.0


def test_a_fixed_seed_chaos_run_holds_every_invariant(tmp_path):
    out = tmp_path / "chaos"
    p = subprocess.run(chatterfree_cmd() + ["chaos", "paper", "--duration", "60", "--seed", "3", "--rate", "0",
                                            "--startup-timeout", repr(STARTUP_S), "--out", str(out)],
                       capture_output=True, text=True, timeout=360)
    print("\n" + p.stdout + p.stderr[-2000:])
    verdict = json.loads((out / "verdict.json").read_text())
    assert [v["name"] for v in verdict["invariants"]] == list(INVARIANTS)
    assert [v["name"] for v in verdict["invariants"] if not v["held"]] == [], p.stdout
    assert p.returncode == exits.OK
    executed = json.loads((out / "chaos.json").read_text())["executed"]
    assert {e["status"] for e in executed} == {"applied"}, executed  # every fault of the schedule was applied
    run_id = p.stdout.split("run id ")[1].split()[0]
    assert run_processes(run_id) == []


def test_an_outside_script_that_kills_and_restarts_a_follower_8_times_is_reproduced(short_scenario, cosim, tmp_path):
    """Kill follower 2 and start a replacement at once, 8 times, the next kill 1 s after the robot
    is back: 8 faults and 8 outages, and reproduce gives the run's hash. 150 s of sim time leave
    room for the replacements' start-up (a few seconds each on a loaded machine)."""
    run = cosim(short_scenario(duration=150.0), deadline=2.0, extra=("--startup-timeout", repr(STARTUP_S)))
    started = []
    watch = ClockWatch()
    with Intruder(run.endpoint, run.run_id) as spy:
        spy.session.declare_subscriber(spy.head + "clock", watch.on_clock)
        spy.wait_tick(200, timeout=STARTUP_S + 30)
        back = []
        for n in range(8):
            os.kill(started[-1].pid if started else role_pid(run.run_id, "follower", 2), signal.SIGKILL)
            with open(tmp_path / f"replacement-{n}.log", "wb") as log:
                started.append(subprocess.Popen(chatterfree_cmd() + ["follower", "--run", run.run_id, "--connect", run.endpoint,
                                                                     "--id", "2"], stdout=log, stderr=subprocess.STDOUT))
            out = watch.wait(watch.tick + 1, 30, robot=2, alive=False)  # marked dead
            back.append(out and watch.wait(watch.tick + 1, 60, robot=2))  # readmitted: the next kill is a fault of its own
            time.sleep(1.0)
        code = run.wait(240)
    for proc in started:
        proc.wait(30)
    assert all(back), back
    s = run.summary()
    rcode, r = reproduce(run.out)
    print(f"\n8 kills: exit {code}, faults {len(s['faults'])}, outages {len(s['outages'])}; reproduce exit {rcode}, "
          f"{r['trajectory_sha256'][:16]} vs {r['run_trajectory_sha256'][:16]}, first divergent tick {r['first_divergent_tick']}")
    assert code == exits.DEGRADED and s["completed"]
    assert [f["robot"] for f in s["faults"]] == [2] * 8 and len(s["outages"]) == 8
    assert rcode == exits.OK and r["matches"] and r["run_trajectory_sha256"] == s["trajectory_sha256"]
    assert json.loads((run.out / "reproduced" / "summary.json").read_text())["trajectory_sha256"] == s["trajectory_sha256"]
    assert wait_gone(run.run_id, 30) == []


def test_a_chaos_run_that_is_terminated_leaves_nothing_behind(tmp_path):
    """SIGTERM while the faults are being applied: exit 5, every process we or the run started gone."""
    out = tmp_path / "chaos"
    with open(tmp_path / "chaos.stdout", "wb") as log:
        proc = subprocess.Popen(chatterfree_cmd() + ["chaos", "paper", "--duration", "60", "--seed", "5", "--rate", "0",
                                                     "--startup-timeout", repr(STARTUP_S), "--out", str(out)],
                                stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        end = time.monotonic() + STARTUP_S + 30
        found = None
        while time.monotonic() < end and proc.poll() is None:  # until the first fault has been applied
            if (out / "run" / "logs" / "world.log").is_file() and "run id" in (tmp_path / "chaos.stdout").read_text():
                run_id = (tmp_path / "chaos.stdout").read_text().split("run id ")[1].split()[0]
                if any("--id" in p.cmdline() and p.pid != proc.pid for p in run_processes(run_id)):
                    found = run_id
                    break
            time.sleep(0.2)
        assert found is not None, (tmp_path / "chaos.stdout").read_text()
        time.sleep(8.0)  # the schedule under way (its first fault starts at tick 300)
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    print(f"\nchaos terminated: exit {code}; {(tmp_path / 'chaos.stdout').read_text().strip().splitlines()[-1]}")
    assert code == exits.INTERRUPTED
    assert wait_gone(found, 30) == []
