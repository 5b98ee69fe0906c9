"""Process faults of a running co-simulation, with real processes and real Zenoh.

Each test kills, stops or duplicates one process (found in the process table by its command
line) and checks what the world detects, what the run does, what is recorded and the exit
code. Figures are printed (``pytest -s``) and tabulated in docs/faults.md. No test asserts a
timing: a loaded machine only makes them slower.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
from mcap.reader import make_reader

from chatterfree.consensus.engine import run_inproc
from chatterfree.consensus.scenario import load_scenario
from chatterfree.consensus.trace import trajectory_sha256
from chatterfree.recorder.runlog import load_run
from chatterfree.runtime import exits
from chatterfree.transport import wire
from support.intruder import Intruder
from support.procs import chatterfree_cmd, role_pid, run_processes, wait_gone
from support.swarm import inproc_hash

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]


def wire_msgs(path, kind: type[wire.Message]) -> list:
    run = load_run(path)
    return [wire.decode(p, kind) for topic, _t, p in run.log.wire if topic == kind.KIND]


@contextmanager
def under_way(run, tick: int) -> Iterator[Intruder]:
    """An Intruder following ``run`` once its clock has reached ``tick`` (90 s at most)."""
    with Intruder(run.endpoint, run.run_id) as spy:
        spy.wait_tick(tick, timeout=90)
        yield spy


def follower_cmd(run, i: int, *extra: str) -> list[str]:
    return chatterfree_cmd() + ["follower", "--run", run.run_id, "--connect", run.endpoint, "--id", str(i), *extra]


def test_follower_sigkill_stops_the_robot_and_the_run_goes_on(short_scenario, cosim):
    run = cosim(short_scenario(duration=8.0))
    with under_way(run, 200) as spy:
        k_kill = spy.current_tick()
        os.kill(role_pid(run.run_id, "follower", 2), signal.SIGKILL)
        code = run.wait(120)
    s = run.summary()
    print(f"\nfollower SIGKILL at tick >= {k_kill}: faults {s['faults']}; exit {code}")
    assert code == exits.DEGRADED, run.stdout
    assert s["completed"] and s["end_reason"] == "completed" and s["log_matches_world"]
    (f,) = s["faults"]
    assert (f["robot"], f["cause"]) == (2, "process_exited") and f["tick"] >= k_kill
    procs = {(p["role"], p["id"]): p["exit_code"] for p in s["processes"]}
    assert procs.pop(("follower", 2)) == -signal.SIGKILL
    assert set(procs.values()) == {exits.DEGRADED}  # every other process ends with the run's code
    # the policy: stopped from the fault's tick on, and marked dead in the clock
    applied = [m for m in wire_msgs(run.out / "run.mcap", wire.Applied) if m.k >= f["tick"]]
    assert applied and all(m.u[1] == (0.0, 0.0) and m.cmd[1] is None for m in applied)
    clocks = [m for m in wire_msgs(run.out / "run.mcap", wire.Clock) if m.k > f["tick"]]
    assert clocks and all(m.alive == (True, False, True, True) for m in clocks)
    assert s["missed_controls"]["count"] == s["ticks"] - f["tick"]


@pytest.mark.parametrize("how", ["sigkill_and_replace", "sigstop_3s"])
def test_a_robot_that_comes_back_rejoins(how, short_scenario, cosim, tmp_path):
    """Kill follower 2 at t ~ 3 s and start a replacement, or stop it 3 s and continue it: the
    summary shows the outage and the rejoin, robot 2 converges, the run is degraded (exit 3).
    The robot stands still while it is out, so it rejoins far behind: the full 60 s of paper."""
    run = cosim(short_scenario(duration=60.0), deadline=2.0)  # below the 3 s stop, far above a loaded machine's scheduling delay
    replacement = None
    with under_way(run, 300) as spy:
        pid = role_pid(run.run_id, "follower", 2)
        k_out = spy.current_tick()
        if how == "sigkill_and_replace":
            os.kill(pid, signal.SIGKILL)
            time.sleep(0.5)
            log = open(tmp_path / "replacement.log", "wb")
            replacement = subprocess.Popen(follower_cmd(run, 2), stdout=log, stderr=subprocess.STDOUT)
        else:
            os.kill(pid, signal.SIGSTOP)
            time.sleep(3.0)
            os.kill(pid, signal.SIGCONT)
        code = run.wait(180)
    if replacement is not None:
        replacement.wait(30)
    s = run.summary()
    robot2 = next(r for r in s["per_robot"] if r["robot"] == 2)
    print(f"\n{how} at tick >= {k_out}: outages {s['outages']}, faults {[(f['robot'], f['cause'], f['tick']) for f in s['faults']]}, "
          f"robot 2 final error {robot2['final_error']:.3g} m, exit {code}")
    assert code == exits.DEGRADED
    assert s["completed"] and s["end_reason"] == "completed"
    (outage,) = s["outages"]
    assert outage["robot"] == 2 and k_out <= outage["from_tick"] < outage["to_tick"] < s["ticks"]
    assert [f["robot"] for f in s["faults"]] == [2]
    assert robot2["final_error"] < 0.05
    rejoined = [e for e in wire_msgs(run.out / "run.mcap", wire.Event) if e.type == "rejoined"]
    assert [(e.detail["robot"], e.detail["from_tick"], e.detail["to_tick"]) for e in rejoined] == [
        (2, outage["from_tick"], outage["to_tick"])]
    if replacement is not None:
        assert replacement.returncode == exits.DEGRADED  # the replacement ends with the run's code


def test_a_second_controller_for_a_robot_is_refused(short_scenario, cosim, tmp_path):
    """The run is far longer than the duplicate's start-up on any machine; once the duplicate has
    been refused the run is interrupted, and the ticks it did equal the in-process run's."""
    sc = short_scenario(duration=600.0)
    run = cosim(sc)
    with under_way(run, 100):
        dup = subprocess.run(follower_cmd(run, 2), capture_output=True, text=True, timeout=120)
        run.proc.send_signal(signal.SIGINT)
        code = run.wait(60)
    print(f"\nduplicate --id 2: exit {dup.returncode}: {dup.stderr.strip()}")
    assert dup.returncode == exits.BAD_INPUT
    assert "robot 2 already has a controller (zid" in dup.stderr and len(dup.stderr.strip().splitlines()) == 1
    s = run.summary()
    assert code == exits.INTERRUPTED and s["intrusions"] == [] and not s["faults"]
    k = s["stopped_at_tick"]
    assert 100 <= k < load_scenario(str(sc)).ticks
    done: list[int] = []
    ref = run_inproc(load_scenario(str(sc)), progress=done.append, stop=lambda: len(done) >= k)
    assert ref.ticks == k and s["trajectory_sha256"] == trajectory_sha256(ref.poses)


