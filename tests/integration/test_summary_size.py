"""A summary that stays small: eight restarts of one follower during a long run.

An outside process (this test) kills follower 2 and starts a replacement, eight times, each
kill 1 s after the previous replacement rejoined. The summary lists the missed controls as
eight runs with their total, and stays under 20 kB (one entry per missed tick, the earlier
format, was about 1 MB for the ~20,000 missed ticks such a run has here).
"""

from __future__ import annotations

import os
import signal
import subprocess
import time

import msgpack
import pytest

from chatterfree.recorder.mcapfile import read_run_log
from chatterfree.transport import wire
from support.intruder import Intruder
from support.procs import chatterfree_cmd, role_pid

pytestmark = pytest.mark.integration

RESTARTS = 8


@pytest.mark.timeout(2400)
def test_eight_restarts_of_one_follower_give_a_small_summary(short_scenario, cosim):
    # 600 s of sim time: at the 400 ticks/s of an idle machine the run lasts 150 s, which the eight
    # restarts (each a replacement's start-up, its rejoin and 2 s of waits) must fit in
    run = cosim(short_scenario(duration=600.0), deadline=2.0, extra=("--startup-timeout", "120"))
    replacements: list[subprocess.Popen] = []

    def rejoined(spy: Intruder) -> int:
        return sum(1 for _t, p in list(spy.captured.get("event", [])) if msgpack.unpackb(p).get("type") == "rejoined")

    try:
        with Intruder(run.endpoint, run.run_id, capture=("event",)) as spy:
            spy.wait_tick(300, timeout=180)
            for i in range(RESTARTS):
                os.kill(role_pid(run.run_id, "follower", 2, timeout=60), signal.SIGKILL)
                time.sleep(1.0)
                replacements.append(subprocess.Popen(chatterfree_cmd() + ["follower", "--run", run.run_id, "--connect", run.endpoint,
                                                                          "--id", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
                end = time.monotonic() + 120
                while rejoined(spy) < i + 1 and time.monotonic() < end:
                    time.sleep(0.1)
                assert rejoined(spy) == i + 1, f"restart {i + 1}: no rejoin within 120 s"
                time.sleep(1.0)
            assert run.wait(1800) == 3  # degraded: faults and outages
    finally:
        for r in replacements:
            if r.poll() is None:
                r.kill()
            r.wait(60)
    s = run.summary()
    size = (run.out / "summary.json").stat().st_size
    missed = s["missed_controls"]
    print(f"summary.json {size} bytes: {missed['count']} missed controls in {missed['runs_total']} runs, {len(s['outages'])} outages")
    assert size < 20_000
    assert len(s["outages"]) == RESTARTS and missed["runs_total"] == RESTARTS == len(missed["runs"])
    assert sum(r["count"] for r in missed["runs"]) == missed["count"] > 0
    assert all(r["robot"] == 2 and r["count"] == r["to_tick"] - r["from_tick"] for r in missed["runs"])
    # each run is the outage the world reported, as far as the controls go: to the tick the robot is
    # back, from the tick it is marked dead, or from the next one where its control of that tick had
    # come in before its process's token went (it was sent, so it is no missed control; the robot is
    # out for that tick all the same, and the world applied (0, 0))
    applied = [wire.decode(payload, wire.Applied) for topic, _t, payload in read_run_log(run.out / "run.mcap").wire if topic == "applied"]
    cmd, applied_u = {a.k: a.cmd[1] for a in applied}, {a.k: a.u[1] for a in applied}  # robot 2's sent and applied control
    for r, o in zip(missed["runs"], s["outages"], strict=True):
        assert r["to_tick"] == o["to_tick"], (r, o)
        sent_in_fault_tick = cmd[o["from_tick"]] is not None
        assert r["from_tick"] == o["from_tick"] + (1 if sent_in_fault_tick else 0), (r, o, cmd[o["from_tick"]])
        assert tuple(applied_u[o["from_tick"]]) == (0.0, 0.0)  # out from the fault tick on, whatever it sent
