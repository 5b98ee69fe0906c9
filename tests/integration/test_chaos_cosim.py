"""``chatterfree chaos`` and ``chatterfree reproduce`` with real processes and real Zenoh.

A fixed-seed chaos run of paper must hold every invariant; a run whose follower an outside
script kills and restarts 8 times must be reproduced, from its log alone, on its own
trajectory hash, and its summary must stay small. What was measured is printed (``pytest -s``); no timing is asserted.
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
from chatterfree.recorder.mcapfile import read_run_log
from chatterfree.runtime import exits
from chatterfree.transport import wire
from support.intruder import Intruder
from support.procs import chatterfree_cmd, role_pid, run_processes, wait_gone

pytestmark = [pytest.mark.integration, pytest.mark.timeout(400)]

# What these tests check starts once the run is under way; the start-up of 7 processes on a machine
# whose load average jumps to 100-250 (other jobs) has been seen to take longer than 30 s.
STARTUP_S = 120.0


@pytest.mark.timeout(700)  # at --speed 1 the run lasts its 60 s and more on a loaded machine; this only stops a hang
def test_a_fixed_seed_chaos_run_holds_every_invariant(tmp_path):
    out = tmp_path / "chaos"
    p = subprocess.run(chatterfree_cmd() + ["chaos", "paper", "--duration", "60", "--seed", "3", "--rate", "0",
                                            "--startup-timeout", repr(STARTUP_S), "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    print("\n" + p.stdout + p.stderr[-2000:])
    verdict = json.loads((out / "verdict.json").read_text())
    assert [v["name"] for v in verdict["invariants"]] == list(INVARIANTS)
    assert [v["name"] for v in verdict["invariants"] if not v["held"]] == [], p.stdout
    assert p.returncode == exits.OK
    executed = json.loads((out / "chaos.json").read_text())["executed"]
    assert {e["status"] for e in executed} == {"applied"}, executed  # every fault of the schedule was applied
    run_id = p.stdout.split("run id ")[1].split()[0]
    assert run_processes(run_id) == []


def test_an_outside_script_that_kills_and_restarts_a_follower_8_times_is_reproduced_with_a_small_summary(short_scenario, cosim, tmp_path):
    """Kill follower 2 and start a replacement at once, 8 times, the next kill 1 s after the robot
    is back: 8 faults and 8 outages, a summary that lists the missed controls as 8 runs and stays
    small, and reproduce gives the run's hash.

    200 s of sim time at ``--speed 4`` (the lockstep's pace: at least 50 s of wall time) leave
    room for the replacements' start-up (a few seconds each on a loaded machine, where the world
    is slower too) however idle the machine."""
    run = cosim(short_scenario(duration=200.0), deadline=2.0, extra=("--startup-timeout", repr(STARTUP_S), "--speed", "4"))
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
        code = run.wait(400)
    for proc in started:
        proc.wait(30)
    assert all(back), (back, watch.tick)
    s = run.summary()
    rcode, r = reproduce(run.out)
    size = (run.out / "summary.json").stat().st_size
    missed = s["missed_controls"]
    print(f"\n8 kills: exit {code}, faults {len(s['faults'])}, outages {len(s['outages'])}; reproduce exit {rcode}, "
          f"{r['trajectory_sha256'][:16]} vs {r['run_trajectory_sha256'][:16]}, first divergent tick {r['first_divergent_tick']}; "
          f"summary.json {size} bytes: {missed['count']} missed controls in {missed['runs_total']} runs")
    assert code == exits.DEGRADED and s["completed"]
    assert [f["robot"] for f in s["faults"]] == [2] * 8 and len(s["outages"]) == 8
    assert rcode == exits.OK and r["matches"] and r["run_trajectory_sha256"] == s["trajectory_sha256"]
    assert json.loads((run.out / "reproduced" / "summary.json").read_text())["trajectory_sha256"] == s["trajectory_sha256"]
    # the missed controls are runs, one per outage, not one entry per tick (the earlier format
    # was about 1 MB for the ~20,000 missed ticks of a longer run of this kind)
    assert size < 20_000
    assert missed["runs_total"] == 8 == len(missed["runs"]) and sum(m["count"] for m in missed["runs"]) == missed["count"] > 0
    assert all(m["robot"] == 2 and m["count"] == m["to_tick"] - m["from_tick"] for m in missed["runs"])
    # each run is its outage, as far as the controls go: to the tick the robot is back, from the
    # tick it is marked dead, or from the next one where its control of that tick had come in
    # before its process's token went (it was sent, so it is no missed control; the robot is out
    # for that tick all the same, and the world applied (0, 0))
    applied = [wire.decode(payload, wire.Applied) for topic, _t, payload in read_run_log(run.out / "run.mcap").wire if topic == "applied"]
    cmd, applied_u = {a.k: a.cmd[1] for a in applied}, {a.k: a.u[1] for a in applied}  # robot 2's sent and applied control
    for m, o in zip(missed["runs"], s["outages"], strict=True):
        assert m["to_tick"] == o["to_tick"], (m, o)
        assert m["from_tick"] == o["from_tick"] + (1 if cmd[o["from_tick"]] is not None else 0), (m, o, cmd[o["from_tick"]])
        assert tuple(applied_u[o["from_tick"]]) == (0.0, 0.0)  # out from the fault tick on, whatever it sent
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
