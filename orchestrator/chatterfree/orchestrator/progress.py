"""A tick progress bar that shows on a terminal and stays quiet otherwise, and the command's clock."""

from __future__ import annotations

import os
import sys
import time


def command_started() -> float:
    """When this process was started, on the :func:`time.monotonic` clock: the moment the user
    typed the command (the kernel's start time of the process, so the interpreter's start-up
    and the imports count too). Where /proc cannot tell, the moment this is first called."""
    global _STARTED
    if _STARTED is None:
        _STARTED = time.monotonic()
        try:
            with open("/proc/self/stat") as f:
                fields = f.read().rpartition(")")[2].split()
            started_s = int(fields[19]) / os.sysconf("SC_CLK_TCK")  # field 22: start time after boot
            age = time.clock_gettime(time.CLOCK_BOOTTIME) - started_s
            if 0.0 <= age < 3600.0:
                _STARTED -= age
        except (OSError, ValueError, IndexError, AttributeError):
            pass
    return _STARTED


_STARTED: float | None = None


class TickProgress:
    def __init__(self, total: int, enabled: bool = True) -> None:
        self.enabled = enabled and sys.stdout.isatty()
        self.bar = None
        self.total = total
        self.done = 0

    def __enter__(self) -> TickProgress:
        if self.enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, unit="tick", unit_scale=False, mininterval=0.25, leave=False)
        return self

    def update(self, k: int) -> None:
        if self.bar is not None and k > self.done:
            self.bar.update(k - self.done)
            self.done = k

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.close()
