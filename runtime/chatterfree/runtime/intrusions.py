"""Counting intrusions, the same way in every role: samples on a key that only this role
publishes, or that come from a session which may not send them, by key and source session."""

from __future__ import annotations

from collections.abc import Callable

from chatterfree.transport import keys

__all__ = ["Intrusions"]

EventSink = Callable[[str, str, dict[str, object]], None]  # (type, level, detail)


class Intrusions:
    """Counts by (key within the run, source zid); ``unknown`` for a sample without a source.
    With an ``event`` sink, the first of each (key, source) is also an ``intrusion`` event."""

    def __init__(self, run: str, event: EventSink | None = None) -> None:
        self._head = len(keys.prefix(run)) + 1
        self.event = event
        self.counts: dict[tuple[str, str], int] = {}

    def count(self, key: str, source: str | None, why: str = "") -> None:
        key, sid = key[self._head:], source or "unknown"
        first = (key, sid) not in self.counts
        self.counts[(key, sid)] = self.counts.get((key, sid), 0) + 1
        if first and self.event is not None:
            self.event("intrusion", "error", {"key": key, "source": sid, "why": why})

    def as_list(self) -> list[dict[str, object]]:
        """The report's form: one entry per (key, source), sorted."""
        return [{"key": key, "source": src, "count": c} for (key, src), c in sorted(self.counts.items())]

    def __bool__(self) -> bool:
        return bool(self.counts)
