"""The shape of every role, and the one loop that runs them.

A role is a small class: message handlers, a deadline, and work to do when the deadline
passes. It never touches Zenoh. It declares what it listens to (:class:`Sub`), receives
decoded, validated messages in its handlers, and sends through an :class:`Outbox`. Unit
tests build a role with a recording outbox and feed it messages; :func:`run` drives it
from a :class:`~chatterfree.transport.link.Link` in a process.
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

from chatterfree.transport import wire
from chatterfree.transport.link import DELETE, PUT, Item

from . import exits
from .held import Held
from .rejections import Rejections

__all__ = ["Sub", "Outbox", "NOWHERE", "Role", "run", "paced", "PUT", "DELETE", "DEFER", "ABSENT_AFTER_S", "NAP_S"]

DEFER = "defer"  # Role.screen: not yet known whether to take it (kept until redo_deferred)
#: a deadline the loop notices this long after it fell: the process was not running meanwhile
#: (SIGSTOP, a paused VM, a scheduling stall), it was not merely waiting
ABSENT_AFTER_S = 0.1
NAP_S = 0.05  # a paced role looks at its stop flag at least this often while it rests between batches


@dataclass(frozen=True)
class Sub:
    """One input of a role. ``mode``: ``channel`` (every sample, in order), ``ring`` (the newest
    samples only), ``recover`` (every sample, missed ones fetched again from the publisher's
    cache, possibly out of order), ``watch`` (rare, other sessions only) or ``tokens``
    (liveliness changes). ``history``: a channel that joins late gets the publisher's last
    samples first. A key outside the run's (another system's topic) takes samples only
    (``channel``, ``ring``, ``watch``; see :mod:`.inputs`)."""

    key_expr: str
    tag: str
    mode: str = "channel"
    capacity: int = 256
    history: int = 0


class Outbox(Protocol):
    """Where a role's messages go: a Link in a process, a list in a unit test."""

    def send(self, key: str, msg: wire.Message) -> None: ...


class _Nowhere:
    def send(self, key: str, msg: wire.Message) -> None:
        raise RuntimeError(f"this role publishes nothing, yet sent a {msg.KIND} on {key}")


NOWHERE: Outbox = _Nowhere()  # the outbox of a role that only watches

Handler = Callable[[Any, Item], None]


class Role:
    """Base of the world, follower, leader and recorder roles.

    Subclasses register handlers with :meth:`on` (``tag`` -> message class and handler) and
    :meth:`on_tokens`, and override :meth:`deadline` and :meth:`on_time`. ``waiting_on`` names
    the channel whose samples the role expects next; ``finished`` ends the loop with
    ``exit_code``.
    """

    role: ClassVar[str] = ""
    #: channels of which only the newest valid sample matters: a role that fell behind jumps
    #: to it. Every queued sample is decoded and screened (:meth:`screen`); the last one that
    #: passes reaches the handler at :meth:`flush`, the others are counted in ``skipped``.
    LATEST_ONLY: ClassVar[frozenset[str]] = frozenset()
    #: a role without a watchdog behind its stop (a tool's watch) looks at the stop flag at least
    #: this often: a wait on the Link returns only with an item or at its deadline
    LOOK_S: ClassVar[float | None] = None
    #: a role that needs no sample at once (a mirror) takes its inputs in batches, waking for
    #: them at most this often (:func:`paced`): fewer wake-ups, each with more to do
    PACE_S: ClassVar[float | None] = None

    def __init__(self, out: Outbox, ctx: wire.Ctx, now: Callable[[], float] = time.monotonic) -> None:
        self.out = out
        self.ctx = ctx
        self.now = now
        self.rejected = Rejections()
        self.finished = False
        self.exit_code = exits.OK
        self.waiting_on: str | None = None
        self.skipped = 0
        self.reported = False  # the role sent its report itself
        self._handlers: dict[str, tuple[type[wire.Message], Handler]] = {}
        self._token_tags: dict[str, Callable[[str, bool], None]] = {}
        self._raw_tags: dict[str, Callable[[Item], None]] = {}
        self._pending: dict[str, tuple[Any, Item]] = {}
        self._deferred: Held[Item] = Held(max(1, len(self.LATEST_ONLY)))  # the newest of each channel

    # ------------------------------------------------------------------ wiring
    def subscriptions(self) -> list[Sub]:
        raise NotImplementedError

    def on(self, tag: str, cls: type[wire.Message], handler: Handler) -> None:
        self._claim(tag)
        self._handlers[tag] = (cls, handler)

    def on_tokens(self, tag: str, handler: Callable[[str, bool], None]) -> None:
        self._claim(tag)
        self._token_tags[tag] = handler

    def on_raw(self, tag: str, handler: Callable[[Item], None]) -> None:
        """Items of ``tag`` undecoded (intrusion watches look at any payload, a plant its own format)."""
        self._claim(tag)
        self._raw_tags[tag] = handler

    def _claim(self, tag: str) -> None:
        if tag in self._handlers or tag in self._token_tags or tag in self._raw_tags:
            raise ValueError(f"{type(self).__name__}: input tag {tag!r} has a handler already")

    # ------------------------------------------------------------------ dispatch
    def handle(self, item: Item) -> None:
        """Decode, validate and dispatch one item; a bad payload is counted by its reason."""
        tokens = self._token_tags.get(item.tag)
        if tokens is not None:
            tokens(item.key, item.payload == PUT)
            return
        raw = self._raw_tags.get(item.tag)
        if raw is not None:
            raw(item)
            return
        cls, handler = self._handlers[item.tag]
        try:
            msg = wire.decode(item.payload, cls, self.ctx)
        except wire.WireError as exc:
            self.rejected.count(exc.reason)
            return
        if item.tag in self.LATEST_ONLY:
            why = self.screen(item.tag, msg, item)
            if why == DEFER:
                self._deferred.hold(item, slot=item.tag)  # the newest is what matters
                return
            if why is not None:
                self.rejected.count(why)
                return
            if item.tag in self._pending:
                self.skipped += 1
            self._pending[item.tag] = (msg, item)  # one publisher keeps its order: the last is the newest
            return
        handler(msg, item)

    def screen(self, tag: str, msg: Any, item: Item) -> str | None:
        """Why a sample of a LATEST_ONLY channel is refused before it can stand for the newest."""
        return None

    def redo_deferred(self) -> None:
        """Screen again what was deferred (the role learnt what it needed to judge it)."""
        for it in self._deferred.release():
            self.handle(it)

    def flush(self) -> None:
        """Hand the newest screened sample of each LATEST_ONLY channel to its handler."""
        while self._pending and not self.finished:
            tag, (msg, item) = self._pending.popitem()
            self._handlers[tag][1](msg, item)

    # ------------------------------------------------------------------ time
    def start(self) -> None:
        """Called once the subscriptions are declared, before the role's token."""

    def deadline(self) -> float | None:
        """When :meth:`on_time` must run next (``time.monotonic`` scale), or None."""
        return None

    def on_time(self) -> None:
        """The deadline passed; everything that had arrived was handled first."""

    def absent(self, late_s: float) -> None:
        """The loop noticed the deadline ``late_s`` after it fell: this process was not running
        for at least that long, so what others sent meanwhile may still be on its way through
        the transport. Called before :meth:`on_time`; a role whose deadline judges others
        moves it."""

    def stop(self) -> None:
        """SIGINT or SIGTERM: end as soon as the role can, with the interrupted exit code."""
        self.finish(exits.INTERRUPTED)

    def nap(self, seconds: float) -> None:
        """How a paced role rests between batches on the loop (:func:`paced`): on the clock that
        :attr:`now` reads (a unit test's fake clock moves instead)."""
        time.sleep(seconds)

    def finish(self, code: int) -> None:
        self.finished = True
        self.exit_code = code

    def report(self) -> wire.Report | None:
        """This process's end-of-run report, or None for none."""
        return None

    def close(self) -> None:
        """The process is leaving (after the loop, or on an error in it), its session still open."""


