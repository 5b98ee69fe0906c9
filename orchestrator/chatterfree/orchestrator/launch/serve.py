"""``chatterfree serve``: the orchestrator without the local spawner.

It opens the run's Zenoh session (a router on ``--listen``; or a client of ``--connect``
when only that is given), serves the scenario on ``chatterfree/<run>/scenario`` and then
only watches: the roles are started by someone else (compose, ``ip netns exec``, another
host).  It exits

* after the world's ``done`` arrives, or the world's liveliness token disappears after
  having been seen, *and* every other token of the run is gone (the recorder still needs
  the router to collect reports and write summary.json), bounded by ``--grace``;
* with ABORTED when no world appears within ``--idle-timeout`` s, or when the world
  is alive but silent (no clock) for ``--idle-timeout`` s;
* with INTERRUPTED on SIGINT/SIGTERM before the run ended; a signal after ``done`` (compose
  stopping every container once one exits) only cuts the wait short: the exit code stays the run's.

Its exit code is the run's, as the world's ``done`` gives it: 0 ok, 3 degraded, 4 aborted
(5 interrupted). In compose this process *is* the Zenoh router every other container
connects to. After ``done`` the run config it serves says the run is over, so a process
started late (a follower restarted by compose) ends at once with 0 instead of waiting.

Its watch is a role (:class:`ServeWatch`) on the one loop ``runtime.role.run``.

With ``--secure DIR`` (the ``orchestrator`` credentials of ``chatterfree certs``) the router
accepts TLS links only, demands a certificate of the run's CA from every client, and enforces
the run's access-control rules (default deny). Listening beyond loopback without it needs
``--insecure``.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from chatterfree.runtime import exits
from chatterfree.runtime.exits import RunAborted, UsageError
from chatterfree.runtime.inputs import Inputs
from chatterfree.runtime.process import encode_run_config
from chatterfree.runtime.role import NOWHERE, Role, Sub
from chatterfree.runtime.role import run as run_role
from chatterfree.runtime.say import say
from chatterfree.transport import keys, wire
from chatterfree.transport.link import Item, Link
from chatterfree.transport.session import TransportError, open_session

from .security import add_security_flags, check_endpoints, check_identity, check_listen

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def add_serve_parser(sub, positive_float) -> None:
    p = sub.add_parser("serve", help="serve a scenario to processes started elsewhere (compose, other hosts) and act as their Zenoh router")
    p.add_argument("scenario", help="built-in name or TOML file")
    p.add_argument("--run", required=True, help="run id (key prefix chatterfree/<run>/)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help=f"router endpoint (default {DEFAULT_LISTEN} unless --connect is given)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="join an existing router as a client instead (used only when no --listen is given)")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config (TLS, mTLS, user/password); our keys apply on top")
    p.add_argument("--idle-timeout", type=positive_float("--idle-timeout"), default=120.0,
                   help="give up when no world appears, or the world is silent, this long (default 120 s)")
    p.add_argument("--grace", type=positive_float("--grace"), default=60.0,
                   help="after done, wait at most this long for the other processes (recorder) to leave (default 60 s)")
    p.add_argument("--no-record", action="store_true", help="tell the world not to wait for a recorder")
    add_security_flags(p, "DIR/orchestrator")


def run_serve(args) -> int:
    from chatterfree.consensus.scenario import load_scenario

    try:
        keys.validate_run_id(args.run)
    except ValueError as exc:
        raise UsageError(f"--run: {exc}") from None
    sc = load_scenario(args.scenario)
    config = ServedConfig(sc, record=not args.no_record)
    if args.listen or not args.connect:
        mode, listen, connect = "router", list(args.listen or [DEFAULT_LISTEN]), list(args.connect)
    else:
        mode, listen, connect = "client", [], list(args.connect)
    check_listen("serve", listen, secure=args.secure is not None, insecure=args.insecure)
    identity = check_identity(args.secure, run=args.run, cn="orchestrator", robots=sc.n) if args.secure else None
    if identity is not None and not args.listen and not args.connect:
        listen = ["tls/" + DEFAULT_LISTEN.split("/", 1)[1]]
    check_endpoints([*listen, *connect], secure=identity is not None)
    try:
        session = open_session(mode=mode, listen=listen, connect=connect, config_file=args.zenoh_config, open_timeout=10.0,
                               secure=identity)
    except TransportError as exc:
        raise RunAborted(str(exc)) from None
    bus = Link(session, args.run)
    stop = threading.Event()
    old = {s: signal.signal(s, lambda signum, frame: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _serve_loop(bus, sc, args, config, stop, mode, listen or connect)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        bus.close()
        sys.stdout.flush()


def _say(text: str) -> None:
    say(f"serve: {text}")


class ServedConfig:
    """The run config this process serves; once the world said done it tells late processes
    (a follower restarted by compose after the end) that the run is over."""

    def __init__(self, sc: Any, *, record: bool) -> None:
        self.sc, self.record = sc, record
        self.payload = encode_run_config(sc, record=record)

    def over(self, done: wire.Done) -> None:
        self.payload = encode_run_config(self.sc, record=self.record, settings={"over": done.reason, "code": done.code})

    def __call__(self) -> bytes:
        return self.payload


WORLD_DONE_GRACE_S = 1.0  # done and the world's DELETE travel on different paths: without done yet, look for it this long


class ServeWatch(Role):
    """What ``serve`` watches of the run it serves, on the one role loop: every token of the run,
    the world's clock (activity) and its done. It publishes nothing."""

    role = "orchestrator"
    LOOK_S = 0.2

    def __init__(self, run: str, sc: Any, config: ServedConfig, *, idle_timeout: float, grace: float,
                 now: Callable[[], float] = time.monotonic) -> None:
        super().__init__(NOWHERE, wire.Ctx(robots=sc.n, edges=len(sc.edge_list)), now)
        self.run_id, self.config, self.idle_timeout, self.grace = run, config, idle_timeout, grace
        self.present: set[str] = set()
        self.world_sessions: set[str] = set()
        self.done: wire.Done | None = None
        self.world_lost = False
        self.ending_since: float | None = None
        self.last_activity = now()
        self.waiting_on = "clock"
        self.on_tokens("alive", self.on_token)
        self.on_raw("clock", self.on_clock)
        self.on_raw("done", self.on_done)

    def subscriptions(self) -> list[Sub]:
        run = self.run_id
        return [Sub(keys.done(run), "done", "watch"), Sub(keys.clock(run), "clock", "ring", capacity=4),
                Sub(keys.alive_prefix(run), "alive", "tokens")]

    def on_token(self, key: str, present: bool) -> None:
        parsed = keys.parse_alive(self.run_id, key)
        world = parsed is not None and parsed[0] == "world"
        if present:
            self.present.add(key)
            self.last_activity = self.now()
            if world and parsed is not None:
                if not self.world_sessions:
                    _say("world is up")
                self.world_sessions.add(parsed[2])
        else:
            self.present.discard(key)
            if world and self.world_sessions and self.ending_since is None:
                self.world_lost = True
                self.ending_since = self.now()
        self.check()

    def on_clock(self, item: Item) -> None:
        self.last_activity = self.now()

    def on_done(self, item: Item) -> None:
        if self.done is not None or item.source not in self.world_sessions:
            return
        try:
            self.done = wire.decode(item.payload, wire.Done, self.ctx)
        except wire.WireError as exc:
            _say(f"ignored a malformed done message: {exc}")
            return
        self.config.over(self.done)
        if self.ending_since is None:
            self.ending_since = self.now()
        self.check()

    def check(self) -> None:
        """After the end: leave once every other token is gone, or at the grace's end."""
        if self.ending_since is None or self.finished:
            return
        waited = self.now() - self.ending_since
        if not self.present and (self.done is not None or waited >= WORLD_DONE_GRACE_S):
            self.leave()
        elif waited >= self.grace:
            left = sorted(keys.strip_prefix(self.run_id, k) for k in self.present)
            _say(f"still alive {self.grace:g} s after the end: {', '.join(left)}; leaving anyway")
            self.leave()

    def leave(self) -> None:
        if self.done is None:
            _say("the world left without announcing done" if self.world_lost else "no done message")
            self.finish(exits.ABORTED)
            return
        d = self.done
        _say(f"done after {d.k} ticks: {d.reason}, exit code {d.code} (trajectory sha256 {d.sha256})")
        self.finish(d.code)

    def deadline(self) -> float | None:
        if self.ending_since is None:
            return self.last_activity + self.idle_timeout
        if self.done is None and self.now() < self.ending_since + WORLD_DONE_GRACE_S:
            return self.ending_since + WORLD_DONE_GRACE_S
        return self.ending_since + self.grace

    def on_time(self) -> None:
        if self.ending_since is not None:
            self.check()
        elif self.now() >= self.last_activity + self.idle_timeout:
            _say(f"{'no clock from the world' if self.world_sessions else 'no world appeared'} for {self.idle_timeout:g} s; giving up")
            self.finish(exits.ABORTED)

    def stop(self) -> None:
        if self.done is None:
            _say("interrupted")
            self.finish(exits.INTERRUPTED)
            return
        # the run had ended; only the wait for the others to leave was cut short
        _say(f"stopped while the others were leaving; the run had ended at tick {self.done.k}: {self.done.reason}")
        self.leave()


def _serve_loop(bus: Link, sc: Any, args: Any, config: ServedConfig, stop: threading.Event, mode: str, where: list[str]) -> int:
    run = args.run
    bus.serve(keys.scenario(run), config)
    watch = ServeWatch(run, sc, config, idle_timeout=args.idle_timeout, grace=args.grace)
    inputs = Inputs(bus).declare(watch.subscriptions())
    guard = "mutual TLS, access control" if args.secure else "no TLS"
    _say(f"run {run}: serving scenario {sc.name!r} ({sc.n} followers, {sc.ticks} ticks) as {mode} on {', '.join(where)} ({guard})")
    return run_role(watch, inputs.recv, inputs.drain, bus.take_all, stop.is_set)
