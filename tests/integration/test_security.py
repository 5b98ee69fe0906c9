"""Secure runs with real certificates over TCP+TLS: identities, access control, secure defaults.

Each swarm is the plan of ``chatterfree serve`` (the router) with every process started with its
own ``--secure`` directory; the test's own clients connect with one identity each. What a
client may do is decided by the router's access-control rules only: the assertions look at what
other clients and the run's processes received, not at anything the attacker was told.
"""

from __future__ import annotations

import json
import os
import stat
import threading
import time
from pathlib import Path

import pytest
import zenoh

from chatterfree.orchestrator.launch.harness import run_cosim
from chatterfree.orchestrator.launch.plan import plan
from chatterfree.orchestrator.launch.security import write_credentials
from chatterfree.orchestrator.launch.swarm import Swarm
from chatterfree.transport import keys, wire
from chatterfree.transport.session import SecureIdentity, TransportError, open_session
from support.secure import client, credentials, tls_endpoint
from support.swarm import inproc_hash, run_cli

pytestmark = pytest.mark.integration

ROBOTS = 4  # the paper's followers


def _secure_swarm(scenario: Path, run: str, tmp_path: Path) -> tuple[str, Path, list, Swarm]:
    """The endpoint, the credentials, the plan of ``chatterfree serve`` with every process's own
    ``--secure`` directory, and the swarm (not started) of one secure run."""
    ep = tls_endpoint()
    creds = credentials(tmp_path / "creds", run, ROBOTS)
    services = plan(str(scenario), ROBOTS, run=run, connect=ep, listen=ep, out=str(tmp_path / "out"), startup_timeout=60,
                    figures=False, secure=str(creds))
    return ep, creds, services, Swarm(tmp_path)


