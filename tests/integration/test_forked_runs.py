"""``chatterfree run`` with its role processes forked from the fork server (the default) and
spawned (``--spawn``): the same trajectory, one process per role in the summary's table, and
nothing left when the orchestrator is killed."""

from __future__ import annotations

import contextlib
import signal
import time
from collections.abc import Iterator

import psutil
import pytest

from chatterfree.orchestrator.launch.harness import CosimProcess, run_cosim
from chatterfree.orchestrator.launch.plan import startup_timeout_for
from chatterfree.transport.session import free_tcp_endpoint
from support.procs import run_processes
from support.swarm import inproc_hash, new_run_id

pytestmark = pytest.mark.integration


def _followers(run_id: str, n: int) -> list[psutil.Process]:
    timeout = startup_timeout_for(n)  # what the run itself gives its processes to start
    end = time.monotonic() + timeout
    found: list[psutil.Process] = []
    while time.monotonic() < end:
        found = [p for p in run_processes(run_id) if "follower" in p.cmdline()]
        if len(found) == n:
            return found
        time.sleep(0.05)
    raise AssertionError(f"{len(found)} of {n} followers of run {run_id} after {timeout:g} s")


@contextlib.contextmanager
def _forked_run(sc, tmp_path, name: str) -> Iterator[tuple[str, CosimProcess, list[psutil.Process]]]:
    """A run on the wall clock (so that it lasts long enough to be looked at from outside), its id
    and its four followers once they are all there; killed, with whatever it left, on the way out."""
    run_id = new_run_id(name)
    run = CosimProcess(sc, tmp_path / "out", "--quiet", "--no-figures", "--realtime", run_id=run_id, listen=free_tcp_endpoint(),
                       new_session=True)
    try:
        yield run_id, run, _followers(run_id, 4)
    finally:
        run.kill()
        for p in run_processes(run_id):
            p.kill()


@pytest.mark.timeout(400)
def test_forked_and_spawned_runs_give_the_inproc_hash(tmp_path, short_scenario):
    sc = short_scenario(duration=3.0)
    forked = run_cosim(sc, tmp_path / "forked", "--quiet", "--no-figures", "--no-record", timeout=200)
    spawned = run_cosim(sc, tmp_path / "spawned", "--spawn", "--quiet", "--no-figures", "--no-record", timeout=200)
    for res in (forked, spawned):
        assert res.exit_code == 0, res.stdout + res.stderr
        assert res.summary is not None and res.summary["missed_controls"]["count"] == 0
    assert forked.summary["launcher"] == "fork" and spawned.summary["launcher"] == "spawn"
    assert forked.summary["trajectory_sha256"] == spawned.summary["trajectory_sha256"] == inproc_hash(sc, tmp_path)


@pytest.mark.timeout(300)
def test_each_forked_child_is_in_the_process_table_with_its_own_pid(tmp_path, short_scenario):
    with _forked_run(short_scenario(duration=4.0), tmp_path, "fork") as (run_id, run, followers):
        server = {psutil.Process(p.ppid()) for p in followers}
        assert len(server) == 1 and next(iter(server)).ppid() == run.pid  # the orchestrator's fork server
        seen = {int(p.cmdline()[p.cmdline().index("--id") + 1]): p.pid for p in followers}
        res = run.finish(200)
        left = run_processes(run_id)  # before the clean-up kills anything
    assert res.exit_code == 0, res.stdout + res.stderr
    assert res.summary is not None and res.summary["launcher"] == "fork"
    table = {p["id"]: p["pid"] for p in res.summary["processes"] if p["role"] == "follower"}
    assert table == seen
    assert len({p["pid"] for p in res.summary["processes"]}) == len(res.summary["processes"]) == 7
    assert left == []


@pytest.mark.timeout(300)
def test_killing_the_orchestrator_leaves_no_forked_child(tmp_path, short_scenario):
    with _forked_run(short_scenario(duration=60.0), tmp_path, "forkkill") as (run_id, run, followers):
        server = psutil.Process(followers[0].ppid())
        family = [server, *run_processes(run_id)]
        assert {p.pid for p in family} >= {server.pid, *(p.pid for p in followers)}
        run.proc.send_signal(signal.SIGKILL)
        run.proc.wait(timeout=30)
        gone, alive = psutil.wait_procs(family, timeout=60)
        assert alive == [], [p.pid for p in alive]
