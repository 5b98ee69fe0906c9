"""Apply a chaos schedule to a running co-simulation, and record what was done at which tick.

The run is ``chatterfree run`` as a child (:class:`~..launch.harness.CosimProcess`); its
processes are found in the process table by the run id (psutil). A client session of our
own follows the run's clock, sends the link commands (:mod:`..inject`) and puts the malformed
samples. Each action is applied when the clock has reached its ``at_tick`` and the previous
one is over; its record holds the tick window in which its effect must be recorded: from the
tick seen before it began to the tick seen :data:`SETTLE_S` after it ended. Every wait has a
deadline; on any exception every stopped process is continued and everything we started is
stopped (the run by SIGTERM, then SIGKILL).
"""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import psutil

from chatterfree.transport import keys
from chatterfree.transport.link import Link
from chatterfree.transport.session import free_tcp_endpoint, open_session

from ..inject import parse_command, send
from ..launch.harness import CosimProcess, RunResult
from .schedule import Action

__all__ = ["Executed", "ChaosRun", "ClockWatch", "run_processes", "port_free"]

SETTLE_S = 1.5  # wall time after an action within which its effect must be recorded
LATE_FRACTION = 0.6  # an action not begun by this fraction of the run's ticks is skipped (the run must settle)
CHILD_WAIT_S = 30.0


@dataclass
class Executed:
    """What was done for one action: ``status`` applied, skipped or failed (with ``detail``)."""

    index: int
    status: str
    tick_from: int = -1
    tick_to: int = -1
    detail: dict[str, Any] = field(default_factory=dict)


def run_processes(run_id: str, exclude: tuple[int, ...] = ()) -> list[psutil.Process]:
    """Every live process whose command line names ``run_id``."""
    found = []
    for p in psutil.process_iter(["pid", "cmdline", "status"]):
        try:
            if p.info["pid"] in exclude or p.info["status"] == psutil.STATUS_ZOMBIE:
                continue
            if run_id in (p.info["cmdline"] or []):
                found.append(p)
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return found


def port_free(endpoint: str) -> bool:
    """Whether no socket listens on, or is connected from, the TCP port of ``tcp/HOST:PORT``
    (connections the kernel keeps in TIME_WAIT belong to no process)."""
    port = int(endpoint.rpartition(":")[2])
    held = (psutil.CONN_LISTEN, psutil.CONN_ESTABLISHED)
    return not any(c.laddr and c.laddr.port == port and c.status in held for c in psutil.net_connections("tcp"))


class ClockWatch:
    """The newest tick of the run's clock, who it marks alive, and when each tick was seen
    (the callback only stores them)."""

    def __init__(self) -> None:
        self.tick = -1
        self.alive: tuple[bool, ...] = ()
        self.seen: list[tuple[float, int]] = []  # (monotonic time, tick), ticks increasing
        self.cond = threading.Condition()

    def on_clock(self, sample: Any) -> None:
        try:
            m = msgpack.unpackb(sample.payload.to_bytes())
            k, alive = m["k"], tuple(bool(a) for a in m["alive"])
        except Exception:  # a malformed clock (ours, during a burst) is not the run's
            return
        if isinstance(k, int) and not isinstance(k, bool):
            with self.cond:
                if k > self.tick:
                    self.tick, self.alive = k, alive
                    self.seen.append((time.monotonic(), k))
                    self.cond.notify_all()

    def wait(self, k: int, timeout: float, robot: int | None = None, alive: bool = True) -> bool:
        """Until the clock has reached tick ``k`` with ``robot`` (if any) in the run (its last
        fault is over), or with it out if ``alive`` is False."""
        with self.cond:
            return self.cond.wait_for(lambda: self.tick >= k and (robot is None or self.alive[robot - 1] == alive), timeout)

    def tick_at(self, t: float) -> int:
        """The newest tick seen at monotonic time ``t``."""
        with self.cond:
            before = [k for when, k in self.seen if when <= t]
        return before[-1] if before else -1


