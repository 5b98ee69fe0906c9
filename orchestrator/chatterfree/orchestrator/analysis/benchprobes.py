"""``chatterfree bench``'s probes of processes: CPU, memory and start times from /proc, and what a role costs to start.

:class:`CpuSampler` samples the on-CPU time of every role process below a ``chatterfree
run`` (``/proc/PID/schedstat``), the sums of their RSS and PSS, and when each started;
:func:`measure_role_imports` starts each role's command alone and reads its CPU time
(``wait4``) and its imports (``-X importtime``).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import threading
import time


class CpuSampler(threading.Thread):
    """Samples user+system CPU of every descendant role process of ``root_pid`` from /proc."""

    def __init__(self, root_pid: int, period: float, router_port: int | None = None) -> None:
        super().__init__(daemon=True)
        self.root_pid, self.router_port = root_pid, router_port
        self.period = period
        self.series: dict[int, list[tuple[float, float]]] = {}
        self.roles: dict[int, str] = {}
        self.halt = threading.Event()
        self.peak_rss_bytes = 0  # the largest sum of RSS over the orchestrator and all its descendants
        self.peak_pss_bytes = 0  # the same with shared pages divided among their sharers (/proc/PID/smaps_rollup)
        self.peak_processes = 0
        self.created: dict[int, float] = {}  # pid -> its start, s since boot (CLOCK_BOOTTIME)
        self.memory: dict[int, tuple[int, int]] = {}  # role pid -> its largest (PSS, USS) in bytes
        self.traffic: list[tuple[float, float, float]] = []  # (t, bytes received, bytes sent) on the router's port

    def run(self) -> None:
        import psutil

        try:
            root = psutil.Process(self.root_pid)
        except psutil.NoSuchProcess:
            return
        procs: dict[int, psutil.Process] = {}
        everyone: list[int] = [self.root_pid]
        last_scan = 0.0
        last_pss = 0.0
        measured = 0  # role processes known at the last memory sweep
        last_traffic = 0.0
        while not self.halt.is_set():
            now = time.monotonic()
            if self.router_port is not None and now - last_traffic > 0.2:
                last_traffic = now
                counted = _router_traffic(self.router_port)
                if counted is not None:
                    self.traffic.append((time.monotonic(), *counted))
            if now - last_scan > 0.5:
                last_scan = now
                try:
                    children = root.children(recursive=True)
                    everyone = [self.root_pid] + [c.pid for c in children]
                    for c in children:
                        if c.pid not in procs:
                            try:
                                role = _role_of(c.cmdline())
                            except psutil.Error:
                                continue
                            if role:
                                procs[c.pid] = c
                                self.roles[c.pid] = role
                                started = _started_boottime(c.pid)
                                if started is not None:
                                    self.created[c.pid] = started
                except psutil.Error:
                    pass
                rss = [_rss_bytes(pid) for pid in everyone]
                self.peak_rss_bytes = max(self.peak_rss_bytes, sum(r for r in rss if r))
                self.peak_processes = max(self.peak_processes, sum(1 for r in rss if r))
                # smaps_rollup walks every mapping: sampled every 2 s, or 1 s after new role processes
                if now - last_pss > 2.0 or (len(procs) > measured and now - last_pss > 1.0):
                    last_pss, measured = now, len(procs)
                    mem = {pid: _pss_uss_bytes(pid) for pid in everyone}
                    self.peak_pss_bytes = max(self.peak_pss_bytes, sum(m[0] for m in mem.values() if m))
                    for pid, m in mem.items():
                        if m is not None and pid in procs:
                            old = self.memory.get(pid, (0, 0))
                            self.memory[pid] = (max(old[0], m[0]), max(old[1], m[1]))
            for pid in list(procs):
                cpu = _cpu_seconds(pid)
                if cpu is None:
                    del procs[pid]
                    continue
                self.series.setdefault(pid, []).append((time.monotonic(), cpu))
            self.halt.wait(self.period)

    def traffic_between(self, t0: float, t1: float) -> tuple[float, float] | None:
        """Bytes the router received and sent on its TCP connections between ``t0`` and ``t1``
        (from the samples inside the window, 0.2 s apart, scaled to its length), or None without two
        samples in the window."""
        inside = [x for x in self.traffic if t0 <= x[0] <= t1]
        if len(inside) < 2:
            return None
        (ta, ra, sa), (tb, rb, sb) = inside[0], inside[-1]
        scale = (t1 - t0) / (tb - ta) if tb > ta else 0.0
        return (rb - ra) * scale, (sb - sa) * scale

    def cpu_between(self, pid: int, t0: float, t1: float) -> float | None:
        s = self.series.get(pid)
        if not s or len(s) < 2:
            return None
        return _interp(s, t1) - _interp(s, t0)


def _cpu_seconds(pid: int) -> float | None:
    """On-CPU time of all threads of ``pid`` in s: /proc/PID/schedstat (ns resolution), else
    utime+stime of /proc/PID/stat (10 ms resolution)."""
    try:
        with open(f"/proc/{pid}/schedstat") as f:
            return int(f.read().split()[0]) / 1e9
    except (OSError, ValueError, IndexError):
        pass
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


_PAGE = os.sysconf("SC_PAGE_SIZE")


def _rss_bytes(pid: int) -> int | None:
    """Resident set size of ``pid`` from /proc/PID/statm, or None when it is gone."""
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * _PAGE
    except (OSError, ValueError, IndexError):
        return None


def _pss_uss_bytes(pid: int) -> tuple[int, int] | None:
    """Proportional set size of ``pid`` (shared pages split among their sharers) and its unique
    set size (the pages no other process maps: private clean + private dirty), or None."""
    fields: dict[str, int] = {}
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                name, _, rest = line.partition(":")
                if name in ("Pss", "Private_Clean", "Private_Dirty"):
                    fields[name] = int(rest.split()[0]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    if "Pss" not in fields:
        return None
    return fields["Pss"], fields.get("Private_Clean", 0) + fields.get("Private_Dirty", 0)


def _router_traffic(port: int) -> tuple[float, float] | None:
    """Bytes received and acknowledged-sent over every established TCP connection of local port
    ``port`` (the router's side, from the kernel's tcp_info, via ``ss -ti``), or None."""
    try:
        out = subprocess.run(["ss", "-tinH", "state", "established", f"( sport = :{port} )"], capture_output=True, text=True,
                             timeout=5.0).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    received = sum(int(x) for x in re.findall(r"\bbytes_received:(\d+)", out))
    sent = sum(int(x) for x in re.findall(r"\bbytes_acked:(\d+)", out))
    return float(received), float(sent)


def _started_boottime(pid: int) -> float | None:
    """When ``pid`` started, in s of CLOCK_BOOTTIME (field 22 of /proc/PID/stat, in clock ticks)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return int(fields[19]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _role_of(cmdline: list[str]) -> str | None:
    for role in ("follower", "world", "leader", "record"):
        if role in cmdline[1:6]:
            if role == "follower" and "--id" in cmdline:
                return f"follower-{cmdline[cmdline.index('--id') + 1]}"
            return role
    return None


def _interp(series: list[tuple[float, float]], t: float) -> float:
    if t <= series[0][0]:
        return series[0][1]
    if t >= series[-1][0]:
        return series[-1][1]
    lo, hi = 0, len(series) - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if series[mid][0] <= t:
            lo = mid
        else:
            hi = mid
    (ta, ca), (tb, cb) = series[lo], series[hi]
    return ca + (cb - ca) * (t - ta) / (tb - ta) if tb > ta else ca


#: modules of commands no role process runs: a role that imports one pays for nothing it uses
TOOL_MODULES = ("chatterfree.orchestrator.analysis", "chatterfree.orchestrator.resume", "chatterfree.orchestrator.inject",
                "chatterfree.orchestrator.launch.compose", "chatterfree.orchestrator.launch.serve", "chatterfree.api")


def measure_role_imports(repeats: int) -> dict:
    """Each role's command, started as ``chatterfree run`` starts it but pointed at an endpoint
    nobody listens on: modules imported (``-X importtime``) and CPU seconds of the process
    (interpreter start, imports, argument parsing, one failed connect), the least of
    ``repeats``; ``tool_modules``: the modules of other commands it imported (see
    :data:`TOOL_MODULES`); and the bare interpreter (``python -c pass``) for reference."""
    from chatterfree.transport.session import free_tcp_endpoint

    out: dict = {}
    with tempfile.TemporaryDirectory(prefix="chatterfree-bench-imports-") as tmp:
        for role in ("world", "leader", "follower", "record"):
            argv = [sys.executable, "-X", "importtime", "-m", "chatterfree", role, "--run", "bench-imports",
                    "--connect", free_tcp_endpoint(), "--startup-timeout", "1"]
            argv += {"follower": ["--id", "1"], "record": ["--out", tmp, "--no-mcap", "--no-figures"]}.get(role, [])
            best: dict | None = None
            for _ in range(repeats):
                cpu, err = _child_cpu(argv, timeout=60.0)
                lines = [ln for ln in err.splitlines() if ln.startswith("import time:") and "cumulative" not in ln]
                top = [ln for ln in lines if not ln.split("|")[2].startswith("  ")]
                heavy = sorted(top, key=lambda ln: int(ln.split("|")[1]))[-5:][::-1]
                names = [ln.split("|")[2].strip() for ln in lines]
                run = {"cpu_s": cpu, "modules": len(lines),
                       "tool_modules": [m for m in names if m.startswith(TOOL_MODULES)],
                       "import_wall_s": sum(int(ln.split("|")[1]) for ln in top) / 1e6,
                       "heaviest": [[ln.split("|")[2].strip(), int(ln.split("|")[1]) / 1e6] for ln in heavy]}
                if best is None or run["cpu_s"] < best["cpu_s"]:
                    best = run
            out[role] = best
    out["python_c_pass"] = {"cpu_s": min(_child_cpu([sys.executable, "-c", "pass"], timeout=30.0)[0] for _ in range(repeats))}
    out["bare_import"] = measure_bare_import(repeats)
    return out


BARE_IMPORT = "import numpy, zenoh, chatterfree.agents.follower"


def measure_bare_import(repeats: int) -> dict:
    """One bare process importing numpy, zenoh and the follower module (``python -c
    BARE_IMPORT``): wall and CPU seconds, the least of ``repeats``; what start-up is compared with."""
    runs = []
    for _ in range(repeats):
        t0 = time.monotonic()
        cpu, _err = _child_cpu([sys.executable, "-c", BARE_IMPORT], timeout=60.0)
        runs.append((time.monotonic() - t0, cpu))
    return {"command": f"python -c {BARE_IMPORT!r}", "wall_s": min(w for w, _ in runs), "cpu_s": min(c for _, c in runs),
            "loadavg_1min": os.getloadavg()[0]}


def _child_cpu(argv: list[str], timeout: float) -> tuple[float, str]:
    """(user + system CPU seconds, stderr) of one child process; killed after ``timeout``."""
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
        deadline = time.monotonic() + timeout
        while True:
            pid, _status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                proc.returncode = 0  # reaped here: Popen must not wait for it again
                break
            if time.monotonic() > deadline:
                proc.kill()
                pid, _status, usage = os.wait4(proc.pid, 0)
                proc.returncode = -9
                break
            time.sleep(0.02)
        err.seek(0)
        return usage.ru_utime + usage.ru_stime, err.read().decode(errors="replace")
