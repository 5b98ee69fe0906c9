"""Opening Zenoh sessions with chatterfree's defaults.

Defaults: multicast scouting off, gossip off, nothing listens unless ``listen``
is given (pass loopback endpoints, e.g. :func:`free_tcp_endpoint`), and a
failed connect or listen fails fast with :class:`TransportError`.

Precedence when ``config_file`` (json5) is given, highest first:

1. explicit arguments: ``mode`` always; ``listen``/``connect`` when non-empty;
2. values set in the file (a key counts as set when its value differs from
   zenoh's built-in default for that key);
3. our defaults (see above; ``connect/timeout_ms`` = ``open_timeout``,
   ``connect/exit_on_failure`` = true, ``listen/exit_on_failure`` = true,
   ``connect/retry`` = 100 ms doubling to 1 s, ``scouting/delay`` = 0,
   ``transport/link/tx/lease`` = 60 s: measured here, a client stopped for 15 s kept its
   session and liveliness token only when both ends announced a lease longer than the stop;
   ``transport/shared_memory/enabled`` = false: with it on, a router refused local sessions
   beyond about 360).

Measured with zenoh 1.10.2: a taken/unassignable listen port raises ``ZError``
at once.  A refused client connect raises at once with zenoh's own defaults,
but with ours it is retried (every 100 ms, backing off to 1 s) until
``open_timeout``, so a child may start shortly before its router.  A TCP
endpoint that accepts and never speaks Zenoh would stall ``open`` for
``transport/unicast/open_timeout`` (10 s); ``connect/timeout_ms`` plus a
watchdog thread bound every case by about ``open_timeout``.
"""

from __future__ import annotations

import json
import socket
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

__all__ = ["TransportError", "MODES", "SecureIdentity", "build_config", "open_session", "free_tcp_endpoint", "one_line",
           "is_loopback_endpoint"]

MODES = ("router", "client", "peer")
LEASE_MS = 60_000


class TransportError(RuntimeError):
    """A Zenoh session could not be configured, opened or used."""


def one_line(exc: BaseException) -> str:
    """Zenoh errors end with ' at /path/to/file.rs:LINE.'; keep the human part."""
    text = " ".join(str(exc).split())
    cut = text.find(" at /")
    return (text[:cut] if cut > 0 else text).rstrip(" .!") or type(exc).__name__


_MAX_IDENTITY_BYTES = 64 * 1024
_MAX_ROUTER_CONFIG_BYTES = 16 * 1024 * 1024


def _read_json(path: Path, limit: int) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            data = fh.read(limit + 1)
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror or exc}") from None
    if len(data) > limit:
        raise ValueError(f"{path} is larger than {limit} bytes")
    try:
        value = json.loads(data)
    except ValueError as exc:
        raise ValueError(f"{path} is not JSON: {exc}") from None
    if not isinstance(value, dict):
        raise ValueError(f"{path} does not hold a JSON object")
    return value


@dataclass(frozen=True)
class SecureIdentity:
    """One process's credentials: the run's CA, its own key and certificate, and, for a process
    that can be the run's router, the access-control rules it enforces.

    :meth:`from_dir` reads a directory written by ``chatterfree certs`` (``ca.pem``, ``key.pem``,
    ``cert.pem``, ``identity.json``, and ``router.json5`` for a router); the paths are those of
    the directory as it is seen now, wherever it was written or mounted.
    """

    ca: str
    cert: str
    key: str
    info: dict[str, Any] = field(default_factory=dict)
    access_control: dict[str, Any] | None = None

    @classmethod
    def from_dir(cls, path: Path | str) -> SecureIdentity:
        """Read an identity directory; ValueError (one line) naming what is missing or wrong."""
        d = Path(path)
        if not d.is_dir():
            raise ValueError(f"{d} is not a directory of credentials (made by `chatterfree certs`)")
        files = {name: d / name for name in ("ca.pem", "cert.pem", "key.pem")}
        for name, f in files.items():
            if not f.is_file():
                raise ValueError(f"{d} has no {name}")
        info = _read_json(d / "identity.json", _MAX_IDENTITY_BYTES) if (d / "identity.json").is_file() else {}
        acl = None
        if (d / "router.json5").is_file():
            router = _read_json(d / "router.json5", _MAX_ROUTER_CONFIG_BYTES)
            acl = router.get("access_control")
            if not isinstance(acl, dict):
                raise ValueError(f"{d / 'router.json5'} has no access_control section")
        return cls(str(files["ca.pem"].resolve()), str(files["cert.pem"].resolve()), str(files["key.pem"].resolve()),
                   info, acl)

    @property
    def cn(self) -> str:
        return str(self.info.get("cn", "?"))


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether a ``proto/host:port`` endpoint is reachable from this machine only."""
    import ipaddress

    _proto, _, rest = endpoint.partition("/")
    host = rest.rpartition(":")[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _secure(cfg: zenoh.Config, mode: str, identity: SecureIdentity, endpoints: Sequence[str]) -> None:
    """TLS with this identity on every link; a router also demands client certificates and
    enforces the identity's access-control rules (default deny)."""
    for ep in endpoints:
        if not ep.startswith("tls/"):
            raise TransportError(f"secure mode needs tls/ endpoints, got {ep!r}")
    _insert(cfg, "transport/link/protocols", ["tls"])
    # a client presents its certificate only with enable_mtls set on its side too
    tls = {"root_ca_certificate": identity.ca, "connect_private_key": identity.key,
           "connect_certificate": identity.cert, "enable_mtls": True}
    if mode == "router":
        if identity.access_control is None:
            raise TransportError(f"the identity {identity.cn!r} cannot be the run's router (it has no router.json5)")
        tls.update(listen_private_key=identity.key, listen_certificate=identity.cert)
        _insert(cfg, "access_control", identity.access_control)
    for key, value in tls.items():
        _insert(cfg, f"transport/link/tls/{key}", value)