def malformed_payloads(count: int, seed: int) -> list[bytes]:
    """``count`` payloads no receiver may accept: bytes that are not msgpack, truncated maps, maps of the wrong shape."""
    import random

    rnd = random.Random(seed)
    shapes = [lambda: b"\xc1" + rnd.randbytes(31), lambda: msgpack.packb({"v": 2, "kind": "clock", "k": rnd.randint(0, 9)})[:-2],
              lambda: msgpack.packb([1, 2, 3]), lambda: msgpack.packb({"v": 1, "kind": "bogus", "k": -1})]
    return [shapes[n % len(shapes)]() for n in range(count)]


class ChaosRun:
    """One co-simulation of ``scenario`` under ``actions``; :meth:`run` returns the run's result."""

    def __init__(self, scenario: Path, out: Path, actions: list[Action], *, ticks: int, deadline: float, seed: int,
                 timeout: float, flags: tuple[str, ...] = ()) -> None:
        self.scenario, self.out, self.actions, self.ticks = scenario, out, actions, ticks
        self.deadline, self.seed, self.timeout, self.flags = deadline, seed, timeout, flags
        self.run_id = f"chaos{seed}-{secrets.token_hex(3)}"
        self.endpoint = free_tcp_endpoint()
        self.logs = out / "chaos-logs"
        self.extra: list[subprocess.Popen[bytes]] = []  # replacements and duplicates we started
        self.stopped: set[int] = set()
        self.done: list[Executed] = []
        self.watch = ClockWatch()
        self.proc: CosimProcess | None = None

    # ------------------------------------------------------------------ finding processes
    def pid_of(self, role: str, robot: int | None = None) -> int | None:
        """The newest process of ``role`` (and robot) of the run that is not a duplicate we started."""
        dupes = {p.pid for p in self.extra if getattr(p, "chaos_duplicate", False)}
        best: tuple[float, int] | None = None
        for p in run_processes(self.run_id):
            try:
                cmd, born = p.cmdline(), p.create_time()
            except psutil.Error:
                continue
            if p.pid in dupes or "-m" not in cmd or role not in cmd[cmd.index("-m") + 2:cmd.index("-m") + 3]:
                continue
            if robot is not None and ("--id" not in cmd or cmd[cmd.index("--id") + 1] != str(robot)):
                continue
            if best is None or born > best[0]:
                best = (born, p.pid)
        return None if best is None else best[1]

    def _follower(self, robot: int, log: str, duplicate: bool = False) -> subprocess.Popen[bytes]:
        self.logs.mkdir(parents=True, exist_ok=True)
        with open(self.logs / log, "wb") as f:
            proc = subprocess.Popen([sys.executable, "-m", "chatterfree", "follower", "--run", self.run_id, "--connect", self.endpoint,
                                     "--id", str(robot)], stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT)
        proc.chaos_duplicate = duplicate  # type: ignore[attr-defined]
        self.extra.append(proc)
        return proc

    # ------------------------------------------------------------------ the actions
    def _signal(self, pid: int, sig: int) -> None:
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass
        if sig == signal.SIGSTOP:
            self.stopped.add(pid)
        elif sig == signal.SIGCONT:
            self.stopped.discard(pid)

    def apply(self, a: Action, link: Link, session: Any) -> Executed:
        rec = Executed(a.index, "applied", tick_from=self.watch.tick)
        if a.kind in ("kill", "stop"):
            pid = self.pid_of(a.role, a.robot if a.role == "follower" else None)
            if pid is None:
                return Executed(a.index, "failed", rec.tick_from, detail={"why": f"no {a.role} process found"})
            rec.detail["pid"] = pid
            if a.kind == "kill":
                self._signal(pid, signal.SIGKILL)
                time.sleep(a.seconds)
                assert a.robot is not None
                rec.detail["replacement_pid"] = self._follower(a.robot, f"replacement-{a.index}.log").pid
            else:
                self._signal(pid, signal.SIGSTOP)
                try:
                    time.sleep(a.seconds)
                finally:
                    self._signal(pid, signal.SIGCONT)
        elif a.kind in ("drop", "isolate"):
            target = f"{a.edge[0]}-{a.edge[1]}" if a.kind == "drop" and a.edge is not None else str(a.robot)
            msg = parse_command(a.kind, target, a.seconds)
            send(link, self.run_id, msg)
            rec.detail["cmd_id"] = msg.cmd_id
        elif a.kind == "duplicate":
            assert a.robot is not None
            dup = self._follower(a.robot, f"duplicate-{a.index}.log", duplicate=True)
            try:
                code = dup.wait(CHILD_WAIT_S)
            except subprocess.TimeoutExpired:
                code = None
            lines = (self.logs / f"duplicate-{a.index}.log").read_text(errors="replace").strip().splitlines()
            rec.detail.update({"exit_code": code, "line": lines[-1][:300] if lines else ""})
        elif a.kind == "malformed":
            assert a.key is not None
            key = f"{keys.prefix(self.run_id)}/{a.key}"
            for payload in malformed_payloads(a.count, self.seed * 1000 + a.index):
                session.put(key, payload)
            rec.detail["sent"] = a.count
        rec.detail["ended_s"] = time.monotonic()  # tick_to is filled in once the run is over
        return rec

    # ------------------------------------------------------------------ the run
    def run(self) -> RunResult:
        self.out.mkdir(parents=True, exist_ok=True)
        self.proc = CosimProcess(self.scenario, self.out / "run", "--deadline", repr(self.deadline), "--no-figures", "--quiet",
                                 *self.flags, run_id=self.run_id, listen=self.endpoint, console=self.out / "console")
        try:
            session = open_session(mode="client", connect=[self.endpoint], open_timeout=60.0)
            try:
                session.declare_subscriber(f"{keys.prefix(self.run_id)}/clock", self.watch.on_clock)
                with Link(session, self.run_id, close_session=False) as link:
                    self._actions(link, session)
                result = self.proc.finish(self.timeout)
                self._close_windows()
            finally:
                session.close()
            self._reap()
            return result
        except BaseException:
            self.cleanup()
            raise

    def _actions(self, link: Link, session: Any) -> None:
        late = int(LATE_FRACTION * self.ticks)
        for a in self.actions:
            assert self.proc is not None
            ready_by = time.monotonic() + CHILD_WAIT_S
            robot = a.robot if a.kind in ("kill", "duplicate") or (a.kind == "stop" and a.role == "follower") else None
            while not self.watch.wait(a.at_tick, 1.0, robot):
                if self.proc.poll() is not None or (self.watch.tick >= a.at_tick and time.monotonic() > ready_by):
                    break
            if self.proc.poll() is not None:
                self.done.append(Executed(a.index, "skipped", self.watch.tick, detail={"why": "the run had ended"}))
                continue
            if self.watch.tick > late:
                self.done.append(Executed(a.index, "skipped", self.watch.tick, detail={"why": f"not begun by tick {late}"}))
                continue
            self.done.append(self.apply(a, link, session))

    def _close_windows(self) -> None:
        for e in self.done:
            ended = e.detail.pop("ended_s", None)
            if ended is not None:
                e.tick_to = self.watch.tick_at(ended + SETTLE_S)

    def _reap(self) -> None:
        """Our followers end with the run; wait for them (bounded), then kill what is left."""
        end = time.monotonic() + CHILD_WAIT_S
        for p in self.extra:
            try:
                p.wait(max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10.0)

    def cleanup(self) -> None:
        """After an exception: continue what we stopped, stop the run and our followers."""
        for pid in list(self.stopped):
            self._signal(pid, signal.SIGCONT)
        if self.proc is not None:
            self.proc.stop()
        for p in self.extra:
            if p.poll() is None:
                p.kill()
            try:
                p.wait(10.0)
            except subprocess.TimeoutExpired:
                pass

    def extra_codes(self) -> list[dict[str, Any]]:
        return [{"pid": p.pid, "duplicate": bool(getattr(p, "chaos_duplicate", False)), "exit_code": p.returncode} for p in self.extra]
