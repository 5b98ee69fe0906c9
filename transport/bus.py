"""The Bus: one Zenoh session, one inbox queue, used by every role.

All Zenoh callbacks only append ``Item(tag, key, payload, recv_monotonic_ns)``
to a single ``queue.SimpleQueue``; the role's own thread does the work by
calling :meth:`Bus.get` with a timeout.  Publishers use
``CongestionControl.BLOCK`` so lockstep traffic is never dropped.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import zenoh
import zenoh.handlers

from . import keys
from .session import TransportError, _one_line

__all__ = ["Item", "Bus", "PUT", "DELETE"]

log = logging.getLogger(__name__)

PUT = b"PUT"
DELETE = b"DELETE"


class Item(NamedTuple):
    """One received sample (or liveliness change) as queued by a callback."""

    tag: str
    key: str
    payload: bytes
    t_ns: int  # time.monotonic_ns() at reception


class Bus:
    """Wraps one session for one run; keys must lie under ``chatterfree/<run_id>/``.

    ``express`` is the default for new publishers (True disables batching; it made
    no measurable difference to a 55-byte ping-pong on loopback, ~240-260 µs
    either way, so zenoh's default False is kept).  ``direct_callbacks`` runs our
    enqueue-only callbacks on zenoh's network thread (unstable ``indirect=False``;
    about -20 µs, within noise).  ``close_session`` makes :meth:`close` close it.
    """

    def __init__(self, session: zenoh.Session, run_id: str, *, express: bool = False,
                 direct_callbacks: bool = False, close_session: bool = True) -> None:
        self.run_id = keys.validate_run_id(run_id)
        self._head = keys.prefix(run_id) + "/"
        self._session = session
        self._express = express
        self._direct = direct_callbacks
        self._close_session = close_session
        self._inbox: queue.SimpleQueue[Item] = queue.SimpleQueue()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._entities: list[Any] = []  # subscribers, queryables, tokens
        self._lock = threading.Lock()
        self._closed = False

    # ------------------------------------------------------------------ helpers
    def _check_key(self, key: str) -> str:
        if not key.startswith(self._head):
            raise ValueError(f"key {key!r} is outside run {self.run_id!r}")
        if self._closed:
            raise TransportError(f"bus of run {self.run_id!r} is closed")
        return key

    def _handler(self, fn: Callable[[Any], None]) -> Any:
        """Plain callable (zenoh runs it on its Python callback thread), or with
        ``direct_callbacks`` an ``indirect=False`` Callback run on the network thread
        (safe here only because our callbacks just enqueue)."""
        if self._direct:
            return zenoh.handlers.Callback(fn, indirect=False)
        return fn

    def _keep(self, entity: Any) -> Any:
        with self._lock:
            self._entities.append(entity)
        return entity

    @property
    def session(self) -> zenoh.Session:
        """The underlying session (for diagnostics)."""
        return self._session

    @property
    def closed(self) -> bool:
        return self._closed

    # ------------------------------------------------------------------ publishing
    def publisher(self, key: str, *, express: bool | None = None) -> zenoh.Publisher:
        """Cached publisher for ``key`` (BLOCK congestion control, reliable)."""
        pub = self._publishers.get(key)
        if pub is not None:
            return pub
        self._check_key(key)
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = self._session.declare_publisher(
                    key,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    express=self._express if express is None else express,
                )
                self._publishers[key] = pub
        return pub

    def put(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key`` through the cached publisher."""
        if self._closed:
            raise TransportError(f"bus of run {self.run_id!r} is closed")
        try:
            self.publisher(key).put(payload)
        except zenoh.ZError as exc:
            raise TransportError(f"put on {key} failed: {_one_line(exc)}") from None

    # ------------------------------------------------------------------ receiving
    def subscribe(self, key_expr: str, tag: str, *, local: bool = False) -> None:
        """Queue every sample matching ``key_expr`` as ``Item(tag, ...)``.

        Own-session puts are excluded (``Locality.REMOTE``) unless ``local``.
        """
        self._check_key(key_expr)
        put = self._inbox.put
        mono = time.monotonic_ns

        def on_sample(sample: zenoh.Sample) -> None:
            t = mono()
            put(Item(tag, str(sample.key_expr), sample.payload.to_bytes(), t))

        origin = zenoh.Locality.ANY if local else zenoh.Locality.REMOTE
        sub = self._session.declare_subscriber(key_expr, self._handler(on_sample),
                                               allowed_origin=origin)
        self._keep(sub)

    def get(self, timeout: float) -> Item | None:
        """Next queued item, or ``None`` once ``timeout`` seconds have passed."""
        try:
            if timeout <= 0:
                return self._inbox.get_nowait()
            return self._inbox.get(timeout=timeout)
        except queue.Empty:
            return None

    def pending(self) -> int:
        """Approximate number of queued items."""
        return self._inbox.qsize()

    # ------------------------------------------------------------------ liveliness
    def declare_token(self, key: str) -> zenoh.LivelinessToken:
        """Declare a liveliness token, withdrawn on :meth:`close` or process death."""
        self._check_key(key)
        return self._keep(self._session.liveliness().declare_token(key))

    def watch_liveliness(self, key_expr: str, tag: str, *, history: bool = False) -> None:
        """Queue ``Item(tag, key, b"PUT" | b"DELETE", t_ns)`` for token changes.

        ``history=True`` also reports the tokens alive at declaration as PUTs.
        """
        self._check_key(key_expr)
        put = self._inbox.put
        mono = time.monotonic_ns
        delete = zenoh.SampleKind.DELETE

        def on_change(sample: zenoh.Sample) -> None:
            t = mono()
            put(Item(tag, str(sample.key_expr), DELETE if sample.kind == delete else PUT, t))

        sub = self._session.liveliness().declare_subscriber(
            key_expr, self._handler(on_change), history=history)
        self._keep(sub)

    def liveliness_alive(self, key_expr: str, timeout: float) -> set[str]:
        """Keys of the tokens matching ``key_expr`` alive now (waits at most ``timeout``)."""
        self._check_key(key_expr)
        alive: set[str] = set()
        for reply in self._session.liveliness().get(key_expr, timeout=timeout):
            if reply.ok is not None:
                alive.add(str(reply.ok.key_expr))
        return alive

    # ------------------------------------------------------------------ queries
    def serve(self, key: str, reply_bytes_fn: Callable[[], bytes]) -> None:
        """Answer queries on ``key`` with ``reply_bytes_fn()`` (must be quick, non-blocking)."""
        self._check_key(key)

        def on_query(query: zenoh.Query) -> None:
            try:
                query.reply(key, reply_bytes_fn())
            except Exception as exc:  # never let a callback raise into zenoh
                log.warning("queryable %s failed: %s", key, exc)
                try:
                    query.reply_err(str(exc).encode())
                except Exception:
                    pass

        self._keep(self._session.declare_queryable(key, on_query))

    def query(self, key: str, timeout: float, *, attempt_timeout: float = 0.5,
              retry_interval: float = 0.05) -> bytes | None:
        """First OK reply payload for ``key``, retrying until ``timeout`` s; else ``None``.

        Retries cover a server that is declared after the caller starts.
        """
        self._check_key(key)
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            for reply in self._session.get(key, timeout=min(attempt_timeout, remaining)):
                if reply.ok is not None:
                    return reply.ok.payload.to_bytes()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            time.sleep(min(retry_interval, remaining))

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Undeclare everything and close the session (if owned); idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities = list(self._publishers.values()) + self._entities[::-1]
            self._publishers.clear()
            self._entities.clear()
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

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
