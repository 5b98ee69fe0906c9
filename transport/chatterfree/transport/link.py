"""The Link: one Zenoh session of one process in one run.

Receiving without a Python callback per sample. Per-tick data arrives on *channels*:
subscriptions with a Zenoh FIFO (or ring) channel handler, drained by the role's own thread
in :meth:`Link.recv`. Rare inputs (liveliness changes, ``done``, injections, intrusion
watches) arrive on *watches*: callbacks that only append to a side queue (zenoh-python runs
each on a thread of its own that sleeps until a sample comes; run on Zenoh's network thread
instead, a watch that wakes the role deadlocks a liveliness subscriber with history).

Deadlines without a thread. A channel's ``recv()`` has no timeout, so while the role's thread
is blocked on a channel, something must put an empty sample on that channel's key, delivered
to this session only (``Locality.SESSION_LOCAL``), when the deadline passes or a watch queued
something, and at least every ``MAX_BLOCK_S`` so that the other channels are looked at (a
role waits on the channel it expects, but a sample may come on another). The watch does it
from its callback. For a deadline, Zenoh's own query timeout is
the timer: ``recv`` sends a session-local query to a queryable of this link that keeps every
query unanswered (a ring channel nobody drains), with the time left as its timeout; when the
query times out, Zenoh drops its reply callback, and that drop (run by Zenoh's timer task, no
Python thread) puts the empty sample. A query
is sent only when no pending one fires before the deadline: however many waits a tick has,
they cost at most one query per ``MAX_BLOCK_S`` (about 8 µs each); on the hot path the role's
thread writes one attribute and compares two floats per wait. Empty samples are never returned.

Signals: zenoh-python's ``recv`` runs Python's signal handlers every 100 ms while it blocks,
so a StopFlag is set within that time; the role loop sees it at its next item or deadline.

Publishing: declared publishers with the kind's Zenoh encoding; each plain publisher stamps
its puts with one ``source_info`` made when it is declared (receivers use its session id to
tell sessions apart), so a put allocates nothing. An advanced publisher (``cache`` > 0, for a
recovering subscriber) stamps its own.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from typing import Any, NamedTuple, TypeVar

import zenoh
import zenoh.ext
import zenoh.handlers

from . import keys, wire
from .session import TransportError, one_line

__all__ = ["Item", "Link", "PUT", "DELETE", "MAX_BLOCK_S"]

log = logging.getLogger(__name__)

PUT = b"PUT"
DELETE = b"DELETE"
_LOCAL = zenoh.Locality.SESSION_LOCAL
# timer queries the link's queryable holds; pushing out the oldest ends it (a no-op once it timed
# out, a spurious wake-up if it had not: only with more timers pending at once than this)
_HELD_QUERIES = 256
MAX_BLOCK_S = 0.1  # the longest a wait goes without looking at every channel


class Item(NamedTuple):
    """One received sample or liveliness change."""

    tag: str
    key: str
    payload: bytes  # PUT or DELETE for liveliness changes
    source: str | None  # zid of the publishing session, if it stamped its samples
    t_ns: int  # time.monotonic_ns() when the role's thread took it
    attachment: bytes | None = None  # the sample's attachment (kept for keys outside the run: another system's metadata)


def _wake_key(key_expr: str) -> str:
    return "/".join("_wake" if chunk in ("*", "**") or "*" in chunk else chunk for chunk in key_expr.split("/"))


_Entity = TypeVar("_Entity")  # a declared Zenoh entity (subscriber, publisher, token, ...)


def _on_drop(on_drop: Callable[[], None]) -> zenoh.handlers.Callback[Any]:
    """A reply handler that ignores replies and runs ``on_drop``, on Zenoh's own thread, when
    its query ends."""
    return zenoh.handlers.Callback(_ignore, on_drop, indirect=False)


class _Channel:
    __slots__ = ("tag", "sub", "wake")

    def __init__(self, tag: str, sub: Any, wake: zenoh.Publisher) -> None:
        self.tag = tag
        self.sub = sub
        self.wake = wake  # puts an empty sample to this session only


class _Publisher:
    """A declared publisher; a plain one stamps its puts with its own source info, made once
    (an advanced publisher, which keeps a cache for late or stalled subscribers, stamps its own)."""

    __slots__ = ("pub", "put")

    def __init__(self, pub: Any, stamp: bool = True) -> None:
        self.pub = pub
        if stamp:
            info = zenoh.SourceInfo(pub.id, 0)
            zput = pub.put

            def put(payload: bytes) -> None:
                zput(payload, source_info=info)
            self.put: Callable[[bytes], None] = put
        else:
            self.put = pub.put


class _Timers:
    """Deadlines as session-local queries that time out (see the module docstring)."""

    def __init__(self, session: zenoh.Session, key: str, wake: Callable[[], None]) -> None:
        self._session = session
        self._key = key
        self._wake = wake
        self._lock = threading.Lock()
        self._pending: dict[int, float] = {}  # timer id -> the deadline it stands for
        self._next_id = 0
        self.first: float | None = None  # the earliest deadline a pending timer stands for
        self.queryable = session.declare_queryable(key, zenoh.handlers.RingChannel(_HELD_QUERIES), allowed_origin=_LOCAL)

    def cover(self, deadline: float, now: float) -> None:
        """Make sure a wake-up comes at or before ``deadline`` (``time.monotonic``)."""
        first = self.first
        if first is not None and first <= deadline:
            return
        with self._lock:
            self._next_id += 1
            tid = self._next_id
            self._pending[tid] = deadline
            self.first = deadline if self.first is None else min(self.first, deadline)
        try:
            self._session.get(self._key, _on_drop(lambda: self._fired(tid)), timeout=max(0.0, deadline - now),
                              allowed_destination=_LOCAL)
        except zenoh.ZError as exc:  # the session is closing
            log.debug("timer query failed: %s", exc)
            self._fired(tid)

    def _fired(self, tid: int) -> None:
        with self._lock:
            if self._pending.pop(tid, None) is None:
                return
            self.first = min(self._pending.values(), default=None)
        self._wake()


def _ignore(_reply: Any) -> None:
    """A timer query's replies: there are none (its queryable never answers)."""