@pytest.mark.parametrize("role", ["leader", "world", "record"])
def test_core_process_sigkill_aborts_everything(role, short_scenario, cosim):
    run = cosim(short_scenario(duration=30.0))
    with under_way(run, 1) as spy:
        t_first = time.monotonic()
        spy.wait_tick(500, timeout=90)
        time.sleep(max(0.0, t_first + 2.5 - time.monotonic()))  # > 2 s of recording: closed chunks
        k_kill = spy.current_tick()
        os.kill(role_pid(run.run_id, role), signal.SIGKILL)
        left = wait_gone(run.run_id, 30.0, exclude=(run.proc.pid,))
    assert not left, f"still running 30 s after SIGKILL of {role}: {left}"
    code = run.wait(30)
    print(f"\n{role} SIGKILL at tick >= {k_kill}: exit {code}")
    assert code == exits.ABORTED
    s = run.summary()
    assert s["completed"] is False
    loaded = load_run(run.out / "run.mcap")
    clocks = sorted(m.k for m in wire_msgs(run.out / "run.mcap", wire.Clock))
    assert clocks and clocks == list(range(len(clocks)))
    if role == "record":
        assert loaded.log.recovered  # the recorder died: no summary section, streamed up to the last chunk
        assert "recorder exited" in s.get("summary_missing", "")
    else:
        assert not loaded.log.recovered
        assert s["end_reason"] == ("leader_lost" if role == "leader" else "world_lost")
        assert k_kill <= max(clocks)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_to_orchestrator_stops_everything(sig, short_scenario, cosim):
    run = cosim(short_scenario(duration=10.0))
    with under_way(run, 200) as spy:
        k_sig = spy.current_tick()
        run.proc.send_signal(sig)
        left = wait_gone(run.run_id, 30.0, exclude=(run.proc.pid,))
    assert not left, f"children still running 30 s after {sig.name}: {left}"
    code = run.wait(30)
    print(f"\n{sig.name} to chatterfree run at tick >= {k_sig}: exit {code}")
    assert code == exits.INTERRUPTED
    with open(run.out / "run.mcap", "rb") as f:
        assert make_reader(f).get_summary() is not None
    s = run.summary()
    assert s["completed"] is False and s["end_reason"] == "interrupted" and s["stopped_at_tick"] >= k_sig
    assert not run_processes(run.run_id)


