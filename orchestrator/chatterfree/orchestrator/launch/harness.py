"""A co-simulation as a child process: ``python -m chatterfree run SCENARIO --out OUT [flags]``.

The one way the tools (``bench``, the sweep's co-simulation engine, the soaks, ``tlscost``) and
the tests run a co-simulation and read what it left: :class:`CosimProcess` starts the command
(its stdout and stderr go to ``CONSOLE.stdout`` and ``CONSOLE.stderr``, beside ``OUT`` unless
told otherwise, so no pipe can fill up), :meth:`CosimProcess.finish` waits for it with a
deadline and returns a :class:`RunResult`: the exit code and ``OUT/summary.json`` (None when the
run left none). A run that outlives its deadline, or a wait interrupted by an exception
(Ctrl-C), is stopped with SIGTERM (the launcher then stops its swarm) and SIGKILL after a
grace, and the exception is raised.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["CosimProcess", "RunResult", "run_cosim", "read_summary", "STOP_GRACE_S"]

STOP_GRACE_S = 20.0  # how long a stopped run gets to stop its swarm before SIGKILL
TAIL_BYTES = 64 * 1024  # what is read back of a console file at most


def read_summary(out: Path) -> dict[str, Any] | None:
    """``out/summary.json``, or None if the run left none (or one that does not parse)."""
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    return summary if isinstance(summary, dict) else None


def _tail(path: Path) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            f.seek(max(0, f.tell() - TAIL_BYTES))
            return f.read().decode(errors="replace")
    except OSError:
        return ""


@dataclass(frozen=True)
class RunResult:
    """What a finished ``chatterfree run`` left: its exit code, its summary, its console."""

    exit_code: int
    summary: dict[str, Any] | None
    stdout: str
    stderr: str

    def last_line(self) -> str:
        """The last line the command printed on stderr, for a one-line message."""
        lines = self.stderr.strip().splitlines()
        return lines[-1] if lines else "no output"


class CosimProcess:
    """``python -m chatterfree run SCENARIO --out OUT [flags]`` started now.

    ``run_id`` / ``listen``: passed as ``--run-id`` / ``--listen`` when given (so that an
    observer can follow the run); ``command`` replaces ``run SCENARIO --out OUT`` (``resume
    RUN_DIR``, say); ``console``: the prefix of the stdout and stderr files (default: ``OUT``
    itself, i.e. ``OUT.stdout`` beside the directory); ``new_session``: the command gets a
    session of its own, so a signal to the caller's process group never reaches it.
    """

    def __init__(self, scenario: str | Path | None, out: Path, *flags: str, run_id: str | None = None,
                 listen: str | None = None, command: list[str] | None = None, console: Path | None = None,
                 new_session: bool = False, python: str = sys.executable) -> None:
        self.out, self.run_id, self.listen = out, run_id, listen
        head = command if command is not None else ["run", str(scenario), "--out", str(out)]
        self.argv = [python, "-m", "chatterfree", *head, *(["--run-id", run_id] if run_id else []),
                     *(["--listen", listen] if listen else []), *flags]
        self.console = console if console is not None else out
        self.console.parent.mkdir(parents=True, exist_ok=True)
        with open(f"{self.console}.stdout", "wb") as out_file, open(f"{self.console}.stderr", "wb") as err_file:
            self.proc = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=out_file, stderr=err_file,
                                         start_new_session=new_session)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def poll(self) -> int | None:
        return self.proc.poll()

    def wait(self, timeout: float) -> int:
        """The exit code; ``subprocess.TimeoutExpired`` if the run is still going after ``timeout`` s."""
        return self.proc.wait(timeout=timeout)

    def finish(self, timeout: float, grace: float = STOP_GRACE_S) -> RunResult:
        """Wait up to ``timeout`` s for the run to end; its result. At the deadline, or on an
        exception during the wait (KeyboardInterrupt), the run is stopped and the exception
        (``subprocess.TimeoutExpired``) raised again: :meth:`result` then holds what it left."""
        try:
            self.wait(timeout)
        except BaseException:
            self.stop(grace)
            raise
        return self.result()

    def stop(self, grace: float = STOP_GRACE_S) -> None:
        """SIGTERM (the launcher stops its swarm, the world first), SIGKILL after ``grace`` s."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10.0)

    def kill(self) -> None:
        """SIGKILL the command (not its children: they get SIGTERM when it dies)."""
        if self.proc.poll() is None:
            self.proc.kill()
        try:
            self.proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            pass

    def summary(self) -> dict[str, Any] | None:
        return read_summary(self.out)

    @property
    def stdout(self) -> str:
        return _tail(Path(f"{self.console}.stdout"))

    @property
    def stderr(self) -> str:
        return _tail(Path(f"{self.console}.stderr"))

    def result(self) -> RunResult:
        """The result of the finished command."""
        code = self.proc.poll()
        if code is None:
            raise RuntimeError("the run is still going")
        return RunResult(code, self.summary(), self.stdout, self.stderr)

    def __enter__(self) -> CosimProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.kill()


def run_cosim(scenario: str | Path, out: Path, *flags: str, timeout: float, console: Path | None = None,
              run_id: str | None = None, listen: str | None = None) -> RunResult:
    """Run the co-simulation to its end; its result (``subprocess.TimeoutExpired`` after ``timeout`` s, the run stopped)."""
    return CosimProcess(scenario, out, *flags, console=console, run_id=run_id, listen=listen).finish(timeout)
