"""Samples held until their author is vouched for, the same way in every role.

A sample and its author's liveliness token travel on different paths: a role can receive
the world's first clock, or the leader's first reference, before the token that says which
session the author is. Such a sample is neither taken nor refused: it is held, in arrival
order, and handled again once a token arrives. The buffer is bounded; what does not fit is
refused by the role with its own reason.
"""

from __future__ import annotations

from collections.abc import Hashable
from itertools import count
from typing import Generic, TypeVar

__all__ = ["Held"]

T = TypeVar("T")


class Held(Generic[T]):
    """At most ``capacity`` entries, oldest first. An entry held under a ``slot`` replaces the
    one that slot held (a channel of which only the newest sample matters)."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._entries: dict[Hashable, T] = {}
        self._serial = count()

    def hold(self, entry: T, slot: Hashable | None = None) -> bool:
        """Keep ``entry``; False when the buffer is full (the caller refuses it)."""
        key = (None, next(self._serial)) if slot is None else ("slot", slot)
        if key not in self._entries and len(self._entries) >= self.capacity:
            return False
        self._entries[key] = entry
        return True

    def release(self) -> list[T]:
        """Everything held, oldest first; the buffer is empty afterwards."""
        entries, self._entries = list(self._entries.values()), {}
        return entries

    def __len__(self) -> int:
        return len(self._entries)

    def __bool__(self) -> bool:
        return bool(self._entries)
