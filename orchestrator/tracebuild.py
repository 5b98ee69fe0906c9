"""Rebuild a run's Trace from its wire messages (live in the recorder, or from an MCAP log).

Both paths feed the same decoded messages, in the same order per topic, through
:class:`TraceBuilder`, so ``chatterfree summarize`` reproduces the live summary.
"""

from __future__ import annotations

import numpy as np

from chatterfree.consensus.trace import Trace


_SEQUENTIAL = ("clock", "state", "applied", "leader")


class TraceBuilder:
    def __init__(self, sc) -> None:
        self.sc = sc
        n, ticks, e = sc.n, sc.ticks, len(sc.edge_list)
        self.poses = np.full((ticks + 1, n, 3), np.nan)
        self.commanded = np.full((ticks, n, 2), np.nan)
        self.applied = np.full((ticks, n, 2), np.nan)
        self.leader = np.full((ticks + 1, 5), np.nan)
        self.edge_up = np.zeros((ticks, e), dtype=bool)
        self.pin_up = np.zeros((ticks, n), dtype=bool)
        self.alive = np.ones((ticks, n), dtype=bool)
        self.events: list[dict] = []
        self.done: dict | None = None
        self.reports: dict[str, dict] = {}
        self.next_k: dict[str, int] = {}
        self.last_event_k = 0
        self.clock_seen = np.zeros(ticks, dtype=bool)
        self.latest_clock = -1

    def add(self, topic: str, msg: dict, *, trusted: bool = False) -> bool:
        """Add one validated message (``topic`` is its key without the run prefix).

        Live, clock, state/<i>, applied and leader are taken only as the next tick of their
        key (first wins), events only in tick order and not ahead of the clock, so replays and
        forged future ticks are refused. Reading a log back (``trusted``) takes what the
        recorder accepted.
        Returns whether the message was taken.
        """
        kind = msg["kind"]
        k = msg.get("k")
        ticks = self.sc.ticks
        if kind in ("done", "report"):
            if kind == "done":
                self.done = self.done or msg
            else:
                self.reports.setdefault(f"{msg['role']}/{msg['id']}", msg)
            return True
        if k is None or k > ticks:
            return False
        if not trusted:
            if kind in _SEQUENTIAL:
                # Each of these keys has one publisher that sends ticks 0, 1, 2, ... in order,
                # and Zenoh keeps one key's order; anything but the next tick is a replay or a
                # forgery, however far this recorder lags behind the run.
                if k != self.next_k.get(topic, 0):
                    return False
                self.next_k[topic] = k + 1
            elif kind == "event":
                if k > self.latest_clock + 2 or k < self.last_event_k:
                    return False
                self.last_event_k = k
            elif k > self.latest_clock + 2:
                return False
        if kind == "clock":
            if k >= ticks or self.clock_seen[k]:
                return False
            self.clock_seen[k] = True
            self.latest_clock = max(self.latest_clock, k)
            self.edge_up[k] = msg["edges_up"]
            self.pin_up[k] = msg["pins_up"]
            self.alive[k] = msg["alive"]
        elif kind == "state":
            slot = self.poses[k, msg["id"] - 1]
            if not np.isnan(slot[0]):
                return False
            slot[:] = msg["pose"]
        elif kind == "applied":
            if k >= ticks or not np.isnan(self.applied[k, 0, 0]):
                return False
            self.applied[k] = msg["u"]
            self.commanded[k] = [(np.nan, np.nan) if c is None else c for c in msg["cmd"]]
        elif kind == "leader":
            if not np.isnan(self.leader[k, 0]):
                return False
            self.leader[k, :3] = msg["pose"]
            self.leader[k, 3:] = msg["vel"]
        elif kind == "event":
            self.events.append({"k": k, "type": msg["type"], "level": msg["level"], **msg["detail"]})
        # control, share, feedforward, inject: recorded as they crossed, not part of the trace
        return True

    def complete_ticks(self) -> int:
        """Ticks 0..K-1 for which the world's applied controls and the next poses are present."""
        ok = ~np.isnan(self.applied[:, 0, 0]) & ~np.isnan(self.poses[1:, :, 0]).any(axis=1)
        bad = np.nonzero(~ok)[0]
        return int(bad[0]) if bad.size else self.sc.ticks

    def finish(self) -> Trace:
        """The trace up to the last complete tick (all of it for a finished run)."""
        k = self.complete_ticks()
        events = sorted(self.events, key=lambda e: (e["k"], e["type"]))
        for key in sorted(self.reports):
            rep = self.reports[key]
            if rep["rejected"]:
                events.append({"k": k, "type": "rejected", "role": rep["role"], "id": rep["id"], "counts": rep["rejected"]})
        return Trace(
            dt=self.sc.dt,
            poses=self.poses[: k + 1].copy(),
            commanded=self.commanded[:k].copy(),
            applied=self.applied[:k].copy(),
            leader=self.leader[: k + 1].copy(),
            edge_up=self.edge_up[:k].copy(),
            pin_up=self.pin_up[:k].copy(),
            events=[e for e in events if e["k"] <= k],
        )