def run(role: Role, recv: Callable[[str | None, float | None], Item | None], drain: Callable[[], list[Item]],
        take_all: Callable[[str], list[Item]], stop: Callable[[], bool]) -> int:
    """The loop every role process runs: take the next item and hand it to the role; at the
    role's deadline, first hand it everything that has arrived, then let it judge. A deadline
    noticed more than ABSENT_AFTER_S late tells the role it was absent (:meth:`Role.absent`).
    A role with :attr:`Role.PACE_S` takes what has arrived in batches (:func:`paced`)."""
    stopping = False
    if role.PACE_S is not None:
        recv = paced(recv, drain, role.PACE_S, stop, now=role.now, sleep=role.nap)
    while not role.finished:
        if stop() and not stopping:
            stopping = True
            role.stop()
            if role.finished:
                break
        due = role.deadline()
        look = due if role.LOOK_S is None else min(math.inf if due is None else due, role.now() + role.LOOK_S)
        item = recv(role.waiting_on, look)
        if item is None:
            late = 0.0 if due is None else role.now() - due
            if late > ABSENT_AFTER_S:
                role.absent(late)
            for queued in drain():
                role.handle(queued)
            role.flush()
            if not role.finished:
                role.on_time()
            continue
        role.handle(item)
        if item.tag in role.LATEST_ONLY:
            for queued in take_all(item.tag):
                role.handle(queued)
        role.flush()
    return role.exit_code



def paced(recv: Callable[[str | None, float | None], Item | None], drain: Callable[[], list[Item]], pace_s: float,
          stop: Callable[[], bool], *, now: Callable[[], float] = time.monotonic,
          sleep: Callable[[float], None] = time.sleep) -> Callable[[str | None, float | None], Item | None]:
    """``recv`` for a role that takes its inputs in batches (:attr:`Role.PACE_S`): what has queued
    is handed out one batch at a time, at most one batch every ``pace_s``; between batches it
    sleeps, woken by no sample, until the next batch is due, the caller's deadline passes or
    ``stop`` (looked at every :data:`NAP_S`). With nothing queued when a batch is due, it waits
    for the next item as ``recv`` does, and the next batch is due a pace after that item."""
    batch: collections.deque[Item] = collections.deque()
    due = -math.inf

    def take(wait_on: str | None, deadline: float | None) -> Item | None:
        nonlocal due
        if batch:
            return batch.popleft()
        t = now()
        until = due if deadline is None else min(due, deadline)
        while t < until and not stop():
            sleep(min(until - t, NAP_S))
            t = now()
        if deadline is not None and t >= deadline:
            return None
        due = t + pace_s
        batch.extend(drain())
        if batch:
            return batch.popleft()
        item = recv(wait_on, deadline)  # nothing queued: wait for the next item
        due = now() + pace_s  # and the next batch a pace after it
        return item
    return take
