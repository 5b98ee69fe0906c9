"""A run's credentials: one CA, one key and certificate per role instance, and the router's rules.

``chatterfree certs SCENARIO --out DIR`` writes::

    DIR/ca.pem                      the run's CA certificate (its private key is never written)
    DIR/manifest.json               run id, scenario, robot count, identities, validity
    DIR/<cn>/key.pem                the private key of one role instance (mode 0600)
    DIR/<cn>/cert.pem               its certificate, CN = <cn>, signed by the run's CA
    DIR/<cn>/ca.pem                 the CA certificate again, so that one directory is all a process needs
    DIR/<cn>/identity.json          cn, role, id, run and the robot count
    DIR/<cn>/zenoh.json5            a Zenoh client config with this identity (mutual TLS)
    DIR/<router>/router.json5       for ``orchestrator`` and ``world`` (the two processes that can be
                                    the run's router): mutual TLS plus the access-control rules

with ``<cn>`` one of ``world``, ``leader``, ``record``, ``follower-1`` .. ``follower-N``,
``orchestrator``, ``operator``, ``viewer`` and ``ros2``. Directories are 0700 and files 0600.

The access-control rules (Zenoh's ``access_control``, default deny, subjects matched by the
certificate's common name) are derived from :data:`chatterfree.transport.keys.KEY_TABLE` by
:func:`access_control`: each instance may put on the keys its role publishes (a follower on its
own ``control/i`` only), subscribe to the keys its role reads, declare only its own liveliness
token, and the orchestrator alone serves the ``scenario`` queryable. The ROS 2 bridge (``ros2``)
reads the world's per-tick keys, declares its own liveliness token, and may use the ROS 2 keys of
every domain (rmw_zenoh's ``<domain>/**`` data and ``@ros2_lv/<domain>/**`` tokens), and nothing
else of the run: a ROS 2 system joins a secure run with its credentials.

A process started with ``--secure DIR/<cn>`` uses these files wherever the directory is mounted:
:func:`chatterfree.transport.session.build_config` resolves them against that directory.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import re
import secrets
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from chatterfree.runtime.exits import UsageError
from chatterfree.transport import keys
from chatterfree.transport.session import SecureIdentity

from ..secureflags import INSECURE_WARNING, add_security_flags, check_endpoints, check_identity, check_listen, role_identity

__all__ = ["Identity", "identities", "access_control", "router_config", "client_config", "write_credentials",
           "DEFAULT_HOSTS", "DEFAULT_DAYS", "MAX_ROBOTS", "MAX_HOSTS", "ROUTER_CNS", "Credentials", "check_identity",
           "INSECURE_WARNING", "add_security_flags", "check_listen", "check_endpoints", "role_identity"]

#: Names and addresses a router certificate answers to unless more are given (``--host``):
#: loopback, and the compose service names of the two processes that can be the router.
DEFAULT_HOSTS = ("localhost", "127.0.0.1", "::1", "orchestrator", "world")
DEFAULT_DAYS = 7
MAX_DAYS = 3650
MAX_ROBOTS = 1024
MAX_HOSTS = 64
#: The identities whose certificates may act as the run's router (server authentication).
ROUTER_CNS = ("orchestrator", "world")

_HOST = re.compile(r"[A-Za-z0-9]([A-Za-z0-9.-]{0,251}[A-Za-z0-9])?")


@dataclass(frozen=True)
class Identity:
    """One role instance of a run: its role, its id, and the common name of its certificate."""

    role: str
    id: int

    @property
    def cn(self) -> str:
        return f"follower-{self.id}" if self.role == "follower" else self.role

    @property
    def can_route(self) -> bool:
        return self.cn in ROUTER_CNS


def identities(n: int) -> list[Identity]:
    """Every identity of a run of ``n`` followers, in the order of the plan, then operator, viewer and ros2."""
    return ([Identity("orchestrator", 0), Identity("record", 0), Identity("world", 0), Identity("leader", 0)]
            + [Identity("follower", i) for i in range(1, n + 1)] + [Identity("operator", 0), Identity("viewer", 0), Identity("ros2", 0)])


ROS2_DOMAINS = range(0, 233)  # ROS_DOMAIN_ID


def ros2_grants() -> list[tuple[str, tuple[str, ...], tuple[str, ...]]]:
    """The ROS 2 keys of every domain, both ways: rmw_zenoh's data (``<domain>/**``; a run's keys
    start with ``chatterfree/``, never with a number) and graph tokens (``@ros2_lv/<domain>/**``)."""
    data = tuple(f"{d}/**" for d in ROS2_DOMAINS)
    tokens = tuple(f"@ros2_lv/{d}/**" for d in ROS2_DOMAINS)
    return [("ingress", ("put", *_SUB_READ), data), ("egress", ("put", *_SUB_READ), data),
            ("ingress", ("liveliness_token", *_TOKEN_READ), tokens), ("egress", ("liveliness_token", "reply", *_TOKEN_READ), tokens)]


# ---------------------------------------------------------------------------- the rules
_SUB_READ = ("declare_subscriber",)
_TOKEN_READ = ("declare_liveliness_subscriber", "liveliness_query")


def _reader_expr(run: str, spec: keys.KeySpec) -> str:
    """What readers of ``spec`` may subscribe to: the pattern up to its first placeholder, then ``**``."""
    head = spec.pattern.split("{", 1)[0].rstrip("/")
    return f"{keys.prefix(run)}/{head}/**" if "{" in spec.pattern else f"{keys.prefix(run)}/{spec.pattern}"


def _own_expr(run: str, spec: keys.KeySpec, who: Identity) -> str | None:
    """The key (expression) of ``spec`` that ``who`` may publish on; None if it may not."""
    if spec.publisher == "any":
        if who.role not in keys.PROCESS_ROLES and not (spec.access == "token" and who.role in keys.TOKEN_ROLES):
            return None
        text = spec.pattern.replace("{role}", who.role).replace("{id}", str(who.id)).replace("{zid}", "*")
    elif spec.publisher == who.role:
        text = spec.pattern.replace("{i}", str(who.id) if spec.publisher == "follower" else "*")
    else:
        return None
    return f"{keys.prefix(run)}/{text}"


def _reads_everything(role: str) -> bool:
    return all(role in spec.readers for spec in keys.KEY_TABLE)


def grants(run: str, who: Identity) -> list[tuple[str, tuple[str, ...], tuple[str, ...]]]:
    """``(flow, messages, key expressions)`` allowed for ``who``, as the router sees them.

    ``ingress`` is what the router accepts from ``who``, ``egress`` what it forwards to ``who``.
    A publisher also watches its own keys (to see an impostor) and learns of the subscriptions.
    """
    out: list[tuple[str, tuple[str, ...], tuple[str, ...]]] = []
    samples_put: list[str] = []
    samples_read: list[str] = []
    for spec in keys.KEY_TABLE:
        own = _own_expr(run, spec, who)
        reads = who.role in spec.readers
        if spec.access == "sample":
            if own is not None:
                samples_put.append(own)
                samples_read.append(own)
            if reads:
                samples_read.append(_reader_expr(run, spec))
        elif spec.access == "queryable":
            key = f"{keys.prefix(run)}/{spec.pattern}"
            if own is not None:
                out += [("ingress", ("declare_queryable", "reply"), (key,)), ("egress", ("query",), (key,))]
            if reads:
                out += [("ingress", ("query",), (key,)), ("egress", ("reply", "declare_queryable"), (key,))]
        elif spec.access == "token":
            if own is not None:
                out.append(("ingress", ("liveliness_token",), (own,)))
            if reads:
                every = _reader_expr(run, spec)
                out += [("ingress", _TOKEN_READ, (every,)), ("egress", ("liveliness_token", "reply"), (every,))]
        else:
            raise ValueError(f"unknown access {spec.access!r} of key {spec.pattern!r}")
    if _reads_everything(who.role):
        samples_read = [keys.all_keys(run)]
    if samples_put:
        # a client sends a put only while it knows of a matching subscriber, and a subscription
        # such as the world's control/* or a viewer's ** is not included in control/i: so every
        # publisher learns of every subscription of the run (key expressions only, no data)
        out += [("ingress", ("put",), tuple(samples_put)), ("egress", _SUB_READ, (keys.all_keys(run),))]
    if samples_read:
        out += [("ingress", _SUB_READ, tuple(samples_read)), ("egress", ("put",), tuple(samples_read))]
    if who.role == "ros2":
        out += ros2_grants()
    return out


def access_control(run: str, n: int) -> dict[str, Any]:
    """Zenoh's ``access_control`` section for a run of ``n`` followers: default deny, one subject per CN."""
    keys.validate_run_id(run)
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for who in identities(n):
        ids = []
        for idx, (flow, messages, exprs) in enumerate(grants(run, who)):
            rid = f"{who.cn}:{idx}"
            rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": list(messages),
                          "key_exprs": list(exprs)})
            ids.append(rid)
        subjects.append({"id": who.cn, "cert_common_names": [who.cn]})
        policies.append({"id": who.cn, "rules": ids, "subjects": [who.cn]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def router_config(ident: SecureIdentity, acl: dict[str, Any]) -> dict[str, Any]:
    """A complete Zenoh router config: TLS only, mutual authentication, the access-control rules."""
    return {"transport": {"link": {"protocols": ["tls"], "tls": {
        "root_ca_certificate": ident.ca, "listen_private_key": ident.key, "listen_certificate": ident.cert,
        "enable_mtls": True, "connect_private_key": ident.key, "connect_certificate": ident.cert}}},
        "access_control": acl}


def client_config(ident: SecureIdentity) -> dict[str, Any]:
    """A Zenoh client config presenting this identity over TLS."""
    return {"transport": {"link": {"protocols": ["tls"], "tls": {
        "root_ca_certificate": ident.ca, "connect_private_key": ident.key, "connect_certificate": ident.cert,
        "enable_mtls": True}}}}


# ---------------------------------------------------------------------------- X.509
def _name(cn: str, run: str) -> Any:
    from cryptography.x509 import Name, NameAttribute
    from cryptography.x509.oid import NameOID

    return Name([NameAttribute(NameOID.ORGANIZATION_NAME, "chatterfree"),
                 NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, f"run {run}"), NameAttribute(NameOID.COMMON_NAME, cn)])


def _san(hosts: Iterable[str], cn: str) -> Any:
    from cryptography import x509

    names: list[x509.GeneralName] = [x509.DNSName(cn)]
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            if host != cn:
                names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def _check_host(host: str) -> str:
    try:
        ipaddress.ip_address(host)
        return host
    except ValueError:
        pass
    if _HOST.fullmatch(host) is None:
        raise UsageError(f"--host: {host!r} is neither an IP address nor a DNS name")
    return host


@dataclass(frozen=True)
class Credentials:
    """Where :func:`write_credentials` put a run's files."""

    root: Path
    run: str
    n: int
    not_after: dt.datetime

    def dir(self, cn: str) -> Path:
        return self.root / cn


def _write(path: Path, data: bytes) -> None:
    """Create ``path`` with mode 0600 (never readable by others, even for a moment)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)
    os.chmod(path, 0o600)


def _mkdir(path: Path) -> None:
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(path, 0o700)


def write_credentials(out: Path, *, run: str, n: int, scenario: str, hosts: Iterable[str] = (),
                      days: float = DEFAULT_DAYS) -> Credentials:
    """Create a CA and one key and certificate per identity of the run under ``out``.

    Every call makes a new CA and new keys (rotation is a new call); the CA's private key
    only ever lives in this process's memory, so no further certificate can be signed by it.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    try:
        keys.validate_run_id(run)
    except ValueError as exc:
        raise UsageError(f"--run: {exc}") from None
    if not 1 <= n <= MAX_ROBOTS:
        raise UsageError(f"credentials for {n} followers: at most {MAX_ROBOTS}")
    if not 0 < days <= MAX_DAYS:
        raise UsageError(f"--days must be in (0, {MAX_DAYS}], got {days:g}")
    host_list = list(dict.fromkeys([*DEFAULT_HOSTS, *(_check_host(h) for h in hosts)]))
    if len(host_list) > MAX_HOSTS:
        raise UsageError(f"--host: at most {MAX_HOSTS} names")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: not a directory")
    if out.exists() and any(out.iterdir()):
        raise UsageError(f"--out {out}: not empty (credentials are made once per run; choose a new directory)")
    try:
        _mkdir(out)
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot create directory ({exc.strerror})") from None

    now = dt.datetime.now(dt.UTC).replace(microsecond=0)
    start, end = now - dt.timedelta(minutes=5), now + dt.timedelta(days=days)
    pem = serialization.Encoding.PEM
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = _name(f"chatterfree-ca-{run}", run)
    ca_cert = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
               .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
               .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                            data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                            crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
               .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
               .sign(ca_key, hashes.SHA256()))
    ca_pem = ca_cert.public_bytes(pem)
    _write(out / "ca.pem", ca_pem)
    acl = access_control(run, n)
    listing = []
    for who in identities(n):
        d = out / who.cn
        _mkdir(d)
        key = ec.generate_private_key(ec.SECP256R1())
        usages = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if who.can_route else [])
        cert = (x509.CertificateBuilder().subject_name(_name(who.cn, run)).issuer_name(ca_name).public_key(key.public_key())
                .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                             data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                             crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
                .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
                .add_extension(_san(host_list if who.can_route else (), who.cn), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write(d / "key.pem", key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
        _write(d / "cert.pem", cert.public_bytes(pem))
        _write(d / "ca.pem", ca_pem)
        ident = SecureIdentity.from_dir(d)
        info = {"cn": who.cn, "role": who.role, "id": who.id, "run": run, "robots": n, "scenario": scenario,
                "not_after": end.isoformat(), "router": who.can_route}
        _write(d / "identity.json", (json.dumps(info, indent=2) + "\n").encode())
        _write(d / "zenoh.json5", (json.dumps(client_config(ident), indent=2) + "\n").encode())
        if who.can_route:
            _write(d / "router.json5", (json.dumps(router_config(ident, acl), indent=2) + "\n").encode())
        listing.append({"cn": who.cn, "role": who.role, "id": who.id, "dir": who.cn})
    manifest = {"run": run, "scenario": scenario, "robots": n, "created": now.isoformat(), "not_after": end.isoformat(),
                "router_hosts": host_list, "identities": listing, "nonce": secrets.token_hex(8)}
    _write(out / "manifest.json", (json.dumps(manifest, indent=2) + "\n").encode())
    return Credentials(out, run, n, end)


# ---------------------------------------------------------------------------- chatterfree certs
def add_certs_parser(sub: Any) -> None:
    p = sub.add_parser("certs", help="make a run's credentials: a CA, one key and certificate per role, the router's rules")
    p.add_argument("scenario", help="built-in name or TOML file (gives the number of followers)")
    p.add_argument("--out", required=True, metavar="DIR", help="new or empty directory (created with mode 0700)")
    p.add_argument("--run", default=None, help="run id the credentials are for (default: the scenario's name)")
    p.add_argument("--host", action="append", default=[], metavar="NAME",
                   help="another DNS name or IP address clients dial to reach the router (repeatable); "
                        f"always included: {', '.join(DEFAULT_HOSTS)}")
    p.add_argument("--days", type=float, default=DEFAULT_DAYS, help=f"validity in days (default {DEFAULT_DAYS})")
    p.add_argument("--owner", default=None, metavar="UID[:GID]",
                   help="give every file to this user (e.g. 10001 for the container image's user; needs the right to chown)")


def default_run_id(name: str) -> str:
    """The run id a scenario name gives by default (that of ``compose`` and ``certs``)."""
    slug = re.sub(r"[^A-Za-z0-9_-]", "-", name)[:64]
    return slug or "run"


def _owner(text: str) -> tuple[int, int]:
    uid, _, gid = text.partition(":")
    if not uid.isdigit() or (gid and not gid.isdigit()) or int(uid) > 2**31 or (gid and int(gid) > 2**31):
        raise UsageError(f"--owner needs UID or UID:GID (numbers), got {text!r}")
    return int(uid), int(gid or uid)


def cmd_certs(args: Any) -> int:
    from chatterfree.consensus.scenario import load_scenario

    sc = load_scenario(args.scenario)
    run = args.run if args.run is not None else default_run_id(sc.name)
    owner = _owner(args.owner) if args.owner is not None else None
    if len(args.host) > MAX_HOSTS:
        raise UsageError(f"--host: at most {MAX_HOSTS} names")
    out = Path(args.out)
    creds = write_credentials(out, run=run, n=sc.n, scenario=sc.name, hosts=args.host, days=args.days)
    if owner is not None:
        try:
            for path in [out, *sorted(out.rglob("*"))]:
                os.chown(path, *owner)
        except OSError as exc:
            raise UsageError(f"--owner {args.owner}: cannot chown {path} ({exc.strerror})") from None
    root = out.resolve()
    print(f"credentials for run {run!r} ({sc.n} followers, valid until {creds.not_after:%Y-%m-%d %H:%M} UTC) in {root}:")
    print(f"  CA certificate            {root / 'ca.pem'} (its private key was not kept)")
    print(f"  one directory per process {root}/<cn>/ with key.pem (0600), cert.pem, ca.pem, identity.json, zenoh.json5")
    print(f"  <cn>                      {', '.join(w.cn for w in identities(sc.n) if w.role != 'follower')}, "
          f"follower-1 .. follower-{sc.n}")
    print(f"  router configs            {root / 'orchestrator' / 'router.json5'}, {root / 'world' / 'router.json5'} "
          "(mutual TLS, access control, default deny)")
    print(f"use: chatterfree serve {args.scenario} --run {run} --listen tls/HOST:7447 --secure {root / 'orchestrator'}")
    return 0