def test_orchestrator_sigkill_children_follow(short_scenario, cosim):
    """PR_SET_PDEATHSIG: a SIGKILLed orchestrator's children get SIGTERM and stop cleanly."""
    run = cosim(short_scenario(duration=10.0))
    with under_way(run, 200):
        run.proc.kill()
        left = wait_gone(run.run_id, 30.0)
    assert not left, left
    assert run.wait(30) == -signal.SIGKILL
    with open(run.out / "run.mcap", "rb") as f:
        assert make_reader(f).get_summary() is not None
    assert run.summary()["end_reason"] == "interrupted"


def test_a_paused_world_marks_nobody_dead(short_scenario, cosim, tmp_path):
    """The world stopped for 3 s with a 2 s deadline: the controls waiting for it when it
    continues are taken before the deadline is judged, so no on-time robot is lost."""
    sc = short_scenario(duration=10.0)
    ref = inproc_hash(sc, tmp_path)
    run = cosim(sc, deadline=2.0)
    with under_way(run, 300):
        pid = role_pid(run.run_id, "world")
        os.kill(pid, signal.SIGSTOP)
        time.sleep(3.0)
        os.kill(pid, signal.SIGCONT)
        code = run.wait(120)
    s = run.summary()
    print(f"\nworld paused 3 s: exit {code}, faults {s['faults']}, outages {s['outages']}")
    assert code == exits.OK and s["faults"] == [] and s["outages"] == []
    assert s["trajectory_sha256"] == ref


@pytest.mark.parametrize("delay, stall, extra", [(0.7, 4.0, ("--no-record",)), (3.0, 15.0, ())])
def test_a_stalled_recorder_loses_no_tick(delay, stall, extra, short_scenario, cosim, tmp_path):
    """The recorder stopped right after its start (summary only), or for 15 s mid-run: the
    world goes on (its per-tick keys never block), the recorder gets back every tick it missed
    from the world's cache, and the summary is complete with the in-process hash."""
    sc = short_scenario(duration=20.0)
    ref = inproc_hash(sc, tmp_path)
    run = cosim(sc, extra=extra)
    pid = role_pid(run.run_id, "record", timeout=60)
    time.sleep(delay)
    os.kill(pid, signal.SIGSTOP)
    time.sleep(stall)
    os.kill(pid, signal.SIGCONT)
    code = run.wait(180)
    s = run.summary()
    print(f"\nrecorder stopped {stall:g} s, {delay:g} s after its start: exit {code}, ticks {s['ticks']}, "
          f"missing {s['missing_ticks'][:5]}, {s['ticks_per_s']:.0f} ticks/s")
    assert code == exits.OK, run.stdout
    assert s["completed"] and s["log_matches_world"] and s["missing_ticks"] == []
    assert s["trajectory_sha256"] == ref


def test_startup_timeout_names_who_never_came(short_scenario, tmp_path):
    """A scenario served to a world whose followers never start: the run ends at tick 0,
    the summary says startup_timeout and names the missing processes, exit 4."""
    from support.swarm import CosimRun

    sc = short_scenario(duration=2.0)
    # spawned (--spawn): a follower forked from the fork server has nothing left to import and
    # declares its token within milliseconds, before it could be stopped from here
    run = CosimRun(sc, tmp_path / "st", extra=("--startup-timeout", "6", "--spawn"))
    try:
        # stop every follower as soon as it exists: they never declare their tokens in time
        end = time.monotonic() + 60
        stopped: set[int] = set()
        while time.monotonic() < end and len(stopped) < 4 and run.proc.poll() is None:
            for p in run_processes(run.run_id):
                try:
                    if "follower" in p.cmdline() and p.pid not in stopped:
                        p.send_signal(signal.SIGSTOP)
                        stopped.add(p.pid)
                except Exception:
                    pass
            time.sleep(0.01)
        code = run.wait(120)
    finally:
        run.kill_everything()
    s = run.summary()
    print(f"\nstart-up timeout: exit {code}, {s.get('end_reason')}, stdout {run.stdout[-300:]!r}")
    assert code == exits.ABORTED and s["completed"] is False and s["end_reason"] == "startup_timeout"
    assert {"follower/1", "follower/2", "follower/3", "follower/4"} <= set(s["startup_missing"])
    assert "stopped at tick 0" in run.stdout and "startup_timeout" in run.stdout
