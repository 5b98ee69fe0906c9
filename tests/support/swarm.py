"""Real runs in tests: `chatterfree run` as a subprocess (through the run harness,
chatterfree.orchestrator.launch.harness), the CLI, short scenario files, inproc reference hashes.

Everything here runs real OS processes with real Zenoh sessions; every wait has a deadline. The
processes of a plan started one by one (compose's or another host's part) use the launcher,
chatterfree.orchestrator.launch.swarm.Swarm.
"""

from __future__ import annotations

import json
import re
import secrets
import signal
import subprocess
import sys
from pathlib import Path

import psutil

from chatterfree.consensus import scenariobuild
from chatterfree.orchestrator.launch.harness import CosimProcess
from chatterfree.transport.session import free_tcp_endpoint

from .procs import chatterfree_cmd, run_processes

CLI = [sys.executable, "-m", "chatterfree"]


def new_run_id(tag: str = "t") -> str:
    return f"{tag}-{secrets.token_hex(4)}"


def run_cli(args: list[str], timeout: float = 300, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + args, capture_output=True, text=True, timeout=timeout, **kw)


def start_run(scenario: str | Path, out: Path, *extra: str, run_id: str | None = None, endpoint: str | None = None) -> CosimProcess:
    """Start `chatterfree run` in the background, with a run id and an endpoint an observer can use."""
    return CosimProcess(scenario, out, "--quiet", *extra, run_id=run_id or new_run_id(), listen=endpoint or free_tcp_endpoint())


def cosim(scenario: str | Path, out: Path, *extra: str, timeout: float = 300) -> tuple[int, dict]:
    """`chatterfree run` to its end: (exit code, summary.json), which it must have written."""
    res = start_run(scenario, out, *extra).finish(timeout)
    assert res.summary is not None, f"no summary; stdout={res.stdout!r} stderr={res.stderr!r}"
    return res.exit_code, res.summary


def inproc(scenario: str, out: Path) -> dict:
    r = run_cli(["run", scenario, "--engine", "inproc", "--out", str(out), "--quiet", "--no-figures"])
    assert r.returncode == 0, r.stderr
    return json.loads((out / "summary.json").read_text())


# ---------------------------------------------------------------------- scenarios
def scenario_text(name: str = "paper") -> str:
    """What ``chatterfree show NAME`` prints, read in this process (no child to wait for)."""
    from chatterfree.consensus.scenario import load_scenario

    return load_scenario(name).source


def write_short_scenario(path: Path, *, duration: float = 6.0, name: str = "paper", edits: dict[str, str] | None = None) -> Path:
    """``chatterfree show NAME`` with ``duration`` replaced (and other top-level ``key = value`` lines)."""
    text = scenario_text(name)
    text, n = re.subn(r"(?m)^duration = .*$", f"duration = {duration!r}", text)
    assert n == 1, "scenario has no top-level duration line"
    for key, value in (edits or {}).items():
        text, n = re.subn(rf"(?m)^{re.escape(key)} = .*$", f"{key} = {value}", text)
        assert n == 1, key
    path.write_text(text)
    return path


def wide_scenario(path: Path, robots: int, *, name: str = "wide", duration: float = 1.0) -> Path:
    """``robots`` robots in a row, each pinned, no graph, a linear law: a scenario that is large
    by its robot count only (written by the scenario builder)."""
    path.write_text(scenariobuild.scenario_text({
        "name": name, "dt": 0.01, "duration": duration, "graph": {"edges": []},
        "law": {"kind": "linear", "u1": {"alpha": 1.0, "beta": 1.0}, "u2": {"alpha": 1.0, "beta": 1.0}},
        "leader": {"kind": "circle", "radius": 12.0, "omega": 0.3},
        "robots": [{"pose": [i, 0, 0], "offset": [0, 0], "pin": 1} for i in range(robots)]}))
    return path


_INPROC_CACHE: dict[str, str] = {}


def inproc_hash(scenario: Path, tmp: Path) -> str:
    """Trajectory hash of the reference in-process engine (cached by scenario text)."""
    text = Path(scenario).read_text()
    if text not in _INPROC_CACHE:
        out = tmp / f"inproc-{len(_INPROC_CACHE)}"
        subprocess.run(chatterfree_cmd() + ["run", str(scenario), "--engine", "inproc", "--out", str(out), "--no-figures", "--quiet"],
                       capture_output=True, timeout=60, check=True)
        _INPROC_CACHE[text] = json.loads((out / "summary.json").read_text())["trajectory_sha256"]
    return _INPROC_CACHE[text]


# ---------------------------------------------------------------------- a co-simulation run
class CosimRun(CosimProcess):
    """``chatterfree run SCENARIO --run-id ID --listen tcp/127.0.0.1:PORT`` as a subprocess in a
    session of its own (a signal sent to the test's process group never reaches it, and only
    the pid we signal gets the signal)."""

    def __init__(self, scenario: Path | None, out: Path, *, deadline: float | None = None, extra: tuple[str, ...] = (),
                 run_id: str | None = None, command: list[str] | None = None, console: Path | None = None) -> None:
        """``command`` replaces ``run SCENARIO --out OUT`` (``resume RUN_DIR``, say); ``console``
        is where its stdout/stderr go (default: beside ``out``)."""
        # no --startup-timeout: the run's default scales with the robots, the cores and the load
        flags = [*([] if command is not None else ["--quiet"]), "--no-figures",
                 *(["--deadline", repr(deadline)] if deadline is not None else []), *extra]
        super().__init__(scenario, out, *flags, run_id=run_id or new_run_id(), listen=free_tcp_endpoint(), command=command,
                         console=console, new_session=True)
        self.endpoint = self.listen

    def summary(self) -> dict:  # type: ignore[override]
        s = super().summary()
        assert s is not None, f"no summary.json in {self.out}; stderr: {self.stderr[-1500:]!r}"
        return s

    def kill_everything(self) -> None:
        """Cleanup: SIGKILL whatever of this run is left, by pid."""
        self.kill()
        for p in run_processes(self.run_id):
            try:
                p.send_signal(signal.SIGCONT)
                p.kill()
            except psutil.NoSuchProcess:
                pass
