"""A fork server for ``chatterfree run``: the role modules imported once, each role process forked from it.

Starting a role process as ``python -m chatterfree <role> ...`` costs a third of a CPU second
(the interpreter, numpy, zenoh and the role's modules); a run of hundreds of robots spends
minutes on it. The fork server is one process (``python -m chatterfree.orchestrator.launch.forkserver``)
that imports those modules once, freezes them out of the garbage collector's reach
(:func:`gc.freeze`, so their pages stay shared), and then forks one child per request. No
Zenoh session exists in the server, and it checks that it has one thread only before every
fork (Zenoh's runtime starts with the first session, in the child; numpy's BLAS pool is kept
to one thread in the server, see :data:`SERVER_ENV`). Each child

* resets the signal handlers to those of a fresh interpreter, gets SIGTERM when the server
  dies (the server gets SIGTERM when the orchestrator dies, as a spawned child does), joins
  nothing new (it stays in the orchestrator's process group, as a spawned child does);
* writes stdout and stderr to its log file, reads nothing (stdin is /dev/null), and shows the
  command line of the spawned child (``python -m chatterfree follower ... --id 3``) in the
  process table, as its process title;
* runs ``chatterfree <argv>`` exactly as the spawned process would (``python -m chatterfree``, by :mod:`runpy`).

The protocol, one JSON object per line: the orchestrator writes ``{"argv": [...], "log": PATH}``
on the server's stdin, the server answers ``{"pid": PID}`` (or ``{"error": TEXT}``) on its
stdout and later ``{"exit": PID, "code": CODE}`` when it has reaped that child (CODE as
:attr:`subprocess.Popen.returncode`: negative for a signal). The orchestrator side,
:class:`ForkServer`, gives each child as a :class:`ForkedChild` with the part of the
:class:`subprocess.Popen` interface the launcher uses; :class:`.swarm.Swarm` uses it where
the platform can fork and falls back to spawning otherwise.
"""

from __future__ import annotations

import ctypes
import json
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

#: The roles forked from the server (the others, such as the viewer, are spawned).
FORKED_ROLES = ("world", "leader", "follower", "record")
#: What the server imports before it forks (each child imports the rest of its role itself): the
#: role modules and what every role process imports after them (numpy.random at its first
#: ``np.random``, the role's security flags, runpy): what a child imports is private to it, 2 MB
#: of a follower's 12-14 MB when these three were its own (docs/scaling.md).
PRELOAD = ("numpy", "numpy.random", "zenoh", "zenoh.ext", "runpy", "chatterfree.orchestrator.cli",
           "chatterfree.orchestrator.secureflags", "chatterfree.agents.follower", "chatterfree.agents.leader",
           "chatterfree.world.lockstep", "chatterfree.recorder.recorder")
#: The server's own environment on top of the orchestrator's: numpy's BLAS thread pool of one
#: thread, so that the server is single-threaded when it forks (the children get the
#: orchestrator's environment back).
SERVER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
READY_TIMEOUT_S = 60.0  # for the server's imports on a loaded machine
REPLY_TIMEOUT_S = 10.0  # for one fork's answer


class ForkServerError(RuntimeError):
    pass


def available() -> bool:
    """Whether this platform can fork (a fork server needs os.fork and Linux's prctl)."""
    return hasattr(os, "fork") and sys.platform.startswith("linux")


def die_with_parent() -> None:
    """Child side: SIGTERM when the parent dies, so no process is left behind."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


# ------------------------------------------------------------------------------ server side
def _threads() -> int:
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return 1


def _send(fd: int, msg: dict[str, Any]) -> None:
    os.write(fd, (json.dumps(msg) + "\n").encode())


def _child(argv: list[str], log: str, env: dict[str, str], server_pid: int) -> None:
    """In the forked child: become what ``python -m chatterfree <argv>`` would be, and run it."""
    import setproctitle

    # the command line a spawned child has, for ps and psutil (who find a run's processes by it;
    # as with any process title, the arguments are separated by spaces)
    setproctitle.setproctitle(" ".join([sys.executable, "-m", "chatterfree", *argv]))
    signal.set_wakeup_fd(-1)
    for sig in (signal.SIGCHLD, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_DFL)
    signal.signal(signal.SIGPIPE, signal.SIG_IGN)  # as Python sets it at start-up
    signal.signal(signal.SIGINT, signal.default_int_handler)
    die_with_parent()
    if os.getppid() != server_pid:  # the server died before the line above
        os._exit(1)
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.closerange(3, 1 << 16)
    os.environ.clear()
    os.environ.update(env)
    sys.argv = ["chatterfree", *argv]
    import runpy

    runpy.run_module("chatterfree", run_name="__main__", alter_sys=True)  # as `python -m chatterfree`: it ends in os._exit


def serve() -> int:
    """The server's loop: preload, answer ``ready``, then fork on request and report exits."""
    import gc
    import importlib

    child_env = json.loads(os.environ.pop("CHATTERFREE_FORKSERVER_ENV", "{}"))
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C is for the children; the orchestrator stops us
    die_with_parent()
    import setproctitle  # noqa: F401  (for the children, see _child)

    out = os.dup(1)
    os.dup2(2, 1)  # whatever the imports print goes to stderr, never into the protocol
    for name in PRELOAD:
        importlib.import_module(name)
    gc.collect()
    gc.freeze()
    r, w = os.pipe()
    os.set_blocking(w, False)
    signal.signal(signal.SIGCHLD, lambda signum, frame: None)
    signal.set_wakeup_fd(w)
    _send(out, {"ready": os.getpid(), "threads": _threads()})
    buf = b""
    me = os.getpid()
    while True:
        try:
            ready, _, _ = select.select([0, r], [], [], 1.0)
        except InterruptedError:
            ready = []
        if r in ready:
            os.read(r, 4096)
        while True:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                break
            if pid == 0:
                break
            _send(out, {"exit": pid, "code": os.waitstatus_to_exitcode(status)})
        if 0 not in ready:
            continue
        chunk = os.read(0, 65536)
        if not chunk:
            return 0  # the orchestrator closed our stdin: done (any child left gets SIGTERM as we exit)
        buf += chunk
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            try:
                req = json.loads(line)
                argv, log = [str(a) for a in req["argv"]], str(req["log"])
            except (ValueError, KeyError, TypeError) as exc:
                _send(out, {"error": f"bad request: {exc}"})
                continue
            if _threads() != 1:
                _send(out, {"error": f"the fork server has {_threads()} threads; it forks only with one"})
                continue
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                try:
                    _child(argv, log, child_env, me)
                finally:
                    os._exit(1)
            _send(out, {"pid": pid})


