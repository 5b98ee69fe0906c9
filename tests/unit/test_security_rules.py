"""The permission set of a secure run, derived from KEY_TABLE, and the credentials that carry it.

No processes here: the rules are data, the certificates are checked with ``cryptography``'s own
verification, and the compose document is plain data. What the router does with the rules is
tested with real sessions in tests/integration/test_security.py.
"""

from __future__ import annotations

import json

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from chatterfree.orchestrator.cli import main
from chatterfree.orchestrator.launch.compose import CREDENTIALS_DIR, compose_document
from chatterfree.orchestrator.launch.plan import plan
from chatterfree.orchestrator.launch.security import (
    Identity,
    access_control,
    check_identity,
    check_listen,
    grants,
    identities,
    write_credentials,
)
from chatterfree.runtime.exits import UsageError
from chatterfree.transport import keys
from chatterfree.transport.session import SecureIdentity, build_config, is_loopback_endpoint

RUN = "r1"
P = f"chatterfree/{RUN}/"


def _allowed(who: Identity, flow: str, message: str) -> set[str]:
    return {e for f, msgs, exprs in grants(RUN, who) if f == flow and message in msgs for e in exprs}


def test_follower_i_puts_only_its_own_control_and_report():
    for i in (1, 3):
        f = Identity("follower", i)
        assert _allowed(f, "ingress", "put") == {P + f"control/{i}", P + f"report/follower/{i}"}
        assert _allowed(f, "ingress", "liveliness_token") == {P + f"alive/follower/{i}/*"}
        assert _allowed(f, "ingress", "declare_queryable") == set()
        # it reads what the table says it reads, and watches its own key
        assert {P + "clock", P + "done", P + "scenario"} <= _allowed(f, "ingress", "declare_subscriber") | _allowed(
            f, "ingress", "query")
        assert P + f"control/{i}" in _allowed(f, "ingress", "declare_subscriber")


def test_world_leader_operator_orchestrator_write_sets():
    assert _allowed(Identity("world", 0), "ingress", "put") == {
        P + k for k in ("clock", "applied", "event", "done", "state/*", "report/world/0")}
    assert _allowed(Identity("leader", 0), "ingress", "put") == {P + "leader", P + "report/leader/0"}
    assert _allowed(Identity("record", 0), "ingress", "put") == {P + "report/record/0"}
    assert _allowed(Identity("operator", 0), "ingress", "put") == {P + "inject"}
    every = identities(4)
    assert [w.cn for w in every if P + "inject" in _allowed(w, "ingress", "put")] == ["operator"]
    assert [w.cn for w in every if _allowed(w, "ingress", "declare_queryable")] == ["orchestrator"]
    assert [w.cn for w in every if _allowed(w, "ingress", "reply") - {P + "scenario"} or _allowed(w, "ingress", "reply")] == [
        "orchestrator"]


def test_viewer_reads_everything_and_writes_only_its_token():
    """The viewer's token tells a world started with it (``--await viewer``) that it is ready."""
    v = Identity("viewer", 0)
    assert _allowed(v, "ingress", "declare_subscriber") == {P + "**"}
    assert _allowed(v, "egress", "put") == {P + "**"}
    for msg in ("put", "delete", "declare_queryable", "reply"):
        assert _allowed(v, "ingress", msg) == set(), msg
    assert _allowed(v, "ingress", "liveliness_token") == {P + "alive/viewer/0/*"}


def test_every_key_of_the_table_has_its_publisher_and_readers_in_the_rules():
    every = identities(3)
    for spec in keys.KEY_TABLE:
        if spec.access != "sample":
            continue
        key = P + spec.pattern.replace("{i}", "2").replace("{role}", "world").replace("{id}", "0")
        writers = [w.cn for w in every if any(_matches(e, key) for e in _allowed(w, "ingress", "put"))]
        expected = {"follower": ["follower-2"], "any": ["world"]}.get(spec.publisher, [spec.publisher])
        assert writers == expected, spec.pattern
        for w in every:
            if w.role in spec.readers:
                assert any(_matches(e, key) for e in _allowed(w, "egress", "put")), (spec.pattern, w.cn)


