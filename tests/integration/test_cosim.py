"""The co-simulation: one OS process per robot over real Zenoh, same numbers as in-process."""

from __future__ import annotations

import json
import socket
import time

import psutil
import pytest

from chatterfree.consensus.scenario import builtin_names
from chatterfree.orchestrator.launch.local import ORCHESTRATOR_KEYS
from chatterfree.transport import keys
from chatterfree.transport.link import Link
from chatterfree.transport.session import open_session
from support.swarm import cosim, inproc, run_cli, run_processes, start_run

pytestmark = pytest.mark.integration


SHARED = ("paper", "paper-switching")  # full runs other tests read too: co-simulated once, with their log and figures


@pytest.mark.parametrize("name", builtin_names())
def test_cosim_hash_equals_inproc(name, tmp_path, builtin_run):
    ref = inproc(name, tmp_path / "inproc")
    code, s = builtin_run(name)[:2] if name in SHARED else cosim(name, tmp_path / "cosim", "--no-figures", "--no-record")
    assert s["completed"], s.get("end_reason")
    assert s["missed_controls"]["count"] == 0
    assert s["trajectory_sha256"] == ref["trajectory_sha256"]
    assert s["log_matches_world"]
    assert code in (0, 3)
    assert code == 0


def test_one_os_process_per_robot_and_no_leftovers(tmp_path):
    run = start_run("paper", tmp_path / "out", "--no-figures")
    run_id, endpoint, proc = run.run_id, run.listen, run.proc
    controls: dict[int, int] = {}
    try:
        # find the processes of this run from the process table, from outside
        deadline = time.monotonic() + 30
        followers = []
        while time.monotonic() < deadline:
            followers = [p for p in run_processes(run_id) if "follower" in p.cmdline()]
            if len(followers) == 4:
                break
            time.sleep(0.1)
        assert len(followers) == 4
        pids = {p.pid for p in followers}
        assert len(pids) == 4 and proc.pid not in pids
        ids = sorted(int(p.cmdline()[p.cmdline().index("--id") + 1]) for p in followers)
        assert ids == [1, 2, 3, 4]
        for p in followers:  # children of this run's orchestrator, or of its fork server
            assert p.ppid() == proc.pid or psutil.Process(p.ppid()).ppid() == proc.pid
        # and their controls cross Zenoh: an outside session sees them on control/<i>
        bus = Link(open_session(mode="client", connect=[endpoint]), run_id)
        try:
            bus.channel(keys.control(run_id, "*"), "c", capacity=4096)
            end = time.monotonic() + 30
            while time.monotonic() < end and not (len(controls) == 4 and min(controls.values()) > 20):
                item = bus.recv("c", time.monotonic() + 0.2)
                if item is not None:
                    i = int(item.key.rsplit("/", 1)[1])
                    controls[i] = controls.get(i, 0) + 1
        finally:
            bus.close()
        assert sorted(controls) == [1, 2, 3, 4] and min(controls.values()) > 20
        code = run.finish(300).exit_code
    finally:
        run.kill()
    assert code == 0
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert sorted((p["role"], p["id"]) for p in s["processes"]) == sorted(
        [("record", 0), ("world", 0), ("leader", 0)] + [("follower", i) for i in range(1, 5)]
    )
    assert all(p["exit_code"] == 0 for p in s["processes"])
    assert {p["pid"] for p in s["processes"] if p["role"] == "follower"} == pids
    assert run_processes(run_id) == []
    host, port = endpoint.split("/")[1].rsplit(":", 1)
    with socket.socket() as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, int(port)))  # the port is free again


def test_summarize_equals_live_summary(builtin_run):
    for name in SHARED:
        code, live, out = builtin_run(name)
        assert code == 0
        r = run_cli(["summarize", str(out / "run.mcap")])
        assert r.returncode == 0, r.stderr
        again = json.loads(r.stdout)
        wall = {"wall_s", "ticks_per_s", *ORCHESTRATOR_KEYS}
        assert {k: v for k, v in live.items() if k not in wall} == {k: v for k, v in again.items() if k not in wall}
        for png in ("formation.png", "inputs.png", "error.png"):
            assert (out / png).stat().st_size > 10_000


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--engine", "warp"],
        ["run", "--deadline", "0"],
        ["run", "--deadline", "-1"],
        ["run", "--out", "/proc/chatterfree-cannot-write"],
        ["run", "no-such-scenario"],
    ],
)
def test_bad_arguments_exit_2_with_one_line(argv):
    r = run_cli(argv, timeout=60)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
