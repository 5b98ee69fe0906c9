"""Start-up shared by every process role: connect, fetch the run's scenario, announce readiness.

A role needs only a run id and an endpoint. It fetches the scenario from the orchestrator's
``scenario`` queryable (retrying until ``--startup-timeout``), declares its subscriptions,
then its liveliness token ``alive/<role>/<id>``: the world starts tick 0 only when every
expected token is present.
"""

from __future__ import annotations

import os
import signal
import sys
import threading

import msgpack

from chatterfree.consensus.scenario import Scenario, parse_scenario
from chatterfree.transport import keys
from chatterfree.transport.bus import Bus
from chatterfree.transport.session import TransportError, open_session

from . import errors
from .errors import RunAborted, UsageError


def encode_run_config(sc: Scenario, *, record: bool) -> bytes:
    return msgpack.packb({"v": 1, "toml": sc.source, "origin": sc.origin, "record": record}, use_bin_type=True)


def decode_run_config(payload: bytes) -> tuple[Scenario, bool]:
    cfg = msgpack.unpackb(payload, raw=False)
    if not isinstance(cfg, dict) or cfg.get("v") != 1:
        raise RunAborted("the orchestrator served a run config of an unknown version")
    return parse_scenario(cfg["toml"], cfg.get("origin") or "<served scenario>"), bool(cfg.get("record", True))


def connect_bus(args, *, default_mode: str = "client") -> Bus:
    """Open this role's session: a router if --listen is given, else a client of --connect."""
    try:
        keys.validate_run_id(args.run)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    mode = "router" if args.listen else default_mode
    if mode == "client" and not args.connect and not args.zenoh_config:
        raise UsageError("give --connect ENDPOINT (or --listen to act as the router)")
    try:
        session = open_session(mode=mode, listen=args.listen, connect=args.connect, config_file=args.zenoh_config,
                               open_timeout=min(10.0, args.startup_timeout))
    except TransportError as exc:
        raise RunAborted(str(exc)) from None
    return Bus(session, args.run)


def fetch_run_config(bus: Bus, run: str, timeout: float) -> tuple[Scenario, bool]:
    payload = bus.query(keys.scenario(run), timeout)
    if payload is None:
        raise RunAborted(f"no scenario served for run {run!r} within {timeout:g} s (is the orchestrator running?)")
    return decode_run_config(payload)


class StopFlag:
    """Set by SIGINT/SIGTERM; roles poll it in their loops (every wait has a deadline).

    A watchdog then guarantees the exit: a process still alive ``hard_exit_s`` after the
    signal (stuck in start-up, or in a put to a router that is gone) leaves with exit code 5.
    """

    def __init__(self, hard_exit_s: float = 4.0) -> None:
        self.event = threading.Event()
        self.hard_exit_s = hard_exit_s
        self._watchdog: threading.Timer | None = None
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handle)

    def _handle(self, signum, frame) -> None:
        self.event.set()
        if self._watchdog is None:
            self._watchdog = threading.Timer(self.hard_exit_s, os._exit, args=(errors.INTERRUPTED,))
            self._watchdog.daemon = True
            self._watchdog.start()

    def __bool__(self) -> bool:
        return self.event.is_set()


def run_role(args) -> int:
    role = args.command
    if role == "world":
        from chatterfree.world.world import run_world as fn
    elif role == "leader":
        from chatterfree.agents.leader import run_leader as fn
    elif role == "follower":
        from chatterfree.agents.follower import run_follower as fn
    else:
        from .recorder import run_recorder as fn
    stop = StopFlag()
    bus = connect_bus(args)
    try:
        return fn(args, bus, stop)
    finally:
        bus.close()
        sys.stdout.flush()

