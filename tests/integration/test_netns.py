"""Several hosts, emulated: every process of a run in its own network namespace with its own address.

A bridge lives in a namespace of its own (``cfnt-br``, nothing is added to the root namespace's
network), each host namespace ``cfnt-<service>`` gets one end of a veth pair with an address in
10.99.0.0/24 and brings up ``lo``.  Each process is started with the command of its compose
service (:func:`chatterfree.orchestrator.launch.plan.plan`) under ``ip netns exec``;
the orchestrator (``chatterfree serve``, the router) listens on ``tcp/0.0.0.0:7447`` inside its
own namespace and the others connect to ``tcp/10.99.0.1:7447``.  The recorder's trajectory hash
must equal the inproc engine's.

Everything named ``cfnt-*`` is removed in a ``finally`` and, before starting, left-overs of a
crashed run; a lock file keeps two test sessions on this machine from sharing the names
(tests/support/netns.py).
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pytest

from chatterfree.orchestrator.launch.plan import plan
from chatterfree.orchestrator.launch.swarm import Swarm
from support.netns import Network, unusable
from support.swarm import inproc_hash

NET = Network("cfnt-", "10.99.0", Path("/tmp/chatterfree-test-netns.lock"))

pytestmark = [pytest.mark.integration, pytest.mark.skipif(unusable() is not None, reason=str(unusable()))]


@pytest.fixture
def net():
    with NET.session() as network:
        yield network


@pytest.mark.timeout(240)
def test_swarm_across_namespaces_matches_inproc(tmp_path, net, short_scenario):
    sc = short_scenario(duration=5.0)
    expected = inproc_hash(sc, tmp_path)
    router_ip = net.address(0)
    services = plan(str(sc), 4, run="netns-t1", connect=f"tcp/{router_ip}:7447", listen="tcp/0.0.0.0:7447",
                    out=str(tmp_path / "out"), startup_timeout=60, figures=False, insecure=True)
    hosts = [(f"{net.prefix}{s.name}", net.address(i)) for i, s in enumerate(services)]
    assert hosts[0] == (f"{net.prefix}orchestrator", router_ip)
    swarm = Swarm(tmp_path)
    try:
        net.build(hosts)
        # the namespaces really are separate hosts: the follower-1 host reaches the router's address,
        # and has no route to anything but its own /24
        if shutil.which("ping"):
            ping = net.run(hosts[4][0], "ping", "-c", "1", "-W", "2", router_ip, check=False)
            assert ping.returncode == 0, ping.stdout + ping.stderr
        routes = net.routes(hosts[4][0])
        assert "default" not in routes and f"{net.subnet}.0/24" in routes
        for svc, (ns, _addr) in zip(services, hosts):
            swarm.spawn(svc, prefix=net.exec(ns))
            if svc.name == "orchestrator":
                time.sleep(0.5)  # not needed (clients retry), keeps the logs tidy
        codes = swarm.wait(150)
    finally:
        swarm.kill()
        net.cleanup()
    assert net.ours() == []
    logs = swarm.logs()
    assert all(c == 0 for c in codes.values()), (codes, logs)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["completed"] and summary["log_matches_world"]
    assert summary["trajectory_sha256"] == expected
    assert f"trajectory sha256 {expected}" in logs["orchestrator"]
