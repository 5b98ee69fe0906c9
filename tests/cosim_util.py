"""Helpers for integration tests that start real swarms (real processes, real Zenoh)."""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys
from pathlib import Path

import psutil

from chatterfree.transport.session import free_tcp_endpoint

CLI = [sys.executable, "-m", "chatterfree"]


def new_run_id(tag: str = "t") -> str:
    return f"{tag}-{secrets.token_hex(4)}"


def run_cli(args: list[str], timeout: float = 300, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + args, capture_output=True, text=True, timeout=timeout, **kw)


def start_run(scenario: str, out: Path, *extra: str, run_id: str | None = None, endpoint: str | None = None):
    """Start `chatterfree run` in the background; returns (Popen, run_id, endpoint)."""
    run_id = run_id or new_run_id()
    endpoint = endpoint or free_tcp_endpoint()
    cmd = CLI + ["run", scenario, "--out", str(out), "--run-id", run_id, "--listen", endpoint, "--quiet", *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, run_id, endpoint


def cosim(scenario: str, out: Path, *extra: str, timeout: float = 300) -> tuple[int, dict]:
    proc, run_id, _ep = start_run(scenario, out, *extra)
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    summary_path = out / "summary.json"
    assert summary_path.exists(), f"no summary; stdout={stdout!r} stderr={stderr!r}"
    return proc.returncode, json.loads(summary_path.read_text())


def inproc(scenario: str, out: Path) -> dict:
    r = run_cli(["run", scenario, "--engine", "inproc", "--out", str(out), "--quiet", "--no-figures"])
    assert r.returncode == 0, r.stderr
    return json.loads((out / "summary.json").read_text())


def run_processes(run_id: str) -> list[psutil.Process]:
    """Every live process whose command line names the run id (found from the process table)."""
    found = []
    for p in psutil.process_iter(["cmdline", "pid"]):
        try:
            cmd = p.info["cmdline"] or []
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
        if run_id in cmd and p.pid != os.getpid():
            try:
                if p.status() != psutil.STATUS_ZOMBIE:
                    found.append(p)
            except psutil.NoSuchProcess:
                pass
    return found


def run_services(cmds, log_dir: Path, timeout: float, prefix: list[str] | None = None) -> tuple[dict, dict]:
    """Start each (name, argv) service as its own process (recorder without figures), wait for
    all within ``timeout`` s, kill what is left; returns (exit codes, log tails) by name."""
    import time

    procs: dict[str, subprocess.Popen] = {}
    try:
        for name, argv in cmds:
            with open(log_dir / f"{name}.log", "wb") as log:
                procs[name] = subprocess.Popen((prefix or []) + CLI + argv + (["--no-figures"] if name == "recorder" else []),
                                               stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        end = time.monotonic() + timeout
        for p in procs.values():
            p.wait(timeout=max(1.0, end - time.monotonic()))
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(5)
    codes = {n: p.returncode for n, p in procs.items()}
    logs = {n: (log_dir / f"{n}.log").read_text(errors="replace")[-2000:] for n in procs}
    return codes, logs
