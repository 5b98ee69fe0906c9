"""Robots in the loop, black-box: ``chatterfree run --realtime --plant ros2`` drives simulated ROS 2
robots (``examples/ros2_unicycle.py``: only zenoh and rosbags, rmw_zenoh keys, tokens and
attachments) over real Zenoh on loopback, each in its own OS process. The robots write what
they received (``--report``) when they exit."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
import zenoh.handlers

from chatterfree.consensus.engine import initial_poses
from chatterfree.consensus.scenario import load_scenario
from chatterfree.orchestrator.launch.harness import CosimProcess
from chatterfree.runtime import exits
from chatterfree.transport import keys
from chatterfree.transport.session import free_tcp_endpoint, open_session
from support.swarm import new_run_id, write_short_scenario

pytestmark = pytest.mark.integration

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "ros2_unicycle.py"
# seven processes start on two shared cores; their start-up is CPU-bound (about 0.35 CPU s each)
STARTUP_S = 240.0
# apf-obstacles with the leader's goal at x = 4 m instead of 24 m: the same robots, limits, law
# and 0.5 m/s leader, which covers the 4 m in 8 s at full speed (slowing at its goal), so 20 s
# (2,000 ticks, so 2,000 Twists per robot) see it move, stop, and the formation converge: in
# process, its final error is 4.5e-5 m, and 0.010, 0.025, 0.043 m with a delay of 1, 2, 3 ticks
# (`chatterfree delays` on this file). The full scenario (80 s) is measured by hand (docs/ros2.md).
SHORT = {"duration": "20.0", "goal": "[4.0, 0.0]"}
MAX_OVERRUN_SHARE = 0.05  # a world that overran more ticks than this did not run in real time
MAX_POSE_AGE_MS = 50.0  # five ticks: poses older than this at the 95th percentile are a starved machine's


def load_factor() -> float:
    """Runnable processes per core (the 1-minute load average): what starves a process here."""
    return max(1.0, os.getloadavg()[0] / (os.cpu_count() or 1))


def wait_listening(endpoint: str, run: CosimProcess, timeout: float) -> None:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert run.poll() is None, f"the run ended before its router came up: {run.stderr}"
        try:
            socket.create_connection((host, int(port)), timeout=1.0).close()
            return
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"the world's router did not come up on {endpoint} in {timeout:g} s")


class Robots:
    """Simulated ROS 2 robots, one process each, at the scenario's initial poses."""

    def __init__(self, tmp: Path, endpoint: str, scenario: Path, ids: list[int], timeout: float = 0.5) -> None:
        poses = initial_poses(load_scenario(str(scenario)))
        self.reports = {i: tmp / f"robot{i}.json" for i in ids}
        self.procs: dict[int, subprocess.Popen] = {}
        for i in ids:
            x, y, th = (float(v) for v in poses[i - 1])
            log = open(tmp / f"robot{i}.log", "w")
            self.procs[i] = subprocess.Popen(
                [sys.executable, str(EXAMPLE), "--connect", endpoint, "--id", str(i), f"--pose={x!r},{y!r},{th!r}",
                 "--timeout", str(timeout), "--report", str(self.reports[i])],
                stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
            log.close()

    def wait_run(self, run: CosimProcess, timeout: float) -> int:
        """The run's exit code, once it ends (within ``timeout`` s); a robot that dies first fails the test."""
        end = time.monotonic() + timeout
        while (code := run.poll()) is None:
            dead = {i: p.returncode for i, p in self.procs.items() if p.poll() is not None}
            assert not dead, f"robots exited during the run: {dead}"
            assert time.monotonic() < end, f"the run did not end in {timeout:g} s"
            time.sleep(0.2)
        return code

    def stop(self) -> dict[int, dict]:
        """SIGTERM every robot (SIGCONT first: one may be stopped); what each received."""
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
        return {i: json.loads(path.read_text()) for i, path in self.reports.items() if path.exists()}

    def kill(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(10)


def start(tmp: Path, scenario: Path, *flags: str, startup: float = STARTUP_S) -> tuple[CosimProcess, str]:
    endpoint = free_tcp_endpoint()
    run = CosimProcess(scenario, tmp / "out", "--realtime", "--plant", "ros2", "--no-figures", "--quiet",
                       "--startup-timeout", f"{startup:g}", *flags, run_id=new_run_id("plant"), listen=endpoint)
    return run, endpoint


@contextlib.contextmanager
def robots_run(tmp: Path, scenario: Path, ids: list[int], *flags: str,
               startup: float = STARTUP_S) -> Iterator[tuple[CosimProcess, str, Robots]]:
    """The run and the robots ``ids``, started once its router listens; both gone at the end."""
    run, endpoint = start(tmp, scenario, *flags, startup=startup)
    robots = None
    try:
        wait_listening(endpoint, run, startup)
        robots = Robots(tmp, endpoint, scenario, ids)
        yield run, endpoint, robots
    finally:
        run.kill()
        if robots is not None:
            robots.kill()


def wait_first_tick(run: CosimProcess, endpoint: str, timeout: float) -> None:
    """Until the world's clock of some tick goes out (a plain Zenoh client of the run's router)."""
    session = open_session(mode="client", connect=[endpoint], open_timeout=10.0)
    try:
        sub = session.declare_subscriber(keys.clock(run.run_id), zenoh.handlers.RingChannel(1))
        end = time.monotonic() + timeout
        while sub.try_recv() is None:
            assert time.monotonic() < end, f"no tick in {timeout:g} s"
            assert run.poll() is None, run.stderr
            time.sleep(0.05)
    finally:
        session.close()


def test_apf_obstacles_drives_four_ros2_robots_to_formation(tmp_path):
    scenario = write_short_scenario(tmp_path / "apf.toml", name="apf-obstacles", edits=SHORT)
    with robots_run(tmp_path, scenario, [1, 2, 3, 4]) as (run, _endpoint, robots):
        code = robots.wait_run(run, 2 * STARTUP_S + 60)
        got = robots.stop()
    summary = run.summary()
    assert summary is not None, run.stderr
    assert code in (exits.OK, exits.DEGRADED), (code, run.stdout, run.stderr)
    assert summary["completed"], summary["end_reason"]
    assert sorted(got) == [1, 2, 3, 4]
    for i, rep in got.items():
        assert rep["twists"] > 1000, (i, rep)
        assert rep["last_twist"] == [0.0, 0.0], (i, rep)
        assert rep["rejected"] == {}, (i, rep)
    plant = summary["plant"]
    assert plant["kind"] == "ros2" and plant["stopped"] == "completed"
    for r in plant["per_robot"]:
        assert r["twists"] == 2001  # 2,000 ticks and the zero Twist at the end
        assert 0 < r["odometry"] <= got[r["robot"]]["odometry"]  # taken: at most what the robot published
        age = r["pose_age"]
        assert age["count"] == 2001 and 0 <= age["median_ms"] <= age["p95_ms"] <= age["max_ms"]  # every tick's and the final
    assert got[1]["twists"] <= plant["per_robot"][0]["twists"]
    # Convergence is a claim about a machine that keeps real time: the robots move on the wall
    # clock, so a world that overran its ticks, or poses many ticks old, are a slower plant and
    # a longer delay than the law was tuned for (docs/ros2.md, "The pose age is a communication delay")
    overruns, age = summary["realtime"]["world"]["overruns"], plant["pose_age"]["p95_ms"]
    if overruns > MAX_OVERRUN_SHARE * summary["ticks"] or age > MAX_POSE_AGE_MS:
        pytest.skip(f"the machine did not keep real time in this run: {overruns} of {summary['ticks']} ticks overran, pose "
                    f"age p95 {age:.0f} ms (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores); final "
                    f"formation error {summary['final_formation_error']:.3g} m")
    assert summary["final_formation_error"] < 0.1, summary["final_formation_error"]


def test_a_robot_that_never_sends_odometry_aborts_the_start_up_naming_it(tmp_path):
    scenario = write_short_scenario(tmp_path / "apf.toml", name="apf-obstacles", edits=SHORT)
    # robots 1-3 (one process each, one or two CPU seconds to start) must be there well within
    # the start-up timeout, whatever the load: 10 s per runnable process per core (at least 30 s,
    # at most STARTUP_S)
    startup = min(STARTUP_S, max(30.0, 10.0 * load_factor()))
    with robots_run(tmp_path, scenario, [1, 2, 3], startup=startup) as (run, _endpoint, robots):
        code = robots.wait_run(run, 3 * startup + 60)
        robots.stop()
    world_log = (tmp_path / "out" / "logs" / "world.log").read_text()
    assert code == exits.ABORTED, (code, run.stdout, run.stderr)
    line = next(ln for ln in world_log.splitlines() if "start-up timed out" in ln)
    assert "odometry of robot 4" in line, line
    assert all(f"odometry of robot {i}" not in line for i in (1, 2, 3)), line


def test_a_stopped_robot_is_a_fault_and_every_end_stops_every_robot(tmp_path):
    """SIGSTOP robot 2 past --deadline: it is out (odometry_stale); then SIGINT to the run: every
    robot's last Twist is zero."""
    scenario = write_short_scenario(tmp_path / "apf.toml", name="apf-obstacles", edits={**SHORT, "duration": "120.0"})
    # a process runs at least every few ms per runnable process on its core: no odometry for this
    # long (over ten times that, and a second more) means a stopped robot, not a starved one
    deadline = 1.0 + 0.05 * load_factor()
    with robots_run(tmp_path, scenario, [1, 2, 3, 4], "--deadline", f"{deadline:g}") as (run, endpoint, robots):
        wait_first_tick(run, endpoint, 2 * STARTUP_S)
        robots.procs[2].send_signal(signal.SIGSTOP)
        time.sleep(2 * deadline + 1.0)
        robots.procs[2].send_signal(signal.SIGCONT)
        time.sleep(1.0)
        run.proc.send_signal(signal.SIGINT)
        code = run.wait(120)
        got = robots.stop()
    summary = run.summary()
    assert code == exits.INTERRUPTED, (code, run.stdout, run.stderr)
    assert summary is not None
    faults = [f for f in summary["faults"] if f.get("robot") == 2]
    assert faults and faults[0]["cause"] == "odometry_stale", summary["faults"]
    assert summary["plant"]["per_robot"][1]["stale_faults"] >= 1
    assert summary["plant"]["stopped"] == "interrupted"
    assert sorted(got) == [1, 2, 3, 4]
    for i, rep in got.items():
        assert rep["last_twist"] == [0.0, 0.0], (i, rep)
