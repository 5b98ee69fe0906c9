"""The end of the run, as the world decides it: why it ended, with which exit code, and how
long the world stays for the others.

In a local run the world is the router: after its ``done`` it stays until every other
process has left (their reports cross it), for at most LEAVE_GRACE_S (a stalled recorder
fetches what it missed from the world's cache meanwhile).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from chatterfree.runtime import exits
from chatterfree.runtime.role import Outbox
from chatterfree.runtime.say import say
from chatterfree.transport import keys, wire

__all__ = ["RunEnd", "LEAVE_GRACE_S"]

LEAVE_GRACE_S = 60.0


class RunEnd:
    def __init__(self, run: str, out: Outbox, now: Callable[[], float]) -> None:
        self.run, self.out, self.now = run, out, now
        self.reason = ""  # why the run ended, once it has
        self.code = exits.OK
        self.leave_by = math.inf
        self.t_start = 0.0  # perf_counter at the first tick
        self.wall = 0.0  # seconds from the first tick to the end

    def started(self) -> None:
        self.t_start = time.perf_counter()

    def end(self, reason: str, *, k: int, sha256: str, poses: np.ndarray, leader: tuple[float, ...], degraded: bool,
            report: Callable[[], wire.Report]) -> None:
        """Send the world's report (built once the wall time is measured), then ``done`` k with
        the run's exit code."""
        self.wall = time.perf_counter() - self.t_start if self.t_start else 0.0
        if reason == "completed":
            code = exits.DEGRADED if degraded else exits.OK
        else:
            code = exits.INTERRUPTED if reason == "interrupted" else exits.ABORTED
        self.out.send(keys.report(self.run, "world", 0), report())
        self.out.send(keys.done(self.run), wire.done(k, sha256, reason, poses, leader, code))
        self.reason, self.code = reason, code
        if reason not in ("completed", "interrupted"):
            say(f"world: run aborted at tick {k}: {reason}")
        self.leave_by = self.now() + LEAVE_GRACE_S

    def may_leave(self, others_present: bool) -> bool:
        return not others_present or self.now() >= self.leave_by

    def report(self, k: int, rejected: dict[str, int], dead: list[int], outages: list[dict[str, int]],
               intrusions: list[dict[str, object]], *parts: dict[str, object] | None) -> wire.Report:
        """The world's end-of-run report after ``k`` ticks; ``parts`` add the barrier's and the plant's."""
        extra: dict[str, object] = {"wall_s": self.wall, "ticks": k, "ticks_per_s": k / self.wall if self.wall > 0 else None, "dead": dead,
                 "outages": outages, "intrusions": intrusions}
        for part in parts:
            extra.update(part or {})
        return wire.report("world", 0, rejected, extra)