def _matches(expr: str, key: str) -> bool:
    """Key-expression inclusion for the chunk wildcards the rules use (* and a trailing **)."""
    e, k = expr.split("/"), key.split("/")
    if e[-1] == "**":
        return k[:len(e) - 1] == e[:-1] or all(a in ("*", b) for a, b in zip(e[:-1], k))
    return len(e) == len(k) and all(a in ("*", b) for a, b in zip(e, k))


def test_access_control_section_is_default_deny_and_zenoh_accepts_it(tmp_path):
    acl = access_control(RUN, 3)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert [s["cert_common_names"] for s in acl["subjects"]] == [[w.cn] for w in identities(3)]
    assert all(r["permission"] == "allow" for r in acl["rules"])
    assert len({r["id"] for r in acl["rules"]}) == len(acl["rules"])
    creds = write_credentials(tmp_path / "c", run=RUN, n=3, scenario="t")
    router = SecureIdentity.from_dir(creds.dir("orchestrator"))
    assert router.access_control == acl
    cfg = build_config(mode="router", listen=["tls/127.0.0.1:7447"], secure=router)
    loaded = json.loads(cfg.get_json("access_control"))  # zenoh fills the fields we leave out with null
    assert loaded["default_permission"] == "deny" and len(loaded["rules"]) == len(acl["rules"])
    assert [s["cert_common_names"] for s in loaded["subjects"]] == [s["cert_common_names"] for s in acl["subjects"]]
    assert json.loads(cfg.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(cfg.get_json("transport/link/tls/enable_mtls")) is True


def test_certificates_name_each_instance_and_chain_to_the_run_ca(tmp_path):
    creds = write_credentials(tmp_path / "c", run=RUN, n=2, scenario="t", hosts=["10.0.0.7", "router.example"])
    ca = x509.load_pem_x509_certificate((creds.root / "ca.pem").read_bytes())
    assert not list(creds.root.glob("*key*"))  # the CA's private key is not kept
    cns = sorted(p.name for p in creds.root.iterdir() if p.is_dir())
    assert cns == sorted(["orchestrator", "record", "world", "leader", "follower-1", "follower-2", "operator", "viewer", "ros2"])
    for cn in cns:
        cert = x509.load_pem_x509_certificate((creds.dir(cn) / "cert.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == cn
        cert.verify_directly_issued_by(ca)
        usages = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        # only the two processes that can be the router may authenticate as a server
        assert (ExtendedKeyUsageOID.SERVER_AUTH in usages) == (cn in ("orchestrator", "world"))
        assert ExtendedKeyUsageOID.CLIENT_AUTH in usages
        info = json.loads((creds.dir(cn) / "identity.json").read_text())
        assert info["cn"] == cn and info["run"] == RUN and info["robots"] == 2
    san = x509.load_pem_x509_certificate((creds.dir("orchestrator") / "cert.pem").read_bytes()).extensions \
        .get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"orchestrator", "localhost", "router.example"} <= set(san.get_values_for_type(x509.DNSName))
    assert {"127.0.0.1", "10.0.0.7"} <= {str(a) for a in san.get_values_for_type(x509.IPAddress)}
    client_cfg = json.loads((creds.dir("follower-1") / "zenoh.json5").read_text())
    assert client_cfg["transport"]["link"]["tls"]["connect_certificate"].endswith("follower-1/cert.pem")


def test_a_second_set_of_credentials_is_a_new_ca(tmp_path):
    a = write_credentials(tmp_path / "a", run=RUN, n=1, scenario="t")
    b = write_credentials(tmp_path / "b", run=RUN, n=1, scenario="t")
    assert (a.root / "ca.pem").read_bytes() != (b.root / "ca.pem").read_bytes()
    assert (a.dir("world") / "key.pem").read_bytes() != (b.dir("world") / "key.pem").read_bytes()


def test_identity_checks_name_the_mismatch(tmp_path):
    creds = write_credentials(tmp_path / "c", run=RUN, n=2, scenario="t")
    with pytest.raises(UsageError, match="for run 'r1', not 'other'"):
        check_identity(str(creds.dir("world")), run="other")
    with pytest.raises(UsageError, match="identity of 'follower-1', not of 'operator'"):
        check_identity(str(creds.dir("follower-1")), run=RUN, cn="operator")
    with pytest.raises(UsageError, match="for 2 followers, the scenario has 4"):
        check_identity(str(creds.dir("orchestrator")), run=RUN, robots=4)
    with pytest.raises(UsageError, match="no key.pem"):
        (creds.dir("leader") / "key.pem").unlink()
        check_identity(str(creds.dir("leader")), run=RUN)


def test_listening_beyond_loopback_needs_secure_or_insecure(capsys):
    assert is_loopback_endpoint("tcp/127.0.0.1:7447") and is_loopback_endpoint("tls/[::1]:7447")
    assert not is_loopback_endpoint("tcp/0.0.0.0:7447") and not is_loopback_endpoint("tcp/10.0.0.1:7447")
    check_listen("serve", ["tcp/127.0.0.1:7447"], secure=False, insecure=False)
    with pytest.raises(UsageError, match="needs --secure DIR"):
        check_listen("serve", ["tcp/0.0.0.0:7447"], secure=False, insecure=False)
    check_listen("serve", ["tcp/0.0.0.0:7447"], secure=False, insecure=True)
    assert "warning: listening on tcp/0.0.0.0:7447 without TLS" in capsys.readouterr().err
    check_listen("serve", ["tls/0.0.0.0:7447"], secure=True, insecure=False)


def test_cli_refuses_plain_exposed_listen_and_plain_endpoints_with_secure(tmp_path, capsys):
    assert main(["serve", "paper", "--run", "x", "--listen", "tcp/0.0.0.0:7447"]) == 2
    assert "needs --secure DIR" in capsys.readouterr().err
    assert main(["world", "--run", "x", "--listen", "tcp/10.1.2.3:7447"]) == 2
    creds = write_credentials(tmp_path / "c", run="x", n=4, scenario="t")
    assert main(["follower", "--run", "x", "--connect", "tcp/127.0.0.1:7447", "--id", "1",
                 "--secure", str(creds.dir("follower-1"))]) == 2
    assert "needs tls/ endpoints" in capsys.readouterr().err
    assert main(["follower", "--run", "x", "--connect", "tls/127.0.0.1:7447", "--id", "2",
                 "--secure", str(creds.dir("follower-1"))]) == 2
    assert "not of 'follower-2'" in capsys.readouterr().err
    assert main(["run", "paper", "--listen", "tcp/0.0.0.0:7447", "--out", str(tmp_path / "o")]) == 2


def test_plan_gives_each_process_its_own_credentials():
    services = plan("paper", 3, run="r", connect="tls/h:1", listen="tls/0.0.0.0:1", out="/o", secure="/creds")
    for svc in services:
        argv = list(svc.argv)
        assert argv.count("--secure") == 1 and argv[argv.index("--secure") + 1] == f"/creds/{svc.cn}"
    assert [s.cn for s in services] == ["orchestrator", "record", "world", "leader", "follower-1", "follower-2", "follower-3"]
    insecure = plan("paper", 1, run="r", connect="tcp/h:1", listen="tcp/0.0.0.0:1", out="/o", insecure=True)
    assert [s.name for s in insecure if "--insecure" in s.argv] == ["orchestrator"]


def test_compose_mounts_only_each_services_own_credentials():
    doc = compose_document("paper")
    for name, svc in doc["services"].items():
        cn = {"recorder": "record"}.get(name, name)
        mounts = [v for v in svc.get("volumes", []) if CREDENTIALS_DIR in v]
        assert mounts == [f"${{CHATTERFREE_CERTS:-./certs}}/{cn}:{CREDENTIALS_DIR}/{cn}:ro"], name
        cmd = svc["command"]
        assert cmd[cmd.index("--secure") + 1] == f"{CREDENTIALS_DIR}/{cn}"
        assert not any(a.startswith("${CHATTERFREE_CONNECT:-tcp/") or a.startswith("${CHATTERFREE_LISTEN:-tcp/") for a in cmd)
    plain = compose_document("paper", secure=False)
    assert not any(CREDENTIALS_DIR in v for s in plain["services"].values() for v in s.get("volumes", []))
    assert "--insecure" in plain["services"]["orchestrator"]["command"]
