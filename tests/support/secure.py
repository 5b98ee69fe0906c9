"""Secure swarms in tests: a run's credentials, TLS endpoints, client sessions with one identity.

Everything is real: certificates made by ``chatterfree certs``'s own code, Zenoh sessions over
TCP+TLS. The processes of a plan are started by the launcher,
:class:`chatterfree.orchestrator.launch.swarm.Swarm`.
"""

from __future__ import annotations

from pathlib import Path

from chatterfree.orchestrator.launch.security import write_credentials
from chatterfree.transport.link import Link
from chatterfree.transport.session import SecureIdentity, free_tcp_endpoint, open_session


def tls_endpoint(host: str = "127.0.0.1") -> str:
    return "tls/" + free_tcp_endpoint(host).split("/", 1)[1]


def credentials(root: Path, run: str, n: int, hosts: tuple[str, ...] = ()) -> Path:
    write_credentials(root, run=run, n=n, scenario="test", hosts=hosts)
    return root


def client(endpoint: str, run: str, identity_dir: Path, open_timeout: float = 10.0) -> Link:
    """A client Link presenting the identity in ``identity_dir``."""
    return Link(open_session(mode="client", connect=[endpoint], secure=SecureIdentity.from_dir(identity_dir),
                             open_timeout=open_timeout), run)