def _is_set(cfg: zenoh.Config, default: zenoh.Config, key: str) -> bool:
    current: object = json.loads(cfg.get_json(key))
    initial: object = json.loads(default.get_json(key))
    return current != initial


def _insert(cfg: zenoh.Config, key: str, value: Any) -> None:
    try:
        cfg.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise TransportError(f"bad zenoh config {key}={value!r}: {one_line(exc)}") from None


def build_config(
    *,
    mode: str,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: str | None = None,
    open_timeout: float = 5.0,
    settings: Mapping[str, Any] | None = None,
    secure: SecureIdentity | None = None,
) -> zenoh.Config:
    """Build the ``zenoh.Config`` that :func:`open_session` would use; ``settings`` are
    further zenoh config keys of the caller (they win over the file).

    With ``secure``, every link is TLS with that identity and nothing else is accepted (the
    identity's settings apply over the file's).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if config_file is not None:
        try:
            cfg = zenoh.Config.from_file(config_file)
        except Exception as exc:
            raise TransportError(
                f"cannot load zenoh config {config_file}: {one_line(exc)}") from None
    else:
        cfg = zenoh.Config()
    default = zenoh.Config()
    ours: dict[str, Any] = {
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "scouting/delay": 0,  # zenoh waits 500 ms in open() for scouting we disabled
        "listen/endpoints": [],
        "connect/endpoints": [],
        "connect/timeout_ms": int(open_timeout * 1000),
        "connect/exit_on_failure": True,
        # a refused connect is retried until connect/timeout_ms
        "connect/retry": {"period_init_ms": 100, "period_max_ms": 1000,
                          "period_increase_factor": 2.0},
        "listen/exit_on_failure": True,
        # a process stopped for up to a minute (SIGSTOP, a debugger, a swapped-out VM) keeps its
        # session: both ends must announce the long lease, each expires the other on it
        "transport/link/tx/lease": LEASE_MS,
        # measured with zenoh 1.10.2: with shared memory on (zenoh's default), a router on this
        # host refuses new local sessions once it holds about 360 (a GENERIC close in answer to
        # their OpenSyn; each session maps a segment of its own), so a swarm of 512 never starts.
        # Off, messages above 3 kB (a clock of N >= 100) cross the loopback socket instead of a
        # segment, and a follower holds 2-4 MB less (docs/scaling.md)
        "transport/shared_memory/enabled": False,
    }
    for key, value in ours.items():
        if config_file is None or not _is_set(cfg, default, key):
            _insert(cfg, key, value)
    for key, value in (settings or {}).items():
        _insert(cfg, key, value)
    _insert(cfg, "mode", mode)
    if listen:
        _insert(cfg, "listen/endpoints", list(listen))
    if connect:
        _insert(cfg, "connect/endpoints", list(connect))
    if secure is not None:
        _secure(cfg, mode, secure, [*listen, *connect])
    return cfg


def open_session(
    *,
    mode: str,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: str | None = None,
    open_timeout: float = 5.0,
    settings: Mapping[str, Any] | None = None,
    secure: SecureIdentity | None = None,
) -> zenoh.Session:
    """Open a session; raise :class:`TransportError` (one line) within ~``open_timeout`` s."""
    cfg = build_config(mode=mode, listen=listen, connect=connect, config_file=config_file, open_timeout=open_timeout,
                       settings=settings, secure=secure)
    where = f"mode={mode} listen={list(listen)} connect={list(connect)}"
    result = _Opening()
    lock = threading.Lock()

    def worker() -> None:
        try:
            session = zenoh.open(cfg)
        except BaseException as exc:  # noqa: BLE001 - reported to the caller
            result.error = exc
            return
        with lock:
            if result.abandoned:
                session.close()  # the caller gave up; do not leak a live session
            else:
                result.session = session

    thread = threading.Thread(target=worker, name="zenoh-open", daemon=True)
    thread.start()
    thread.join(open_timeout + 1.0)
    with lock:
        if result.session is not None:
            return result.session
        result.abandoned = True
    if result.error is not None:
        raise TransportError(f"cannot open zenoh session ({where}): {one_line(result.error)}")
    raise TransportError(f"cannot open zenoh session ({where}): timed out after {open_timeout:g} s")


@dataclass
class _Opening:
    """What the thread that opens a session hands back: the session or the error, and whether
    the caller stopped waiting (then the thread closes the session it still gets)."""

    session: zenoh.Session | None = None
    error: BaseException | None = None
    abandoned: bool = False


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """Return ``tcp/<host>:<port>`` for a port that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        port = sock.getsockname()[1]
    return f"tcp/{host}:{port}"
