"""mTLS through ``--zenoh-config``: a swarm over ``tls/127.0.0.1:PORT`` gives the inproc hash, and a
client without a certificate signed by the run's CA is refused by the router.

Certificates are made with ``openssl`` into a temporary directory: a test CA, a server certificate
(SAN 127.0.0.1, localhost, orchestrator), a client certificate, and a rogue CA with its own client
certificate.  The zenoh 1.10 keys are ``transport/link/tls/{root_ca_certificate, listen_private_key,
listen_certificate, enable_mtls, connect_private_key, connect_certificate}``.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from chatterfree.orchestrator.launch.plan import plan
from chatterfree.orchestrator.launch.swarm import Swarm
from chatterfree.transport import keys
from chatterfree.transport.link import Link
from chatterfree.transport.session import TransportError, free_tcp_endpoint, open_session
from support.swarm import inproc_hash

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def _ca(d: Path, name: str) -> None:
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2", "-subj", f"/CN={name}",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)


def _leaf(d: Path, name: str, ca: str, san: str) -> None:
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}", cwd=d)
    (d / f"{name}.ext").write_text("basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n"
                                   f"extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName={san}\n")
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
             "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext", cwd=d)


def _config(path: Path, tls: dict) -> str:
    path.write_text(json.dumps({"transport": {"link": {"tls": tls}}}, indent=2))
    return str(path)


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> dict[str, str]:
    d = tmp_path_factory.mktemp("pki")
    _ca(d, "ca")
    _ca(d, "rogue-ca")
    _leaf(d, "server", "ca", "IP:127.0.0.1,DNS:localhost,DNS:orchestrator")
    _leaf(d, "client", "ca", "DNS:client")
    _leaf(d, "rogue", "rogue-ca", "DNS:client")
    ca = str(d / "ca.pem")
    server = {"listen_private_key": str(d / "server.key"), "listen_certificate": str(d / "server.pem"), "enable_mtls": True}
    return {
        # one file for every process: the router uses the listen_* pair, clients the connect_* pair
        "good": _config(d / "mtls.json5", {"root_ca_certificate": ca, **server, "connect_private_key": str(d / "client.key"),
                                           "connect_certificate": str(d / "client.pem")}),
        "rogue": _config(d / "rogue.json5", {"root_ca_certificate": ca, "connect_private_key": str(d / "rogue.key"),
                                             "connect_certificate": str(d / "rogue.pem")}),
        "no_cert": _config(d / "nocert.json5", {"root_ca_certificate": ca}),
        "no_mtls": _config(d / "server-only.json5", {"root_ca_certificate": ca, **server, "enable_mtls": False}),
    }


def tls_endpoint() -> str:
    return "tls/" + free_tcp_endpoint().split("/", 1)[1]


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_swarm_over_mtls_matches_inproc(tmp_path, pki, short_scenario):
    sc = short_scenario(duration=5.0)
    expected = inproc_hash(sc, tmp_path)
    ep = tls_endpoint()
    swarm = Swarm(tmp_path)
    try:
        swarm.start(plan(str(sc), 4, run="tls-t1", connect=ep, listen=ep, out=str(tmp_path / "out"), startup_timeout=60,
                         zenoh_config=pki["good"], figures=False))
        codes = swarm.wait(120)
    finally:
        swarm.kill()
    logs = swarm.logs()
    assert all(c == 0 for c in codes.values()), (codes, logs)
    assert f"as router on {ep}" in logs["orchestrator"]
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["completed"] and summary["log_matches_world"]
    assert summary["trajectory_sha256"] == expected


@contextmanager
def router(config: str, run: str, served: bytes) -> Iterator[str]:
    """A TLS router with ``config`` on a free port, serving ``served`` as the run's scenario; its endpoint."""
    ep = tls_endpoint()
    link = Link(open_session(mode="router", listen=[ep], config_file=config), run)
    try:
        link.serve(keys.scenario(run), lambda: served)
        yield ep
    finally:
        link.close()


def query(ep: str, config: str, run: str) -> bytes | None:
    """What a client with ``config`` gets from the router's scenario queryable."""
    with Link(open_session(mode="client", connect=[ep], config_file=config, open_timeout=5), run) as c:
        return c.query(keys.scenario(run), 5.0)


@pytest.mark.integration
@pytest.mark.timeout(90)
def test_router_refuses_clients_without_the_ca_signed_certificate(pki):
    with router(pki["good"], "tls-t2", b"secret") as ep:
        # control: the right certificate connects and gets the reply, so refusals below are the CA's doing
        assert query(ep, pki["good"], "tls-t2") == b"secret"
        for label in ("rogue", "no_cert"):
            t0 = time.monotonic()
            with pytest.raises(TransportError, match="Unable to connect to any of"):
                open_session(mode="client", connect=[ep], config_file=pki[label], open_timeout=2)
            assert time.monotonic() - t0 < 30, label  # bounded by open_timeout, not by zenoh's own retries
        with pytest.raises(TransportError):  # no TLS config at all: the server's CA is not trusted either
            open_session(mode="client", connect=[ep], open_timeout=2)
        with pytest.raises(TransportError):  # plain TCP to the TLS port
            open_session(mode="client", connect=["tcp/" + ep.split("/", 1)[1]], open_timeout=2)


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_without_mtls_the_same_certless_client_would_get_in(pki):
    """Control for the test above: the refusal comes from enable_mtls, not from a broken setup."""
    with router(pki["no_mtls"], "tls-t3", b"open") as ep:
        assert query(ep, pki["no_cert"], "tls-t3") == b"open"
