"""Shared fixtures of the fault and hostile-network tests: short scenarios, co-simulation runs
as real subprocesses, and the process table of a run (by run id, via psutil)."""

from __future__ import annotations

import json
import os
import re
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from chatterfree.transport.session import free_tcp_endpoint

VENV_BIN = Path(sys.executable).parent
CHATTERFREE = str(VENV_BIN / "chatterfree")


def chatterfree_cmd() -> list[str]:
    return [CHATTERFREE] if os.path.exists(CHATTERFREE) else [sys.executable, "-m", "chatterfree"]


# ---------------------------------------------------------------------- scenarios
def scenario_text(name: str = "paper") -> str:
    out = subprocess.run(chatterfree_cmd() + ["show", name], capture_output=True, text=True, timeout=30, check=True)
    return out.stdout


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


@pytest.fixture
def short_scenario(tmp_path):
    """Factory: ``short_scenario(duration=6.0, edits={...})`` -> path of a short paper variant."""
    count = [0]

    def make(duration: float = 6.0, name: str = "paper", edits: dict[str, str] | None = None) -> Path:
        count[0] += 1
        return write_short_scenario(tmp_path / f"short-{count[0]}.toml", duration=duration, name=name, edits=edits)

    return make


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


# ---------------------------------------------------------------------- process table
def run_processes(run_id: str) -> list[psutil.Process]:
    """Every live process whose command line names ``run_id`` (orchestrator and children)."""
    me = os.getpid()
    found = []
    for p in psutil.process_iter(["pid", "cmdline", "status"]):
        try:
            cmd = p.info["cmdline"] or []
            if p.info["pid"] == me or p.info["status"] == psutil.STATUS_ZOMBIE:
                continue
            if run_id in cmd:
                found.append(p)
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return found


def role_pid(run_id: str, role: str, rid: int = 0, timeout: float = 20.0) -> int:
    """pid of the ``role`` process of a run, found by its cmdline (``follower ... --id 2 ... --run RUN``)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for p in run_processes(run_id):
            try:
                cmd = p.cmdline()
            except psutil.NoSuchProcess:
                continue
            if role not in cmd or "--run" not in cmd:
                continue
            if role == "follower" and cmd[cmd.index("--id") + 1] != str(rid):
                continue
            return p.pid
        time.sleep(0.05)
    raise TimeoutError(f"no {role} {rid} process for run {run_id}")


def describe(procs: list[psutil.Process]) -> list[str]:
    out = []
    for p in procs:
        try:
            out.append(f"{p.pid} {' '.join(p.cmdline()[2:6])} [{p.status()}]")
        except psutil.Error:
            out.append(f"{p.pid} (gone)")
    return out


def wait_gone(run_id: str, timeout: float, *, exclude: tuple[int, ...] = ()) -> list[str]:
    """Wait until no process of the run (but ``exclude``) is left; describe those still there at the deadline."""
    end = time.monotonic() + timeout
    while True:
        left = [p for p in run_processes(run_id) if p.pid not in exclude]
        if not left or time.monotonic() >= end:
            return describe(left) if left else []
        time.sleep(0.05)


# ---------------------------------------------------------------------- a co-simulation run
class CosimRun:
    """``chatterfree run SCENARIO --run-id ID --listen tcp/127.0.0.1:PORT`` as a subprocess."""

    def __init__(self, scenario: Path, out: Path, *, deadline: float | None = None, extra: tuple[str, ...] = (),
                 run_id: str | None = None) -> None:
        self.run_id = run_id or f"t-{secrets.token_hex(4)}"
        self.listen = free_tcp_endpoint()
        self.endpoint = self.listen
        self.out = out
        out.parent.mkdir(parents=True, exist_ok=True)
        cmd = chatterfree_cmd() + ["run", str(scenario), "--out", str(out), "--run-id", self.run_id, "--listen", self.listen,
                                   "--quiet", "--no-figures", "--startup-timeout", "20"]
        if deadline is not None:
            cmd += ["--deadline", repr(deadline)]
        cmd += list(extra)
        self._stdout = open(out.parent / f"{out.name}.stdout", "wb")
        self._stderr = open(out.parent / f"{out.name}.stderr", "wb")
        self.t0 = time.monotonic()
        # own session: a signal sent to the test's process group never reaches it, and only
        # the pid we signal gets the signal
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=self._stdout, stderr=self._stderr, start_new_session=True)

    def wait(self, timeout: float = 30.0) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        finally:
            self._stdout.close()
            self._stderr.close()

    @property
    def stderr(self) -> str:
        return (self.out.parent / f"{self.out.name}.stderr").read_text(errors="replace")

    @property
    def stdout(self) -> str:
        return (self.out.parent / f"{self.out.name}.stdout").read_text(errors="replace")

    def summary(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())

    def kill_everything(self) -> None:
        """Cleanup: SIGKILL whatever of this run is left, by pid."""
        for p in [self.proc] if self.proc.poll() is None else []:
            p.kill()
        for p in run_processes(self.run_id):
            try:
                p.send_signal(signal.SIGCONT)
                p.kill()
            except psutil.NoSuchProcess:
                pass
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass
        for f in (self._stdout, self._stderr):
            if not f.closed:
                f.close()


@pytest.fixture
def cosim(tmp_path):
    """Factory of :class:`CosimRun`; every run is killed (by pid) at teardown if still there."""
    runs: list[CosimRun] = []

    def start(scenario: Path, name: str = "run", **kw) -> CosimRun:
        r = CosimRun(scenario, tmp_path / name, **kw)
        runs.append(r)
        return r

    yield start
    for r in runs:
        r.kill_everything()
