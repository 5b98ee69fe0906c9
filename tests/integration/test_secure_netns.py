"""Several hosts, emulated, in secure mode: every process of a run in its own network namespace,
each with only its own credentials directory, mutual TLS to the router and its access control.

A bridge lives in a namespace of its own (nothing is added to the root namespace's network);
each host namespace ``cfsec-<i>`` gets one end of a veth pair with an address in 10.98.0.0/24.
The orchestrator (``chatterfree serve``, the router) listens on ``tls/0.0.0.0:7447`` in its own
namespace; the others dial ``tls/10.98.0.1:7447``, an address the router's certificate names
(``chatterfree certs --host 10.98.0.1``). The recorder's trajectory hash must equal the inproc
engine's. Every ``cfsec-*`` namespace and link is removed in a ``finally`` (and left-overs of a
crashed run before starting); a lock file keeps two test sessions from sharing the names.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from chatterfree.orchestrator.launch.plan import plan
from chatterfree.orchestrator.launch.swarm import Swarm
from support.netns import Network, unusable
from support.secure import credentials
from support.swarm import inproc_hash

NET = Network("cfsec-", "10.98.0", Path("/tmp/chatterfree-test-secure-netns.lock"))

pytestmark = [pytest.mark.integration, pytest.mark.skipif(unusable() is not None, reason=str(unusable()))]


@pytest.fixture
def net():
    with NET.session() as network:
        yield network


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
    swarm = Swarm(tmp_path)
    try:
        net.build(hosts)
        routes = net.routes(hosts[4][0])
        assert "default" not in routes and f"{net.subnet}.0/24" in routes  # a host of its own, nothing beyond the bridge
        for svc, (ns, _addr) in zip(services, hosts):
            swarm.spawn(svc, prefix=net.exec(ns))
        codes = swarm.wait(200)
    finally:
        swarm.kill()
        net.cleanup()
    assert net.ours() == []
    logs = swarm.logs()
    assert all(c == 0 for c in codes.values()), (codes, logs)
    assert "mutual TLS, access control" in logs["orchestrator"]
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["completed"] and summary["trajectory_sha256"] == expected
    assert f"trajectory sha256 {expected}" in logs["orchestrator"]
