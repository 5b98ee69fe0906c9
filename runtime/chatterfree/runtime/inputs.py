"""A role's inputs: its subscriptions declared on its Link, and taken by the one loop.

Every key of the run (``chatterfree/<run>/...``) is declared on the Link as the role's
:class:`~.role.Sub` says. A role may also read keys outside the run (a plant reads its
robots' own topics, which another system names): those are subscribed on the Link's
session with a callback that only appends to a bounded queue, taken by the role's own
thread like everything else (no thread of ours), attachments kept. Nothing wakes the loop when such a sample
arrives, so while any is declared the loop looks at them at least every ``OUTSIDE_POLL_S``,
and whenever it wakes for anything else.
"""

from __future__ import annotations

import collections
import time
from typing import Any

from chatterfree.transport import keys
from chatterfree.transport.link import Item, Link

from .role import Sub

__all__ = ["Inputs", "OUTSIDE_POLL_S"]

OUTSIDE_POLL_S = 0.01


class _Outside:
    """The samples of one key expression outside the run, newest last, at most ``capacity``:
    ``ring`` keeps the newest (the oldest is dropped), ``channel`` and ``watch`` keep the oldest
    (a sample that finds the queue full is dropped). Drops are counted."""

    def __init__(self, sub: Sub) -> None:
        if sub.mode not in ("channel", "ring", "watch"):
            raise ValueError(f"{sub.key_expr}: a key outside the run takes samples only (channel, ring or watch), not {sub.mode!r}")
        self.tag, self.ring, self.capacity = sub.tag, sub.mode == "ring", sub.capacity
        self.queue: collections.deque[Item] = collections.deque(maxlen=sub.capacity if self.ring else None)
        self.dropped = 0

    def on_sample(self, sample: Any) -> None:  # on a Zenoh thread: only append
        if len(self.queue) >= self.capacity:
            self.dropped += 1
            if not self.ring:
                return
        info, att = sample.source_info, sample.attachment
        self.queue.append(Item(self.tag, str(sample.key_expr), sample.payload.to_bytes(),
                               None if info is None else str(info.source_id.zid), time.monotonic_ns(),
                               None if att is None else att.to_bytes()))


class Inputs:
    """recv/drain over the Link and the inputs outside the run, with the Link's signature."""

    def __init__(self, link: Link) -> None:
        self.link = link
        self.outside: list[_Outside] = []
        self._subscribers: list[Any] = []  # kept so that they live as long as the role
        self._head = keys.prefix(link.run_id) + "/"

    def declare(self, subs: list[Sub]) -> Inputs:
        link = self.link
        for sub in subs:
            if not sub.key_expr.startswith(self._head):
                queue = _Outside(sub)
                self._subscribers.append(link.session.declare_subscriber(sub.key_expr, queue.on_sample))
                self.outside.append(queue)
            elif sub.mode in ("channel", "ring", "recover"):
                link.channel(sub.key_expr, sub.tag, capacity=sub.capacity, ring=sub.mode == "ring", recover=sub.mode == "recover",
                             history=sub.history)
            elif sub.mode == "watch":
                link.watch(sub.key_expr, sub.tag)
            elif sub.mode == "tokens":
                link.watch_liveliness(sub.key_expr, sub.tag, history=True)
            else:
                raise ValueError(f"unknown subscription mode {sub.mode!r}")
        return self

    def _poll_outside(self) -> Item | None:
        for queue in self.outside:
            if queue.queue:
                return queue.queue.popleft()
        return None

    def recv(self, wait_on: str | None = None, deadline: float | None = None) -> Item | None:
        if not self.outside:
            return self.link.recv(wait_on, deadline)
        item = self._poll_outside()
        if item is not None:
            return item
        look = time.monotonic() + OUTSIDE_POLL_S
        return self.link.recv(wait_on, look if deadline is None else min(deadline, look))

    def drain(self) -> list[Item]:
        items = self.link.drain()
        while (item := self._poll_outside()) is not None:
            items.append(item)
        return items

    @property
    def dropped_outside(self) -> int:
        return sum(q.dropped for q in self.outside)
