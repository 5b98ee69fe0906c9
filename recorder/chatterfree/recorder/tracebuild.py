"""Rebuild a run's Trace from the world's messages: live in the recorder, or from a run log.

Both paths hand the same decoded messages of each key, in the key's order, to
:class:`TraceBuilder`, so ``chatterfree summarize`` reproduces the live summary. The world's
per-tick messages are enough: ``clock`` k holds the poses, link state and leader reference
of tick k, ``applied`` k what was integrated over it, and ``done`` the final poses.

Each tick of a key is taken once (a replay of a tick already taken is refused), in any order:
a recorder that stalled gets the ticks it missed back from the world's cache after newer
ones. A tick that never arrived stays missing, and the trace ends before the first
incomplete tick.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from chatterfree.consensus.scenario import Scenario
from chatterfree.consensus.trace import Trace
from chatterfree.transport import wire

__all__ = ["TraceBuilder", "Progress"]


@dataclass
class Progress:
    """How far the messages of a run reach."""

    complete_ticks: int  # ticks 0..K-1 complete (applied and the next poses present)
    missing: list[int] = field(default_factory=list)  # ticks below the newest clock without clock or applied


class TraceBuilder:
    """``capacity`` bounds the ticks it can hold (a log reader passes what the file holds)."""

    def __init__(self, sc: Scenario, capacity: int | None = None) -> None:
        self.sc = sc
        n, e = sc.n, len(sc.edge_list)
        ticks = self.ticks = sc.ticks if capacity is None else max(0, min(sc.ticks, capacity))
        self.poses = np.full((ticks + 1, n, 3), np.nan)
        self.commanded = np.full((ticks, n, 2), np.nan)
        self.applied = np.full((ticks, n, 2), np.nan)
        self.leader = np.full((ticks + 1, 5), np.nan)
        self.edge_up = np.zeros((ticks, e), dtype=bool)
        self.pin_up = np.zeros((ticks, n), dtype=bool)
        self.alive = np.ones((ticks, n), dtype=bool)
        self.hats: list[tuple[tuple[float, float] | None, ...] | None] = [None] * ticks
        self.realtime = False  # an applied message carried real-time sources: the world ran on the wall clock
        self.delay = None if sc.topology.delay is None else np.zeros((ticks, 2 * e + n), dtype=np.int64)
        self.clock_seen = np.zeros(ticks, dtype=bool)
        self.events: list[dict[str, Any]] = []  # JSON-like event records (Trace.events)
        self.done: wire.Done | None = None
        self.reports: dict[str, wire.Report] = {}
        self.applied_seen = np.zeros(ticks, dtype=bool)
        self.newest = {"clock": -1, "applied": -1}
        self.event_keys: set[tuple[object, ...]] = set()

    @property
    def latest_clock(self) -> int:
        return self.newest["clock"]

    def _admit(self, key: str, k: int, seen: np.ndarray) -> str | None:
        if k >= self.ticks:
            return "future_tick"
        if seen[k]:
            return "stale_tick"
        seen[k] = True
        self.newest[key] = max(self.newest[key], k)
        return None

    def add(self, msg: wire.Message) -> str | None:
        """Take one validated message of the world (or a report); None if taken, else why not."""
        if isinstance(msg, wire.Clock):
            why = self._admit("clock", msg.k, self.clock_seen)
            if why is None:
                k = msg.k
                self.poses[k] = msg.poses
                self.leader[k] = msg.leader
                self.edge_up[k] = msg.edges_up
                self.pin_up[k] = msg.pins_up
                self.alive[k] = msg.alive
                self.hats[k] = msg.hats
                if self.delay is not None and msg.delays is not None:
                    self.delay[k] = msg.delays
            return why
        if isinstance(msg, wire.Applied):
            why = self._admit("applied", msg.k, self.applied_seen)
            if why is None:
                self.applied[msg.k] = msg.u
                self.commanded[msg.k] = [(np.nan, np.nan) if c is None else c for c in msg.cmd]
                self.realtime = self.realtime or msg.source is not None
            return why
        if isinstance(msg, wire.Event):
            # an event never runs ahead of the tick in progress; each is taken once
            if msg.k > self.ticks or msg.k > self.latest_clock + 2:
                return "future_tick"
            ident = (msg.k, msg.type, msg.level, repr(sorted(msg.detail.items())))
            if ident in self.event_keys:
                return "stale_tick"
            self.event_keys.add(ident)
            self.events.append({"k": msg.k, "type": msg.type, "level": msg.level, **msg.detail})
            return None
        if isinstance(msg, wire.Done):
            if self.done is not None:
                return "duplicate"
            if msg.k > self.ticks or msg.k < self.latest_clock:
                return "future_tick" if msg.k > self.ticks else "stale_tick"
            self.done = msg
            self.poses[msg.k] = msg.poses
            self.leader[msg.k] = msg.leader
            return None
        if isinstance(msg, wire.Report):
            key = f"{msg.role}/{msg.id}"
            if key in self.reports:
                return "duplicate"
            self.reports[key] = msg
            return None
        return "wrong_kind"

    def progress(self) -> Progress:
        ticks = self.ticks
        ok = ~np.isnan(self.applied[:, 0, 0]) & ~np.isnan(self.poses[1:, :, 0]).any(axis=1)
        bad = np.nonzero(~ok)[0]
        complete = int(bad[0]) if bad.size else ticks
        newest = max(self.newest["clock"], self.newest["applied"])
        missing = [int(k) for k in range(0, newest + 1) if not (self.clock_seen[k] and self.applied_seen[k])]
        if self.done is not None and self.done.k <= ticks:
            missing = [k for k in missing if k < self.done.k]
        return Progress(complete, missing)

    def finish(self) -> Trace:
        """The trace up to the last complete tick (all of it for a finished run)."""
        k = self.progress().complete_ticks
        events = sorted(self.events, key=lambda e: (int(e["k"]), str(e["type"])))
        for key in sorted(self.reports):
            rep = self.reports[key]
            if rep.rejected:
                events.append({"k": k, "type": "rejected", "role": rep.role, "id": rep.id, "counts": dict(rep.rejected)})
        return Trace(
            dt=self.sc.dt,
            poses=self.poses[: k + 1].copy(),
            commanded=self.commanded[:k].copy(),
            applied=self.applied[:k].copy(),
            leader=self.leader[: k + 1].copy(),
            edge_up=self.edge_up[:k].copy(),
            pin_up=self.pin_up[:k].copy(),
            events=[e for e in events if int(e["k"]) <= k],
            delay=None if self.delay is None else self.delay[:k].copy(),
        )
