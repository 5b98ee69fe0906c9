"""A role as an OS process: connect, fetch the run config, declare inputs, announce, run, report.

A role process needs only a run id and an endpoint (:class:`Connection`). It fetches the
run config from the orchestrator's ``scenario`` queryable (retrying until the start-up
timeout), declares its subscriptions, lets the role start, then declares its liveliness
token ``alive/<role>/<id>/<zid>``: the world starts tick 0 only when every expected token is
present, so nothing of the run is sent before every subscription exists.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from chatterfree.consensus.scenario import Scenario, ScenarioError, parse_scenario
from chatterfree.transport import keys, wire
from chatterfree.transport.link import Link
from chatterfree.transport.session import SecureIdentity, TransportError, open_session

from . import exits
from .exits import RunAborted, UsageError
from .inputs import Inputs
from .role import Role, run
from .say import say
from .stopflag import StopFlag

__all__ = ["Connection", "RoleConfig", "RunSetup", "connect", "fetch_run", "run_process", "encode_run_config"]


@dataclass(frozen=True)
class Connection:
    """How a process reaches its run: a router of its own (``listen``) or a client (``connect``)."""

    run: str
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    zenoh_config: str | None = None
    secure: str | None = None  # a credentials directory of `chatterfree certs`: mutual TLS (and ACL as router)


@dataclass(frozen=True)
class RoleConfig:
    """What every role process is started with."""

    connection: Connection
    startup_timeout: float = 30.0
    id: int = 0
    extra: dict[str, object] = field(default_factory=dict)

    def number(self, name: str, default: float) -> float:
        """The role setting ``name`` as a float (``default`` if unset)."""
        value = self.extra.get(name, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise UsageError(f"{name} must be a number, got {value!r}")
        return float(value)


@dataclass(frozen=True)
class RunSetup:
    """The run a role takes part in, as served by the orchestrator."""

    scenario: Scenario
    config: wire.RunConfig

    @property
    def ctx(self) -> wire.Ctx:
        return wire.Ctx(robots=self.scenario.n, edges=len(self.scenario.edge_list))

    def setting(self, name: str, default: object) -> object:
        return self.config.settings.get(name, default)


def encode_run_config(sc: Scenario, *, record: bool, settings: dict[str, object] | None = None) -> bytes:
    return wire.encode(wire.run_config(sc.source, sc.origin, record=record, settings=settings))


def connect(conn: Connection, startup_timeout: float, settings: dict[str, object] | None = None) -> Link:
    """Open this process's session: a router if it listens, else a client of ``connect``, trying
    for the whole ``startup_timeout`` (which grows with N and the load: hundreds of processes
    connecting at once to one loaded router take longer than any fixed bound)."""
    try:
        keys.validate_run_id(conn.run)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    mode = "router" if conn.listen else "client"
    if mode == "client" and not conn.connect and not conn.zenoh_config:
        raise UsageError("give --connect ENDPOINT (or --listen to act as the router)")
    try:
        identity = SecureIdentity.from_dir(conn.secure) if conn.secure is not None else None
    except ValueError as exc:
        raise UsageError(f"--secure: {exc}") from None
    try:
        session = open_session(mode=mode, listen=conn.listen, connect=conn.connect, config_file=conn.zenoh_config,
                               open_timeout=startup_timeout, settings=settings, secure=identity)
    except TransportError as exc:
        raise RunAborted(str(exc)) from None
    return Link(session, conn.run)


def fetch_run(link: Link, timeout: float, stop: Callable[[], bool] = lambda: False) -> RunSetup:
    """The run config from the orchestrator's queryable, with its scenario parsed."""
    payload = link.query(keys.scenario(link.run_id), timeout, stop=stop)
    if payload is None:
        if stop():
            raise KeyboardInterrupt
        raise RunAborted(f"no run config served for run {link.run_id!r} within {timeout:g} s "
                         "(is `chatterfree run` or `chatterfree serve` running with this run id?)")
    try:
        cfg = wire.decode(payload, wire.RunConfig)
    except wire.WireError as exc:
        raise RunAborted(f"the run config served for run {link.run_id!r} is not valid: {exc}") from None
    try:
        sc = parse_scenario(cfg.toml, cfg.origin or "<served scenario>")
    except ScenarioError as exc:
        raise RunAborted(f"the served scenario does not load: {exc}") from None
    return RunSetup(sc, cfg)


class LinkOutbox:
    """A role's outbox in a process: encode, then put on the link."""

    def __init__(self, link: Link) -> None:
        self.link = link

    def send(self, key: str, msg: wire.Message) -> None:
        self.link.send(key, msg)


def run_process(cfg: RoleConfig, build: Callable[[RoleConfig, RunSetup, LinkOutbox, Link], Role], *,
                session: dict[str, object] | None = None, linger_s: float = 0.0) -> int:
    """Run one role in this process until it finishes; returns its exit code. The role's
    :meth:`~.role.Role.close` runs on every way out, before the session closes.

    ``session``: zenoh config keys of this role. ``linger_s``: how long the session stays open
    after the role's last message (the world's done must reach everyone before its router goes).
    """
    stop = StopFlag()
    link = connect(cfg.connection, cfg.startup_timeout, session)
    role: Role | None = None
    try:
        setup = fetch_run(link, cfg.startup_timeout, stop=lambda: bool(stop))
        if setup.setting("over", None) is not None:
            say(f"run {link.run_id!r} is over ({setup.setting('over', '')}): nothing to do")
            return exits.OK
        role = build(cfg, setup, LinkOutbox(link), link)
        inputs = Inputs(link).declare(role.subscriptions())
        role.start()
        if not role.finished:
            link.declare_token(keys.alive(link.run_id, role.role, cfg.id, link.zid))
        code = run(role, inputs.recv, inputs.drain, link.take_all, lambda: bool(stop))
        rep = None if role.reported else role.report()
        if rep is not None:
            try:
                link.send(keys.report(link.run_id, role.role, cfg.id), rep)
            except TransportError:
                pass
        if linger_s > 0 and not stop:
            time.sleep(linger_s)
        return code
    except KeyboardInterrupt:
        return exits.INTERRUPTED
    finally:
        if role is not None:
            role.close()
        link.close()
        sys.stdout.flush()
