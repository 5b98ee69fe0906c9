"""The security flags of every command that opens a session (``--secure DIR``, ``--insecure``)
and their checks: what a role process needs of :mod:`.launch.security`, without the rest of it
(making credentials), so that a follower imports no launcher module."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from chatterfree.runtime.exits import UsageError
from chatterfree.transport.session import SecureIdentity


def check_identity(path: str, *, run: str, cn: str | None = None, robots: int | None = None) -> SecureIdentity:
    """The identity in directory ``path``, refused (UsageError) unless it was made for this run
    (and, when given, for this common name and robot count)."""
    try:
        ident = SecureIdentity.from_dir(Path(path))
    except ValueError as exc:
        raise UsageError(f"--secure: {exc}") from None
    info = ident.info
    if info.get("run") != run:
        raise UsageError(f"--secure {path}: these credentials are for run {info.get('run')!r}, not {run!r} "
                         f"(make new ones: chatterfree certs SCENARIO --run {run} --out DIR)")
    if cn is not None and info.get("cn") != cn:
        raise UsageError(f"--secure {path}: this is the identity of {info.get('cn')!r}, not of {cn!r}")
    if robots is not None and info.get("robots") != robots:
        raise UsageError(f"--secure {path}: these credentials are for {info.get('robots')} followers, "
                         f"the scenario has {robots}")
    return ident


INSECURE_WARNING = ("warning: {what} {where} without TLS or access control (--insecure): anyone who reaches "
                    "{it} can join the run, read every key and publish on every key")


def add_security_flags(p: Any, identity: str) -> None:
    """``--secure DIR`` (this process's credentials) and ``--insecure`` on a command."""
    p.add_argument("--secure", metavar="DIR", default=None,
                   help=f"credentials of this process ({identity}), made by `chatterfree certs`: mutual TLS, "
                        "and access control when this process is the run's router")
    p.add_argument("--insecure", action="store_true",
                   help="allow listening on an address other than loopback without TLS (prints a warning)")


def check_listen(command: str, listen: Iterable[str], *, secure: bool, insecure: bool) -> None:
    """Refuse (exit 2) a plain listen beyond loopback unless ``--insecure``; warn when it is given."""
    import sys

    from chatterfree.transport.session import is_loopback_endpoint

    if secure and insecure:
        raise UsageError("--secure and --insecure exclude each other")
    exposed = [ep for ep in listen if not is_loopback_endpoint(ep)]
    if secure or not exposed:
        return
    if not insecure:
        raise UsageError(f"listening on {', '.join(exposed)} (not loopback) needs --secure DIR (credentials from "
                         "`chatterfree certs`), or --insecure to run without TLS and access control")
    print(f"chatterfree {command}: " + INSECURE_WARNING.format(what="listening on", where=", ".join(exposed), it="it"),
          file=sys.stderr, flush=True)


def check_endpoints(endpoints: Iterable[str], *, secure: bool) -> None:
    """A secure process speaks TLS only: refuse (exit 2) any other endpoint."""
    plain = [ep for ep in endpoints if not ep.startswith("tls/")]
    if secure and plain:
        raise UsageError(f"--secure needs tls/ endpoints, got {', '.join(plain)}")


def role_identity(command: str, args: Any) -> str | None:
    """Check a role command's ``--secure``/``--insecure``; the credentials directory, or None."""
    listen = getattr(args, "listen", []) or []
    check_listen(command, listen, secure=args.secure is not None, insecure=args.insecure)
    if args.secure is None:
        return None
    check_endpoints([*listen, *args.connect], secure=True)
    cn = f"follower-{args.id}" if command == "follower" else command
    check_identity(args.secure, run=args.run, cn=cn)
    return str(args.secure)
