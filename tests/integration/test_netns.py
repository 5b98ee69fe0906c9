"""Several hosts, emulated: every process of a run in its own network namespace with its own address.

A bridge lives in a namespace of its own (``cfnt-br``, nothing is added to the root namespace's
network), each host namespace gets one end of a veth pair with an address in 10.99.0.0/24 and
brings up ``lo``. Each process is started with the command of its compose service
(:func:`chatterfree.orchestrator.launch.plan.plan`) under ``ip netns exec``; the orchestrator
(``chatterfree serve``, the router) listens on ``0.0.0.0:7447`` inside its own namespace and
the others connect to ``10.99.0.1:7447``. The recorder's trajectory hash must equal the inproc
engine's.

* over TCP (hosts ``cfnt-<service>``);
* in secure mode (hosts ``cfnt-<i>``): each host holds only its own credentials directory,
  every process dials ``tls/10.99.0.1:7447``, an address the router's certificate names
  (``chatterfree certs --host 10.99.0.1``), with mutual TLS and the router's access control.

Everything named ``cfnt-*`` is removed in a ``finally`` and, before starting, left-overs of a
crashed run; a lock file keeps two test sessions on this machine from sharing the names
(tests/support/netns.py).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from chatterfree.orchestrator.launch.plan import plan
from support.netns import Network, fixture, needs_netns
from support.secure import credentials
from support.swarm import inproc_hash

NET = Network("cfnt-", "10.99.0", Path("/tmp/chatterfree-test-netns.lock"))

pytestmark = [pytest.mark.integration, needs_netns]
net = fixture(NET)


@pytest.mark.timeout(240)
def test_swarm_across_namespaces_matches_inproc(tmp_path, net, short_scenario):
    sc = short_scenario(duration=5.0)
    expected = inproc_hash(sc, tmp_path)
    router_ip = net.address(0)
    services = plan(str(sc), 4, run="netns-t1", connect=f"tcp/{router_ip}:7447", listen="tcp/0.0.0.0:7447",
                    out=str(tmp_path / "out"), startup_timeout=60, figures=False, insecure=True)
    hosts = [(f"{net.prefix}{s.name}", net.address(i)) for i, s in enumerate(services)]
    assert hosts[0] == (f"{net.prefix}orchestrator", router_ip)

    def separate_hosts() -> None:
        """The namespaces really are separate hosts: the follower-1 host reaches the router's
        address, and has no route to anything but its own /24."""
        if shutil.which("ping"):
            ping = net.inside(hosts[4][0], "ping", "-c", "1", "-W", "2", router_ip, check=False)
            assert ping.returncode == 0, ping.stdout + ping.stderr
        routes = net.routes(hosts[4][0])
        assert "default" not in routes and f"{net.subnet}.0/24" in routes

    # the orchestrator first, half a second ahead: not needed (clients retry), keeps the logs tidy
    swarm, codes = net.run_swarm(hosts, services, tmp_path, 150, prepare=separate_hosts, pause_after_first=0.5)
    assert net.ours() == []
    logs = swarm.logs()
    assert all(c == 0 for c in codes.values()), (codes, logs)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["completed"] and summary["log_matches_world"]
    assert summary["trajectory_sha256"] == expected
    assert f"trajectory sha256 {expected}" in logs["orchestrator"]


@pytest.mark.timeout(300)
def test_secure_swarm_across_namespaces_matches_inproc(tmp_path, net, short_scenario):
    sc = short_scenario(duration=5.0)
    expected = inproc_hash(sc, tmp_path)
    run, router_ip = "sec-netns", net.address(0)
    creds = credentials(tmp_path / "creds", run, 4, hosts=(router_ip,))
    services = plan(str(sc), 4, run=run, connect=f"tls/{router_ip}:7447", listen="tls/0.0.0.0:7447", out=str(tmp_path / "out"),
                    startup_timeout=60, figures=False, secure=str(creds))
    hosts = [(f"{net.prefix}{i}", net.address(i)) for i in range(len(services))]
    # each host sees only its own credentials: a copy of its one directory, nothing else
    for svc, (ns, _addr) in zip(services, hosts):
        own = tmp_path / "hosts" / ns
        shutil.copytree(creds / svc.cn, own / svc.cn)
        i = svc.argv.index("--secure")
        assert svc.argv[i + 1] == f"{creds}/{svc.cn}"
    services = [type(s)(s.name, s.role, s.id, tuple(a.replace(str(creds), str(tmp_path / "hosts" / ns)) for a in s.argv))
                for s, (ns, _addr) in zip(services, hosts)]

    def own_host() -> None:  # a host of its own, nothing beyond the bridge
        routes = net.routes(hosts[4][0])
        assert "default" not in routes and f"{net.subnet}.0/24" in routes

    swarm, codes = net.run_swarm(hosts, services, tmp_path, 200, prepare=own_host)
    assert net.ours() == []
    logs = swarm.logs()
    assert all(c == 0 for c in codes.values()), (codes, logs)
    assert "mutual TLS, access control" in logs["orchestrator"]
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["completed"] and summary["trajectory_sha256"] == expected
    assert f"trajectory sha256 {expected}" in logs["orchestrator"]