class Link:
    """One session for one run; every key lies under ``chatterfree/<run_id>/``."""

    def __init__(self, session: zenoh.Session, run_id: str, *, close_session: bool = True) -> None:
        self.run_id = keys.validate_run_id(run_id)
        self._head = keys.prefix(run_id) + "/"
        self._session = session
        self.zid = str(session.info.zid())
        self._close_session = close_session
        self._publishers: dict[str, _Publisher] = {}
        self._channels: list[_Channel] = []
        self._by_tag: dict[str, _Channel] = {}
        self._side: collections.deque[Item] = collections.deque()
        self._entities: list[Any] = []
        self._lock = threading.Lock()
        self._closed = False
        self._blocked: _Channel | None = None  # the channel the role's thread waits on, if it does
        self._timers = _Timers(session, f"{self._head}_timer/{self.zid}", self._poke)
        self._entities.append(self._timers.queryable)

    # ------------------------------------------------------------------ helpers
    def _check_key(self, key: str) -> str:
        if not key.startswith(self._head):
            raise ValueError(f"key {key!r} is outside run {self.run_id!r}")
        if self._closed:
            raise TransportError(f"link of run {self.run_id!r} is closed")
        return key

    def _keep(self, entity: _Entity) -> _Entity:
        with self._lock:
            self._entities.append(entity)
        return entity

    @property
    def session(self) -> zenoh.Session:
        return self._session

    @property
    def closed(self) -> bool:
        return self._closed

    # ------------------------------------------------------------------ publishing
    def publisher(self, key: str, kind: str | None = None, *, drop: bool = False, express: bool = False,
                  cache: int = 0) -> _Publisher:
        """Cached publisher for ``key``: reliable, BLOCK congestion control unless ``drop``.

        ``drop``: a subscriber that does not keep up (stopped, stalled) never blocks this
        process; its samples are dropped instead. ``cache`` > 0: an advanced publisher that keeps
        the last ``cache`` samples and announces its sequence numbers, so a subscriber that
        declared :meth:`channel` with ``recover`` gets back every sample it missed.
        """
        pub = self._publishers.get(key)
        if pub is not None:
            return pub
        self._check_key(key)
        if kind is None:
            spec = keys.spec_of(key[len(self._head):])
            kind = spec.kind if spec is not None and spec.kind else None
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                encoding = zenoh.Encoding(wire.encoding_of(kind)) if kind else None
                congestion = zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK
                if cache > 0:
                    zpub: Any = zenoh.ext.declare_advanced_publisher(
                        self._session, key, encoding=encoding, congestion_control=congestion, express=express,
                        cache=zenoh.ext.CacheConfig(max_samples=cache),
                        sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=0.5, sporadic_heartbeat=None))
                    pub = _Publisher(zpub, stamp=False)
                else:
                    zpub = self._session.declare_publisher(key, encoding=encoding, congestion_control=congestion, express=express)
                    pub = _Publisher(zpub)
                self._publishers[key] = pub
        return pub

    def put(self, key: str, payload: bytes, kind: str | None = None) -> None:
        if self._closed:
            raise TransportError(f"link of run {self.run_id!r} is closed")
        try:
            self.publisher(key, kind).put(payload)
        except zenoh.ZError as exc:
            raise TransportError(f"put on {key} failed: {one_line(exc)}") from None

    def send(self, key: str, msg: wire.Message) -> None:
        """Encode and publish a wire message."""
        self.put(key, wire.encode(msg), msg.KIND)

    def matched(self, key: str) -> bool:
        """Whether a subscriber anywhere matches the (plain) publisher of ``key``."""
        pub = self.publisher(key)
        return bool(pub.pub.matching_status.matching)

    def wait_matched(self, key: str, timeout: float, stop: Callable[[], bool] = lambda: False) -> bool:
        """Wait (at most ``timeout`` s) until a subscriber matches ``key``'s publisher."""
        end = time.monotonic() + timeout
        while not self.matched(key):
            if stop() or time.monotonic() >= end:
                return False
            time.sleep(0.005)
        return True

    # ------------------------------------------------------------------ receiving
    def channel(self, key_expr: str, tag: str, *, capacity: int = 256, ring: bool = False, recover: bool = False,
                history: int = 0) -> None:
        """Per-tick data on ``key_expr``, taken by :meth:`recv` as ``Item(tag, ...)``.

        ``ring`` keeps only the newest ``capacity`` samples, so a consumer that falls behind
        never blocks the network; FIFO keeps every sample. ``recover``: an advanced subscriber
        that detects samples it missed from a caching publisher and fetches them again (they
        then arrive after newer ones). ``history``: a subscriber that joins late first gets the
        last ``history`` samples from a caching publisher. The role must not publish on
        ``key_expr`` itself.
        """
        self._check_key(key_expr)
        handler: zenoh.handlers.RingChannel[zenoh.Sample] | zenoh.handlers.FifoChannel[zenoh.Sample] = (
            zenoh.handlers.RingChannel(capacity) if ring else zenoh.handlers.FifoChannel(capacity))
        if recover or history:
            sub: Any = zenoh.ext.declare_advanced_subscriber(
                self._session, key_expr, handler, allowed_origin=zenoh.Locality.ANY,
                recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True) if recover else None,
                history=zenoh.ext.HistoryConfig(max_samples=history) if history else None)
        else:
            sub = self._session.declare_subscriber(key_expr, handler, allowed_origin=zenoh.Locality.ANY)
        wake = self._session.declare_publisher(_wake_key(key_expr), allowed_destination=_LOCAL)
        ch = _Channel(tag, sub, wake)
        self._keep(sub)
        self._keep(wake)
        self._channels.append(ch)
        self._by_tag[tag] = ch

    def watch(self, key_expr: str, tag: str) -> None:
        """Rare data on ``key_expr`` from other sessions, queued by a callback that only appends."""
        self._check_key(key_expr)
        side = self._side
        mono = time.monotonic_ns

        def on_sample(sample: zenoh.Sample) -> None:
            info = sample.source_info
            side.append(Item(tag, str(sample.key_expr), sample.payload.to_bytes(),
                             None if info is None else str(info.source_id.zid), mono()))
            self._poke()

        self._keep(self._session.declare_subscriber(key_expr, on_sample, allowed_origin=zenoh.Locality.REMOTE))

    def watch_liveliness(self, key_expr: str, tag: str, *, history: bool = True) -> None:
        """Queue ``Item(tag, key, PUT | DELETE, ...)`` for token changes (``history``: the present ones too)."""
        self._check_key(key_expr)
        side = self._side
        mono = time.monotonic_ns
        delete = zenoh.SampleKind.DELETE

        def on_change(sample: zenoh.Sample) -> None:
            side.append(Item(tag, str(sample.key_expr), DELETE if sample.kind == delete else PUT, None, mono()))
            self._poke()

        self._keep(self._session.liveliness().declare_subscriber(key_expr, on_change, history=history))

    def _item(self, ch: _Channel, sample: zenoh.Sample) -> Item | None:
        payload = sample.payload.to_bytes()
        if not payload:
            return None  # a wake-up
        info = sample.source_info
        return Item(ch.tag, str(sample.key_expr), payload, None if info is None else str(info.source_id.zid),
                    time.monotonic_ns())

    def poll(self) -> Item | None:
        """The next queued item without waiting: watches first, then the channels in order."""
        side = self._side
        if side:
            return side.popleft()
        if self._closed:
            return None
        for ch in self._channels:
            while True:
                sample = ch.sub.try_recv()
                if sample is None:
                    break
                item = self._item(ch, sample)
                if item is not None:
                    return item
        return None

    def take_all(self, tag: str) -> list[Item]:
        """Everything queued on channel ``tag`` now, oldest first, without waiting."""
        if self._closed:
            return []
        ch = self._by_tag[tag]
        out: list[Item] = []
        while True:
            sample = ch.sub.try_recv()
            if sample is None:
                return out
            item = self._item(ch, sample)
            if item is not None:
                out.append(item)

    def recv(self, wait_on: str | None = None, deadline: float | None = None) -> Item | None:
        """Next item; block on channel ``wait_on`` (default: the first) until ``deadline``
        (``time.monotonic()``), or until a watch queues something. None at the deadline."""
        while True:
            item = self.poll()
            if item is not None:
                return item
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                return None
            if self._closed or not self._channels:
                time.sleep(min(0.01, max(0.0, (deadline - now) if deadline is not None else 0.01)))
                if self._closed:
                    return None
                continue
            ch = self._by_tag[wait_on] if wait_on is not None else self._channels[0]
            self._blocked = ch  # from here on, a watch or a timer wakes this wait
            self._timers.cover(now + MAX_BLOCK_S if deadline is None else min(deadline, now + MAX_BLOCK_S), now)
            if self._side:  # queued between poll() and the line above: do not sleep on it
                self._blocked = None
                continue
            try:
                sample = ch.sub.recv()
            except Exception:  # the subscriber was undeclared (closing)
                self._blocked = None
                return None
            self._blocked = None
            item = self._item(ch, sample)
            if item is not None:
                return item

    def drain(self) -> list[Item]:
        """Everything queued now, without waiting."""
        out: list[Item] = []
        while True:
            item = self.poll()
            if item is None:
                return out
            out.append(item)

    # ------------------------------------------------------------------ waking a blocked recv
    def _poke(self) -> None:
        """A watch queued something or a deadline came: wake the role's thread if it waits on a channel."""
        ch = self._blocked
        if ch is not None:
            try:
                ch.wake.put(b"")
            except Exception as exc:  # closing
                log.debug("wake failed: %s", exc)

    # ------------------------------------------------------------------ liveliness
    def declare_token(self, key: str) -> zenoh.LivelinessToken:
        """A liveliness token, withdrawn on :meth:`close` or process death."""
        self._check_key(key)
        return self._keep(self._session.liveliness().declare_token(key))

    def liveliness_alive(self, key_expr: str, timeout: float) -> set[str]:
        """Keys of the tokens matching ``key_expr`` alive now (waits at most ``timeout``)."""
        self._check_key(key_expr)
        alive: set[str] = set()
        for reply in self._session.liveliness().get(key_expr, timeout=timeout):
            if reply.ok is not None:
                alive.add(str(reply.ok.key_expr))
        return alive

    # ------------------------------------------------------------------ queries
    def serve(self, key: str, reply_bytes: Callable[[], bytes]) -> None:
        """Answer queries on ``key`` with ``reply_bytes()`` (quick, never blocking)."""
        self._check_key(key)

        def on_query(query: zenoh.Query) -> None:
            try:
                query.reply(key, reply_bytes())
            except Exception as exc:  # never let a callback raise into zenoh
                log.warning("queryable %s failed: %s", key, exc)

        self._keep(self._session.declare_queryable(key, on_query))

    def query(self, key: str, timeout: float, *, attempt_timeout: float = 0.5, retry_interval: float = 0.05,
              stop: Callable[[], bool] = lambda: False) -> bytes | None:
        """First OK reply payload for ``key``, retrying until ``timeout`` s; else None."""
        self._check_key(key)
        deadline = time.monotonic() + timeout
        while not stop():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            for reply in self._session.get(key, timeout=min(attempt_timeout, remaining)):
                if reply.ok is not None:
                    return bytes(reply.ok.payload.to_bytes())
            time.sleep(min(retry_interval, max(0.0, deadline - time.monotonic())))
        return None

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Undeclare everything and close the session (if owned); idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities = [p.pub for p in self._publishers.values()] + self._entities[::-1]
            self._publishers.clear()
            self._entities.clear()
        self._poke()
        for entity in entities:
            try:
                entity.undeclare()
            except Exception as exc:
                log.debug("undeclare failed: %s", exc)
        if self._close_session:
            try:
                self._session.close()
            except Exception as exc:
                log.debug("session close failed: %s", exc)

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