class Collector:
    """A raw subscriber of one session that keeps (key, payload) of every sample from elsewhere."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self.lock = threading.Lock()
        self.samples: list[tuple[str, bytes]] = []
        self.sub = session.declare_subscriber(key_expr, self._on, allowed_origin=zenoh.Locality.REMOTE)

    def _on(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def topics(self, run: str) -> set[str]:
        with self.lock:
            return {keys.strip_prefix(run, k) for k, _p in self.samples}

    def payloads(self) -> set[bytes]:
        with self.lock:
            return {p for _k, p in self.samples}

    def wait(self, pred, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                if pred(list(self.samples)):
                    return True
            time.sleep(0.02)
        return False


def _clock_k(samples: list[tuple[str, bytes]], run: str) -> int:
    ks = [wire.decode(p, wire.Clock).k for k, p in samples if k == keys.clock(run)]
    return max(ks, default=-1)


@pytest.mark.timeout(300)
def test_secure_run_gives_the_insecure_and_inproc_hash(tmp_path, short_scenario):
    sc = short_scenario(duration=3.0)
    plain = run_cosim(sc, tmp_path / "plain", "--quiet", "--no-figures", timeout=200)
    secure = run_cosim(sc, tmp_path / "secure", "--secure", "--quiet", "--no-figures", timeout=200)
    assert plain.exit_code == 0, plain.stdout + plain.stderr
    assert secure.exit_code == 0, secure.stdout + secure.stderr
    s_plain, s_secure = plain.summary, secure.summary
    assert s_plain is not None and s_secure is not None
    assert "security" not in s_plain
    assert s_secure["security"]["mode"] == "mtls+acl"
    assert s_secure["endpoint"].startswith("tls/127.0.0.1:")
    assert s_secure["trajectory_sha256"] == s_plain["trajectory_sha256"] == inproc_hash(sc, tmp_path)
    assert s_secure["missed_controls"]["count"] == 0 and s_secure["intrusions"] == []
    # the run's credentials: certificates kept as a record, every private key gone with the run
    creds = Path(s_secure["security"]["credentials"])
    assert (creds / "follower-3" / "cert.pem").is_file() and list(creds.glob("*/key.pem")) == []
    assert "fresh credentials in" in secure.stdout


@pytest.mark.timeout(300)
def test_impostor_with_follower_2_certificate_and_a_viewer(tmp_path, short_scenario):
    """follower-2's certificate used to forge control/3, clock and done: the router drops all three;
    a viewer reads every key and nothing it publishes, serves or declares reaches anyone."""
    sc = short_scenario(duration=20.0)
    expected = inproc_hash(sc, tmp_path)
    run = "sec-impostor"
    ep, creds, services, swarm = _secure_swarm(sc, run, tmp_path)
    links = []
    try:
        swarm.spawn(services[0])  # serve: the router
        watcher = client(ep, run, creds / "viewer", open_timeout=30)
        links.append(watcher)
        seen = Collector(watcher.session, keys.all_keys(run))
        forger = client(ep, run, creds / "viewer")
        links.append(forger)
        impostor = client(ep, run, creds / "follower-2")
        links.append(impostor)
        clocks = Collector(impostor.session, keys.clock(run))
        # the viewer tries everything a writer could do, before and during the run
        marker = b"forged-by-viewer"
        for topic in ("clock", "applied", "event", "done", "state/1", "control/1", "leader", "inject", "report/world/0",
                      "report/viewer/0"):
            forger.put(f"{keys.prefix(run)}/{topic}", marker + topic.encode())
        forger.serve(keys.scenario(run), lambda: marker)
        forger.declare_token(keys.alive(run, "follower", 1, forger.zid))
        assert watcher.query(keys.scenario(run), 10.0) not in (None, marker)  # the orchestrator's own answer
        swarm.start(services[1:])
        assert clocks.wait(lambda s: _clock_k(s, run) >= 10, 120), swarm.logs()
        forged: list[bytes] = []
        for _round in range(5):
            with clocks.lock:
                last = max((wire.decode(p, wire.Clock) for _k, p in clocks.samples), key=lambda c: c.k)
            msgs = [(keys.control(run, 3), wire.control(last.k, 3, [5.0, 2.0])),
                    (keys.clock(run), wire.clock(last.k + 1, last.t + 0.01, last.edges_up, last.pins_up, last.alive,
                                                 [(x + 1.0, y, th) for x, y, th in last.poses], last.leader, last.u0)),
                    (keys.done(run), wire.done(last.k, "0" * 64, "completed", last.poses, last.leader))]
            for key, msg in msgs:
                impostor.send(key, msg)
                forged.append(wire.encode(msg))
            clocks.wait(lambda s, k=last.k: _clock_k(s, run) > k, 30)
        codes = swarm.wait(200)
    finally:
        swarm.kill()
        for link in links:
            link.close()
    logs = swarm.logs()
    assert all(c == 0 for c in codes.values()), (codes, logs)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["completed"] and summary["trajectory_sha256"] == expected
    assert summary["intrusions"] == [] and summary["missed_controls"]["count"] == 0
    assert f"trajectory sha256 {expected}" in logs["orchestrator"]
    # the viewer read every kind of key of the run ...
    topics = seen.topics(run)
    for topic in ("clock", "applied", "done", "leader", "control/1", "control/2", "control/3", "control/4", "report/world/0"):
        assert topic in topics, (topic, sorted(topics))
    # ... and saw none of the forged messages: the router dropped them on the way in
    got = seen.payloads()
    assert not any(p.startswith(marker) for p in got)
    assert not (set(forged) & got)
    done = wire.decode([p for k, p in seen.samples if k == keys.done(run)][0], wire.Done)
    assert done.sha256 == expected and done.k > last.k  # the attack ran while the run did


@pytest.mark.timeout(200)
def test_no_certificate_or_another_ca_cannot_connect(tmp_path):
    run, ep = "sec-refuse", tls_endpoint()
    creds = credentials(tmp_path / "creds", run, 2)
    other = credentials(tmp_path / "other", run, 2)  # same names, another CA
    router = open_session(mode="router", listen=[ep], secure=SecureIdentity.from_dir(creds / "orchestrator"))
    try:
        orch = client(ep, run, creds / "orchestrator")
        orch.serve(keys.scenario(run), lambda: b"the-config")
        try:
            # control: the run's own certificate gets in and is answered
            with client(ep, run, creds / "follower-1") as ok:
                assert ok.query(keys.scenario(run), 10.0) == b"the-config"
            with pytest.raises(TransportError, match="Unable to connect"):
                client(ep, run, other / "follower-1", open_timeout=3)
            ca_only = tmp_path / "ca-only.json5"
            ca_only.write_text(json.dumps({"transport": {"link": {"tls": {"root_ca_certificate": str(creds / "ca.pem")}}}}))
            with pytest.raises(TransportError, match="Unable to connect"):
                open_session(mode="client", connect=[ep], config_file=str(ca_only), open_timeout=3)
            with pytest.raises(TransportError):  # no TLS settings at all
                open_session(mode="client", connect=[ep], open_timeout=3)
            with pytest.raises(TransportError):  # plain TCP to the TLS port
                open_session(mode="client", connect=["tcp/" + ep.split("/", 1)[1]], open_timeout=3)
        finally:
            orch.close()
    finally:
        router.close()
    # the router is authenticated too: a follower's certificate cannot act as one (no server
    # usage), and the router's own certificate is refused at an address it does not name
    with_follower_cert = SecureIdentity.from_dir(creds / "follower-1")
    rules = SecureIdentity.from_dir(creds / "orchestrator").access_control
    fake_ep = tls_endpoint()
    fake = open_session(mode="router", listen=[fake_ep], secure=SecureIdentity(
        with_follower_cert.ca, with_follower_cert.cert, with_follower_cert.key, with_follower_cert.info, rules))
    try:
        with pytest.raises(TransportError, match="Unable to connect"):
            client(fake_ep, run, creds / "leader", open_timeout=3)
    finally:
        fake.close()
    unnamed_ep = tls_endpoint("127.0.0.2")  # loopback, but not in the certificate's names
    unnamed = open_session(mode="router", listen=[unnamed_ep], secure=SecureIdentity.from_dir(creds / "orchestrator"))
    try:
        with pytest.raises(TransportError, match="Unable to connect"):
            client(unnamed_ep, run, creds / "leader", open_timeout=3)
    finally:
        unnamed.close()


@pytest.mark.timeout(300)
def test_operator_injects_and_a_follower_certificate_cannot(tmp_path, short_scenario):
    sc = short_scenario(duration=40.0)
    run = "sec-inject"
    ep, creds, services, swarm = _secure_swarm(sc, run, tmp_path)
    links = []
    try:
        swarm.spawn(services[0])
        watcher = client(ep, run, creds / "viewer", open_timeout=30)
        links.append(watcher)
        seen = Collector(watcher.session, keys.all_keys(run))
        swarm.start(services[1:])
        assert seen.wait(lambda s: _clock_k(s, run) >= 20, 120), swarm.logs()
        follower1 = client(ep, run, creds / "follower-1")
        links.append(follower1)
        forged = wire.inject("f1forged", "isolate", robot=3, duration=1.0)
        follower1.send(keys.inject(run), forged)
        refused = run_cli(["inject", "--run", run, "--connect", ep, "--secure", str(creds / "follower-1"),
                           "isolate", "3", "--for", "1"], timeout=60)
        assert refused.returncode == 2 and "not of 'operator'" in refused.stderr, refused.stderr
        sent = run_cli(["inject", "--run", run, "--connect", ep, "--secure", str(creds / "operator"),
                        "isolate", "2", "--for", "1"], timeout=60)
        assert sent.returncode == 0, sent.stderr
        cmd_id = sent.stdout.split("(command ")[1].split(")")[0]

        def events(samples):
            return [wire.decode(p, wire.Event) for k, p in samples if k == keys.event(run)]

        assert seen.wait(lambda s: any(e.detail.get("cmd_id") == cmd_id for e in events(s)), 120), swarm.logs()
        codes = swarm.wait(250)
    finally:
        swarm.kill()
        for link in links:
            link.close()
    assert all(c == 0 for c in codes.values()), (codes, swarm.logs())
    evs = events(seen.samples)
    applied = [e for e in evs if e.type == "inject" and e.detail.get("cmd_id") == cmd_id]
    assert applied and applied[0].detail["robot"] == 2
    assert not [e for e in evs if e.detail.get("cmd_id") == "f1forged"]
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    start = applied[0].detail["from_tick"]
    assert any(u["robot"] == 2 and u["from_tick"] == start for u in summary["unreachable"]), summary["unreachable"]
    assert not [u for u in summary["unreachable"] if u["robot"] == 3 and u["from_tick"] != start]


def test_credentials_files_are_private(tmp_path):
    root = tmp_path / "creds"
    write_credentials(root, run="perm-1", n=3, scenario="test")
    dirs = [root, *[p for p in root.rglob("*") if p.is_dir()]]
    files = [p for p in root.rglob("*") if p.is_file()]
    assert len(dirs) == 1 + 3 + 7 and len(files) >= 2 + 10 * 5  # root, 3 followers, 7 other identities
    assert all(stat.S_IMODE(os.stat(d).st_mode) == 0o700 for d in dirs)
    assert all(stat.S_IMODE(os.stat(f).st_mode) == 0o600 for f in files)
    res = run_cli(["certs", "paper", "--out", str(root)], timeout=60)  # never over an existing set
    assert res.returncode == 2 and "not empty" in res.stderr


@pytest.mark.timeout(120)
def test_a_process_wakes_itself_under_access_control_and_the_wake_stays_local(tmp_path):
    """A role's thread blocked on a channel is woken by an empty sample put to its own session
    (Locality.SESSION_LOCAL) on that channel's key, here ``clock``, a key a follower may not
    publish on: the wake must still arrive, and must never reach the router."""
    run, ep = "sec-wake", tls_endpoint()
    creds = credentials(tmp_path / "creds", run, 2)
    router = open_session(mode="router", listen=[ep], secure=SecureIdentity.from_dir(creds / "orchestrator"))
    try:
        with client(ep, run, creds / "viewer") as viewer, client(ep, run, creds / "follower-1") as follower, \
                client(ep, run, creds / "world") as world:
            seen = Collector(viewer.session, keys.all_keys(run))
            follower.channel(keys.clock(run), "clock", capacity=4, ring=True)
            world.channel(keys.control(run, "*"), "control", capacity=4)
            for link, tag in ((follower, "clock"), (world, "control")):
                for _ in range(3):  # each call returns only because its own wake arrived
                    assert link.recv(tag, time.monotonic() + 0.3) is None
            world.send(keys.clock(run), wire.clock(0, 0.0, [], [], [True, True], [(0, 0, 0), (1, 0, 0)],
                                                   [0, 0, 0, 0, 0], [0, 0]))
            item = follower.recv("clock", time.monotonic() + 30)
            assert item is not None and wire.decode(item.payload, wire.Clock).k == 0
            assert seen.wait(lambda s: any(k == keys.clock(run) for k, _p in s), 30)
            assert [k for k, p in seen.samples if not p] == []  # no wake-up ever left a process
    finally:
        router.close()
