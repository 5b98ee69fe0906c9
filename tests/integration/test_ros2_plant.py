"""Robots in the loop, black-box: ``chatterfree run --realtime --plant ros2`` drives simulated ROS 2
robots (``examples/ros2_unicycle.py``: only zenoh and rosbags, rmw_zenoh keys, tokens and
attachments) over real Zenoh on loopback, each in its own OS process. The robots write what
they received (``--report``) when they exit."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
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
# and 0.5 m/s leader, which reaches its goal after about 9 s, so 20 s (2,000 ticks, so 2,000
# Twists per robot) see it move, stop, and the formation converge. The full scenario (80 s) is
# measured by hand (docs/ros2.md).
SHORT = {"duration": "20.0", "goal": "[4.0, 0.0]"}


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
    run, endpoint = start(tmp_path, scenario)
    robots = None
    try:
        wait_listening(endpoint, run, STARTUP_S)
        robots = Robots(tmp_path, endpoint, scenario, [1, 2, 3, 4])
        code = robots.wait_run(run, 2 * STARTUP_S + 60)
        got = robots.stop()
    finally:
        run.kill()
        if robots is not None:
            robots.kill()
    summary = run.summary()
    assert summary is not None, run.stderr
    assert code in (exits.OK, exits.DEGRADED), (code, run.stdout, run.stderr)
    assert summary["completed"] and summary["final_formation_error"] < 0.1, summary["final_formation_error"]
    assert sorted(got) == [1, 2, 3, 4]
    for i, rep in got.items():
        assert rep["twists"] > 1000, (i, rep)
        assert rep["last_twist"] == [0.0, 0.0], (i, rep)
        assert rep["rejected"] == {}, (i, rep)
    plant = summary["plant"]
    assert plant["kind"] == "ros2" and plant["stopped"] == "completed"
    for r in plant["per_robot"]:
        assert r["twists"] == 2001 and r["odometry"] > 1000  # 2,000 ticks and the zero Twist at the end
        assert r["pose_age"]["count"] >= 2000 and r["pose_age"]["max_ms"] is not None
    assert got[1]["twists"] <= plant["per_robot"][0]["twists"]


def test_a_robot_that_never_sends_odometry_aborts_the_start_up_naming_it(tmp_path):
    scenario = write_short_scenario(tmp_path / "apf.toml", name="apf-obstacles", edits=SHORT)
    startup = 30.0 * load_factor()  # the start-up of seven processes, under this machine's load
    run, endpoint = start(tmp_path, scenario, startup=startup)
    robots = None
    try:
        wait_listening(endpoint, run, startup)
        robots = Robots(tmp_path, endpoint, scenario, [1, 2, 3])
        code = robots.wait_run(run, 3 * startup + 60)
        robots.stop()
    finally:
        run.kill()
        if robots is not None:
            robots.kill()
    world_log = (tmp_path / "out" / "logs" / "world.log").read_text()
    assert code == exits.ABORTED, (code, run.stdout, run.stderr)
    line = next(ln for ln in world_log.splitlines() if "start-up timed out" in ln)
    assert "odometry of robot 4" in line, line
    assert all(f"odometry of robot {i}" not in line for i in (1, 2, 3)), line


def test_a_stopped_robot_is_a_fault_and_every_end_stops_every_robot(tmp_path):
    """SIGSTOP robot 2 past --deadline: it is out (odometry_stale); then SIGINT to the run: every
    robot's last Twist is zero."""
    scenario = write_short_scenario(tmp_path / "apf.toml", name="apf-obstacles", edits={**SHORT, "duration": "120.0"})
    deadline = 1.0 + load_factor()  # no odometry for this long under this load means a stopped robot
    run, endpoint = start(tmp_path, scenario, "--deadline", f"{deadline:g}")
    robots = None
    try:
        wait_listening(endpoint, run, STARTUP_S)
        robots = Robots(tmp_path, endpoint, scenario, [1, 2, 3, 4])
        wait_first_tick(run, endpoint, 2 * STARTUP_S)
        robots.procs[2].send_signal(signal.SIGSTOP)
        time.sleep(2 * deadline + 1.0)
        robots.procs[2].send_signal(signal.SIGCONT)
        time.sleep(1.0)
        run.proc.send_signal(signal.SIGINT)
        code = run.wait(120)
        got = robots.stop()
    finally:
        run.kill()
        if robots is not None:
            robots.kill()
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