# ------------------------------------------------------------------------------ orchestrator side
class ForkedChild:
    """A process forked by the server: pid, returncode and the Popen methods the launcher uses."""

    def __init__(self, server: ForkServer, pid: int, args: list[str]) -> None:
        self.server, self.pid, self.args = server, pid, args
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            self.server.collect(0.0)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            left = 1.0 if end is None else end - time.monotonic()
            if left <= 0:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            self.server.collect(min(left, 1.0))
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class ForkServer:
    """The orchestrator's end of a fork server (see the module docstring)."""

    def __init__(self, python: str = sys.executable, env: dict[str, str] | None = None) -> None:
        child_env = dict(os.environ if env is None else env)
        server_env = {**child_env, **SERVER_ENV, "CHATTERFREE_FORKSERVER_ENV": json.dumps(child_env)}
        self.proc = subprocess.Popen([python, "-m", "chatterfree.orchestrator.launch.forkserver"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=None, preexec_fn=die_with_parent, close_fds=True,
                                     env=server_env)
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self._in, self._out = self.proc.stdin.fileno(), self.proc.stdout.fileno()
        os.set_blocking(self._out, False)
        self._buf = b""
        self.children: dict[int, ForkedChild] = {}
        self._replies: list[dict[str, Any]] = []
        self.lost = False
        try:
            hello = self._reply(READY_TIMEOUT_S, "ready")
        except ForkServerError:
            self.close()
            raise
        self.pid, self.threads = int(hello["ready"]), int(hello["threads"])

    def spawn(self, argv: Sequence[str], log: Path) -> ForkedChild:
        """Fork ``chatterfree <argv>`` with its output in ``log``."""
        os.write(self._in, (json.dumps({"argv": list(argv), "log": str(log)}) + "\n").encode())
        reply = self._reply(REPLY_TIMEOUT_S, "pid")
        child = ForkedChild(self, int(reply["pid"]), ["chatterfree", *argv])
        self.children[child.pid] = child
        return child

    def _reply(self, timeout: float, key: str) -> dict[str, Any]:
        end = time.monotonic() + timeout
        while True:
            for i, msg in enumerate(self._replies):
                if "error" in msg:
                    del self._replies[i]
                    raise ForkServerError(f"the fork server refused: {msg['error']}")
                if key in msg:
                    return self._replies.pop(i)
            left = end - time.monotonic()
            if self.lost or left <= 0:
                try:
                    code = self.proc.wait(timeout=5.0) if self.lost else self.proc.poll()
                except subprocess.TimeoutExpired:
                    code = None
                raise ForkServerError(f"the fork server gave no {key!r} within {timeout:g} s"
                                      + ("" if code is None else f" (it exited with code {code})"))
            self.collect(min(left, 1.0))

    def collect(self, timeout: float) -> None:
        """Read what the server said (waiting up to ``timeout`` s for something)."""
        if self.lost:
            return
        if timeout > 0:
            select.select([self._out], [], [], timeout)
        try:
            while chunk := os.read(self._out, 65536):
                self._buf += chunk
            else:
                self._lose()
        except BlockingIOError:
            pass
        while b"\n" in self._buf:
            line, self._buf = self._buf.split(b"\n", 1)
            msg = json.loads(line)
            if "exit" in msg:
                child = self.children.get(int(msg["exit"]))
                if child is not None:
                    child.returncode = int(msg["code"])
            else:
                self._replies.append(msg)

    def _lose(self) -> None:
        """The server is gone, and with it the exit codes of its children (each got SIGTERM from its
        parent's death): any still running is killed, and each counts as killed (-SIGKILL)."""
        self.lost = True
        for child in self.children.values():
            if child.returncode is None:
                try:
                    os.kill(child.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                child.returncode = -signal.SIGKILL

    def close(self, timeout: float = 5.0) -> None:
        """Stop the server (its children should have ended already; any left get SIGTERM)."""
        try:
            assert self.proc.stdin is not None
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=timeout)
        end = time.monotonic() + timeout
        while not self.lost and time.monotonic() < end:  # the exits it reported, to its end of file
            self.collect(0.1)
        self._lose()
        if self.proc.stdout is not None:
            self.proc.stdout.close()


if __name__ == "__main__":
    raise SystemExit(serve())
