"""The one launcher: each service of a run's plan as its own OS process, logged, watched and reaped.

:class:`Swarm` starts ``python -m chatterfree <service argv>`` for every
:class:`~.plan.Service` (``chatterfree run`` does, and so do the tests that play compose's or
another host's part, with a ``prefix`` such as ``ip netns exec NS``). With ``fork=True``
(``chatterfree run`` where the platform can fork), the role processes without a prefix are
forked instead from a fork server that has imported their modules once
(:mod:`.forkserver`); should the server not start, the swarm says why and spawns. Each process writes
``LOG_DIR/<service>.log``, gets SIGTERM when the process that started it dies, and is
stopped by :meth:`Swarm.terminate` (the world first) or :meth:`Swarm.kill`. Every wait has
a deadline.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from . import forkserver
from .forkserver import ForkedChild, ForkServer, ForkServerError, die_with_parent
from .plan import Service

Process = subprocess.Popen[bytes] | ForkedChild

GRACE_S = 5.0  # how long children get to exit after the world, or after SIGTERM


class Swarm:
    """The processes of one run's services, by service name (the latest process of each)."""

    def __init__(self, log_dir: Path, *, python: str = sys.executable, env: dict[str, str] | None = None,
                 fork: bool = False, say: Callable[[str], None] | None = None) -> None:
        log_dir.mkdir(parents=True, exist_ok=True)
        self.log_dir, self.python, self.env = log_dir, python, env
        self.services: dict[str, Service] = {}
        self.procs: dict[str, Process] = {}
        self.restarts: dict[str, int] = {}
        self.forks: ForkServer | None = None
        self.launcher = "spawn"  # how the role processes start: "fork" (from the server) or "spawn"
        if fork and forkserver.available():
            try:
                self.forks = ForkServer(python, env)
                self.launcher = "fork"
            except (ForkServerError, OSError) as exc:
                if say is not None:
                    say(f"the fork server did not start ({exc}); spawning each process instead")

    # ------------------------------------------------------------------ starting
    def start(self, services: Iterable[Service], prefix: Sequence[str] = (), each: Callable[[], None] | None = None) -> None:
        """Start each service (``prefix``: the command that runs it, e.g. ``ip netns exec NS``;
        ``each``: called after every start, for progress)."""
        for svc in services:
            self.spawn(svc, prefix)
            if each is not None:
                each()

    def spawn(self, svc: Service, prefix: Sequence[str] = (), log_name: str | None = None) -> Process:
        """One process for ``svc``, its output in ``LOG_DIR/<log_name or service name>.log``."""
        path = self.log_dir / f"{log_name or svc.name}.log"
        if self.forks is not None and not prefix and svc.role in forkserver.FORKED_ROLES:
            proc: Process = self.forks.spawn(svc.argv, path)
            self.services[svc.name], self.procs[svc.name] = svc, proc
            return proc
        with open(path, "wb") as log:
            proc = subprocess.Popen([*prefix, self.python, "-m", "chatterfree", *svc.argv], stdin=subprocess.DEVNULL, stdout=log,
                                    stderr=subprocess.STDOUT, preexec_fn=die_with_parent, close_fds=True, env=self.env)
        self.services[svc.name], self.procs[svc.name] = svc, proc
        return proc

    def restart(self, name: str, prefix: Sequence[str] = ()) -> Process:
        """Service ``name`` again (as a restart policy does), logging to ``<name>.<restart>.log``."""
        self.restarts[name] = self.restarts.get(name, 0) + 1
        return self.spawn(self.services[name], prefix, log_name=f"{name}.{self.restarts[name]}")

    # ------------------------------------------------------------------ looking
    def __getitem__(self, name: str) -> Process:
        return self.procs[name]

    def get(self, role: str) -> Process:
        """The process of the first service of ``role``."""
        return next(self.procs[name] for name, svc in self.services.items() if svc.role == role)

    def alive(self) -> list[Process]:
        return [p for p in self.procs.values() if p.poll() is None]

    def codes(self) -> dict[str, int | None]:
        """Each service's exit code, None while it runs."""
        return {name: p.poll() for name, p in self.procs.items()}

    def report(self) -> list[dict[str, Any]]:
        """Role, id, pid and exit code of each service's process (the summary's process table)."""
        return [{"role": self.services[name].role, "id": self.services[name].id, "pid": p.pid, "exit_code": p.returncode}
                for name, p in self.procs.items()]

    def logs(self, tail: int = 2000) -> dict[str, str]:
        """The last ``tail`` characters of each service's log."""
        return {name: self._log(name)[-tail:] for name in self.procs}

    def last_line(self, name: str) -> str:
        lines = self._log(name).strip().splitlines()
        return lines[-1][:300] if lines else ""

    def _log(self, name: str) -> str:
        try:
            return (self.log_dir / f"{name}.log").read_text(errors="replace")
        except OSError:
            return ""

    # ------------------------------------------------------------------ ending
    def wait(self, timeout: float) -> dict[str, int | None]:
        """Wait until every process has exited or ``timeout`` s have passed; :meth:`codes`."""
        end = time.monotonic() + timeout
        for proc in self.procs.values():
            try:
                proc.wait(timeout=max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                break
        return self.codes()

    def terminate(self, grace: float = GRACE_S) -> None:
        """SIGTERM the world first (it ends the run with done = interrupted, which the others
        then see), then everyone; SIGKILL whatever is left after ``grace`` seconds."""
        end = time.monotonic() + grace
        world = next((p for name, p in self.procs.items() if self.services[name].role == "world"), None)
        if world is not None and world.poll() is None:
            world.send_signal(signal.SIGTERM)
            first = min(end, time.monotonic() + 1.5)
            while world.poll() is None and time.monotonic() < first:
                time.sleep(0.02)
        for p in self.alive():
            p.send_signal(signal.SIGTERM)
        while self.alive() and time.monotonic() < end:
            time.sleep(0.02)
        self.kill(grace)

    def kill(self, grace: float = GRACE_S) -> None:
        """SIGKILL every process still running, then reap them all (``grace`` s each at most)."""
        for p in self.alive():
            p.kill()
        for p in self.procs.values():
            try:
                p.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                pass
        self.close()

    def close(self) -> None:
        """Stop the fork server, if there is one (after its children have ended)."""
        if self.forks is not None:
            self.forks.close()
            self.forks = None
