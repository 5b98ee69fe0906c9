"""``chatterfree resume``: a run whose world was SIGKILLed goes on from its log, in both
engines, and ends on the trajectory of the run never stopped."""

from __future__ import annotations

import json
import os
import shutil
import signal

import pytest

from chatterfree.consensus.engine import run_inproc
from chatterfree.consensus.resume import Outage
from chatterfree.consensus.scenario import load_scenario
from chatterfree.consensus.trace import trajectory_sha256
from chatterfree.recorder.runlog import load_run
from chatterfree.runtime import exits
from support.intruder import Intruder
from support.procs import role_pid, wait_gone
from support.swarm import run_cli


def kill_world_at(run, k: int) -> int:
    with Intruder(run.endpoint, run.run_id) as spy:
        spy.wait_tick(k, timeout=120)
        os.kill(role_pid(run.run_id, "world"), signal.SIGKILL)
        k_kill = spy.current_tick()
    assert not wait_gone(run.run_id, 30.0, exclude=(run.proc.pid,))
    assert run.wait(30) == exits.ABORTED
    return k_kill


def resume_both(run_dir, tmp_path) -> tuple[dict, dict]:
    """Resume a copy in each engine; their summaries."""
    copy = tmp_path / "inproc-copy"
    shutil.copytree(run_dir, copy)
    r = run_cli(["resume", str(run_dir), "--no-figures"], timeout=300)
    assert r.returncode == exits.OK, r.stdout + r.stderr
    r2 = run_cli(["resume", str(copy), "--engine", "inproc", "--no-figures"], timeout=300)
    assert r2.returncode == exits.OK, r2.stdout + r2.stderr
    return json.loads((run_dir / "summary.json").read_text()), json.loads((copy / "summary.json").read_text())


@pytest.mark.parametrize("name", ["paper", "lossy", "apf-obstacles"])
def test_a_killed_world_resumes_on_the_uninterrupted_trajectory(name, cosim, tmp_path):
    sc = load_scenario(name)
    ref = trajectory_sha256(run_inproc(sc).poses)
    run = cosim(name)
    k_kill = kill_world_at(run, 3000)
    cut = run.summary()
    assert cut["completed"] is False and cut["end_reason"] == "world_lost"
    co, ip = resume_both(run.out, tmp_path)
    print(f"\n{name}: world killed at tick >= {k_kill}, resumed at tick {co['resumed_at_tick']}; "
          f"cosim {co['trajectory_sha256'][:12]}, inproc {ip['trajectory_sha256'][:12]}, uninterrupted {ref[:12]}")
    assert 3000 <= co["resumed_at_tick"] == ip["resumed_at_tick"] <= cut["stopped_at_tick"]
    assert co["completed"] and co["log_matches_world"] and co["ticks"] == sc.ticks
    assert co["trajectory_sha256"] == ip["trajectory_sha256"] == ref
    assert (run.out / "run-2.mcap").is_file() and (run.out / "summary-1.json").is_file()
    again = load_run(run.out / "run.mcap")  # the log reader joins the segments the same way
    assert [p.name for p in again.segments] == ["run.mcap", "run-2.mcap"]
    assert trajectory_sha256(again.trace.poses) == ref
    done = run_cli(["resume", str(run.out)], timeout=60)
    assert done.returncode == exits.BAD_INPUT and "the run completed" in done.stderr


def test_resume_restores_estimates_and_an_outage_across_the_cut(short_scenario, cosim, tmp_path):
    """The `estimated` feed-forward and an injected outage that spans the resume point; killed
    twice, so the run has three segments."""
    path = short_scenario(duration=60.0, edits={"feedforward": '"estimated"'})
    sc = load_scenario(str(path))
    assert sc.feedforward == "estimated"
    # a long deadline, so that a stopped follower holds the run still (no fault) while the
    # injection is on its way and while the world is killed: the ticks do not race the test
    run = cosim(path, deadline=60.0)
    with Intruder(run.endpoint, run.run_id) as spy:
        spy.wait_tick(200, timeout=120)
        hold = role_pid(run.run_id, "follower", 1)
        os.kill(hold, signal.SIGSTOP)
        try:
            r = run_cli(["inject", "--run", run.run_id, "--connect", run.endpoint, "isolate", "3", "--for", "30"], timeout=55)
        finally:
            os.kill(hold, signal.SIGCONT)
        assert r.returncode == 0, r.stderr
        spy.wait_tick(spy.current_tick() + 300, timeout=120)
        os.kill(hold, signal.SIGSTOP)
        os.kill(role_pid(run.run_id, "world"), signal.SIGKILL)
        os.kill(hold, signal.SIGCONT)
    assert run.wait(60) == exits.ABORTED
    events = load_run(run.out / "run.mcap").trace.events
    (inj,) = [e for e in events if e["type"] == "inject"]
    outage = Outage(inj["from_tick"], inj["to_tick"], inj["op"], robot=inj["robot"])
    ref = trajectory_sha256(run_inproc(sc, outages=[outage]).poses)
    first = load_run(run.out / "run.mcap").trace.ticks
    assert outage.end is not None and outage.start < first < outage.end < sc.ticks  # the outage spans the cut

    # a second cut: the resumed swarm is killed too, and resumed again
    second = cosim(None, command=["resume", str(run.out)], console=tmp_path / "second")
    k2 = kill_world_at(second, first + 300)
    co, ip = resume_both(run.out, tmp_path)
    print(f"\nestimated + isolate 3 ticks {outage.start}..{outage.end}: cuts at {first} and >= {k2}; "
          f"{co['trajectory_sha256'][:12]} / {ip['trajectory_sha256'][:12]} vs {ref[:12]}")
    assert co["trajectory_sha256"] == ip["trajectory_sha256"] == ref
    assert (run.out / "run-3.mcap").is_file()
    assert [p.name for p in load_run(run.out / "run.mcap").segments] == ["run.mcap", "run-2.mcap", "run-3.mcap"]


def test_what_cannot_be_resumed_is_refused(tmp_path):
    missing = run_cli(["resume", str(tmp_path)], timeout=60)
    assert missing.returncode == exits.BAD_INPUT and "no run.mcap" in missing.stderr
    assert len(missing.stderr.strip().splitlines()) == 1
    (tmp_path / "run.mcap").write_bytes(b"not a log")
    junk = run_cli(["resume", str(tmp_path), "--engine", "inproc"], timeout=60)
    assert junk.returncode == exits.BAD_INPUT and "run.mcap" in junk.stderr and len(junk.stderr.strip().splitlines()) == 1
