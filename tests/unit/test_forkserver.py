"""The fork server (launch/forkserver.py) as a real process: it forks ``chatterfree <argv>``
children, reports their exits, and the launcher falls back to spawning where it cannot fork."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import psutil
import pytest

from chatterfree.orchestrator.launch import forkserver
from chatterfree.orchestrator.launch.forkserver import ForkServer, ForkServerError
from chatterfree.orchestrator.launch.plan import Service
from chatterfree.orchestrator.launch.swarm import Swarm


@pytest.fixture
def server():
    fs = ForkServer()
    yield fs
    for child in fs.children.values():
        child.kill()
    fs.close()


def test_the_server_is_single_threaded_and_has_no_zenoh_session(server):
    assert server.threads == 1
    proc = psutil.Process(server.pid)
    assert proc.num_threads() == 1 and proc.ppid() == os.getpid()
    assert not [c for c in proc.net_connections(kind="inet")]  # no session: no socket at all


def test_a_forked_child_runs_the_command_and_reports_its_exit_code(server, tmp_path):
    child = server.spawn(["--version"], tmp_path / "version.log")
    assert child.wait(timeout=30) == 0
    assert (tmp_path / "version.log").read_text().startswith("chatterfree ")
    bad = server.spawn(["follower", "--run", "x"], tmp_path / "bad.log")  # no --id: argparse's exit 2
    assert bad.wait(timeout=30) == 2
    assert "the following arguments are required: --id" in (tmp_path / "bad.log").read_text()


def test_a_forked_child_shows_the_spawned_command_line_and_dies_by_signal(server, tmp_path):
    child = server.spawn(["follower", "--run", "fs-title", "--connect", "tcp/127.0.0.1:9", "--id", "3",
                          "--startup-timeout", "60"], tmp_path / "f.log")
    proc = psutil.Process(child.pid)
    assert proc.ppid() == server.pid
    end = time.monotonic() + 30
    while "follower" not in proc.cmdline() and time.monotonic() < end:  # the title is the child's first step
        time.sleep(0.01)
    assert proc.cmdline() == [sys.executable, "-m", "chatterfree", "follower", "--run", "fs-title", "--connect",
                              "tcp/127.0.0.1:9", "--id", "3", "--startup-timeout", "60"]
    child.kill()
    assert child.wait(timeout=30) == -signal.SIGKILL
    with pytest.raises(subprocess.TimeoutExpired):
        server.spawn(["follower", "--run", "fs-title", "--connect", "tcp/127.0.0.1:9", "--id", "4"],
                     tmp_path / "g.log").wait(timeout=0.2)


def test_closing_the_server_ends_what_it_forked(tmp_path):
    fs = ForkServer()
    child = fs.spawn(["follower", "--run", "fs-close", "--connect", "tcp/127.0.0.1:9", "--id", "1"], tmp_path / "f.log")
    fs.close()
    assert not psutil.pid_exists(fs.pid)
    end = time.monotonic() + 30
    while psutil.pid_exists(child.pid) and psutil.Process(child.pid).status() != psutil.STATUS_ZOMBIE:
        assert time.monotonic() < end, "the child outlived its fork server"
        time.sleep(0.05)
    assert child.poll() == -signal.SIGKILL  # the server's end took its children's exit codes with it


def test_a_server_that_does_not_start_is_an_error(tmp_path):
    with pytest.raises(ForkServerError, match="exited with code 1"):
        ForkServer(python="/bin/false")


def test_the_swarm_spawns_when_the_server_fails_or_the_platform_cannot_fork(tmp_path, monkeypatch):
    said: list[str] = []
    swarm = Swarm(tmp_path / "a", python="/bin/false", fork=True, say=said.append)
    assert swarm.launcher == "spawn" and swarm.forks is None
    assert len(said) == 1 and said[0].startswith("the fork server did not start (") and said[0].endswith("spawning each process instead")
    monkeypatch.delattr(os, "fork")
    assert not forkserver.available()
    swarm = Swarm(tmp_path / "b", fork=True)
    assert swarm.launcher == "spawn" and swarm.forks is None
    proc = swarm.spawn(Service("follower-1", "follower", 1, ("--version",)))
    assert isinstance(proc, subprocess.Popen) and swarm.wait(60) == {"follower-1": 0}
    assert swarm.logs()["follower-1"].startswith("chatterfree ")


def test_the_swarm_forks_roles_and_spawns_the_rest(tmp_path):
    swarm = Swarm(tmp_path, fork=True)
    try:
        assert swarm.launcher == "fork" and swarm.forks is not None
        follower = swarm.spawn(Service("follower-1", "follower", 1, ("--version",)))
        viewer = swarm.spawn(Service("viewer", "viewer", 0, ("--version",)))
        assert isinstance(follower, forkserver.ForkedChild) and isinstance(viewer, subprocess.Popen)
        assert swarm.wait(60) == {"follower-1": 0, "viewer": 0}
        assert [p["pid"] for p in swarm.report()] == [follower.pid, viewer.pid]
    finally:
        swarm.kill()
    assert swarm.forks is None
