"""The run harness (orchestrator/launch/harness.py): ``chatterfree run`` as a child process,
its exit code and summary, and a run stopped at its deadline that leaves no process behind."""

from __future__ import annotations

import subprocess

import pytest

from chatterfree.orchestrator.launch.harness import CosimProcess, run_cosim
from chatterfree.orchestrator.observe import Observer
from chatterfree.runtime import exits
from chatterfree.transport.session import free_tcp_endpoint
from support.procs import wait_gone
from support.swarm import new_run_id

pytestmark = pytest.mark.integration


@pytest.mark.timeout(300)
def test_a_run_to_its_end_gives_its_exit_code_summary_and_console(short_scenario, tmp_path):
    res = run_cosim(short_scenario(duration=2.0), tmp_path / "out", "--no-figures", "--no-record", timeout=240)
    assert res.exit_code == exits.OK, res.stderr
    assert res.summary is not None and res.summary["completed"] and res.summary["ticks"] == 200
    assert f"wrote {tmp_path / 'out' / 'summary.json'} (exit code 0)" in res.stdout
    assert (tmp_path / "out.stdout").exists() and (tmp_path / "out.stderr").exists()
    missing = run_cosim("no-such-scenario", tmp_path / "bad", timeout=60)
    assert missing.exit_code == exits.BAD_INPUT and missing.summary is None
    assert "no-such-scenario" in missing.last_line()


@pytest.mark.timeout(300)
def test_a_run_past_its_deadline_is_stopped_like_ctrl_c_and_leaves_nothing(short_scenario, tmp_path):
    run_id, listen = new_run_id("harness"), free_tcp_endpoint()
    # a start-up window far beyond a loaded machine's: this test is about the stop, not the start
    run = CosimProcess(short_scenario(duration=120.0), tmp_path / "out", "--no-figures", "--quiet", "--startup-timeout", "120",
                       run_id=run_id, listen=listen)
    try:
        with Observer(listen, run_id, open_timeout=60) as spy:
            try:
                spy.wait_tick(50, timeout=180)  # under way: the launcher's signal handlers are installed
            except TimeoutError as exc:
                pytest.fail(f"{exc}; the run said: {run.stdout[-1500:]}")
        with pytest.raises(subprocess.TimeoutExpired):
            run.finish(0.5)
    finally:
        run.kill()
    res = run.result()
    assert res.exit_code == exits.INTERRUPTED, res.stderr
    assert res.summary is not None and res.summary["completed"] is False
    assert wait_gone(run_id, 30.0) == []
