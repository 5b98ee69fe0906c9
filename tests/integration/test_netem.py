"""A real network between the robots: `paper` in real time across emulated hosts, one link impaired.

Every process of the run lives in its own network namespace (``cfdl-<service>``), joined by
veth pairs to a bridge in a namespace of its own, as in test_netns.py. The world ticks on the
wall clock (``--realtime``). Follower 2's link gets 20 ms +- 5 ms of delay each way, and the
world's report must show it: the median control age of robot 2 (clock out -> control back,
a round trip) is twice the one-way delay above the local floor, the median age of the
unimpaired robots measured in the same run, and the other robots are unaffected.

* :func:`test_netem_delay_shows_in_the_control_age` impairs the link with ``tc qdisc ... netem``
  on both ends of follower 2's veth pair; it is skipped where the kernel has no netem qdisc.
* :func:`test_relay_delay_shows_in_the_control_age` puts a user-space relay that delays each
  direction (tests/support/delayrelay.py) between follower 2 and the router instead, so the
  same measurement runs on kernels without netem.

Everything named ``cfdl-*`` is created and removed here (and left-overs of a crashed run
before starting); a lock file keeps two test sessions from sharing the names
(tests/support/netns.py).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from chatterfree.orchestrator.launch.plan import plan
from support.netns import Network, fixture, ip, needs_netns, unusable
from support.swarm import write_short_scenario

NET = Network("cfdl-", "10.97.0", Path("/tmp/chatterfree-test-netem.lock"))
ONE_WAY_MS, JITTER_MS = 20.0, 5.0
IMPAIRED = 2  # the follower whose link is impaired
TOLERANCE_MS = 6.0  # "within a few ms": |median age - (2 one-way + floor)|
DURATION_S = 8.0  # of simulated time = of wall time at speed 1


def _run(*cmd: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(cmd), capture_output=True, text=True, timeout=30, check=check)


def _netem_unusable() -> str | None:
    """Why ``tc qdisc add ... netem`` cannot run here (tried on the loopback of a scratch namespace)."""
    why = unusable()
    if why is not None:
        return why
    if shutil.which("tc") is None:
        return "iproute2's `tc` is not installed"
    probe = f"{NET.prefix}probe"
    ip("netns", "del", probe, check=False)
    try:
        ip("netns", "add", probe)
        res = NET.inside(probe, "tc", "qdisc", "add", "dev", "lo", "root", "netem", "delay", "1ms", check=False)
        if res.returncode != 0:
            return f"the kernel has no netem qdisc (CONFIG_NET_SCH_NETEM): tc says {res.stderr.strip()!r}"
    finally:
        ip("netns", "del", probe, check=False)
    return None


pytestmark = [pytest.mark.integration, needs_netns]
net = fixture(NET)


def netem(ns: str, dev: str, *, delay_ms: float, jitter_ms: float = 0.0, loss_pct: float = 0.0) -> None:
    """``tc qdisc add dev DEV root netem delay D [J] [loss L%]`` inside namespace ``ns``."""
    args = ["tc", "qdisc", "add", "dev", dev, "root", "netem", "delay", f"{delay_ms:g}ms"]
    if jitter_ms:
        args.append(f"{jitter_ms:g}ms")
    if loss_pct:
        args += ["loss", f"{loss_pct:g}%"]
    NET.inside(ns, *args)


def run_across_hosts(tmp_path: Path, net: Network, impair_with: str) -> dict:
    """`paper` (DURATION_S) in real time, one namespace per process, follower IMPAIRED's link
    impaired by ``impair_with`` ("netem" or "relay"); returns summary.json."""
    sc = write_short_scenario(tmp_path / "paper.toml", duration=DURATION_S)
    router_ip = net.address(0)
    services = plan(str(sc), 4, run="netem-t", connect=f"tcp/{router_ip}:7447", listen="tcp/0.0.0.0:7447",
                    out=str(tmp_path / "out"), startup_timeout=60, figures=False, insecure=True, realtime={"speed": 1.0})
    hosts = [(f"{net.prefix}{s.name}", net.address(i)) for i, s in enumerate(services)]
    assert services[0].name == "orchestrator" and hosts[0][1] == router_ip
    target = next(i for i, s in enumerate(services) if s.name == f"follower-{IMPAIRED}")
    if impair_with == "relay":  # follower IMPAIRED dials the relay on its own host's loopback
        argv = tuple("tcp/127.0.0.1:7447" if a == f"tcp/{router_ip}:7447" else a for a in services[target].argv)
        services[target] = type(services[target])(services[target].name, services[target].role, services[target].id, argv)
    relay: list[subprocess.Popen[bytes]] = []

    def impair() -> None:
        ns = hosts[target][0]
        if impair_with == "netem":  # both directions: the host's egress and the bridge's egress towards it
            netem(ns, "eth0", delay_ms=ONE_WAY_MS, jitter_ms=JITTER_MS)
            netem(net.bridge, f"{net.prefix}b{target}", delay_ms=ONE_WAY_MS, jitter_ms=JITTER_MS)
            shown = net.inside(ns, "tc", "qdisc", "show", "dev", "eth0").stdout
            assert "netem" in shown and f"delay {ONE_WAY_MS:g}ms" in shown.replace(".0ms", "ms"), shown
        else:
            support = str(Path(__file__).resolve().parents[1])
            relay.append(subprocess.Popen([*net.exec(ns), sys.executable, "-m", "support.delayrelay", "--listen",
                                           "127.0.0.1:7447", "--to", f"{router_ip}:7447", "--delay-ms", f"{ONE_WAY_MS:g}",
                                           "--jitter-ms", f"{JITTER_MS:g}", "--seconds", "200"],
                                          env={**os.environ, "PYTHONPATH": support}, stdout=subprocess.DEVNULL,
                                          stderr=open(tmp_path / "relay.log", "wb")))

    try:
        swarm, codes = net.run_swarm(hosts, services, tmp_path, 180, prepare=impair)
    finally:
        for p in relay:
            p.kill()
            p.wait(10)
    assert net.ours() == []
    assert "netem" not in _run("tc", "qdisc", "show", check=False).stdout  # nothing was ever added outside the namespaces
    logs = swarm.logs()
    assert all(c == 0 for c in codes.values()), (codes, logs)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["completed"], summary.get("end_reason")
    return summary


def check_ages(summary: dict) -> tuple[float, dict[int, float]]:
    """The impaired robot's median control age is 2 x one-way + the floor; the others' is the floor."""
    per_robot = {r["robot"]: r for r in summary["realtime"]["per_robot"]}
    medians = {i: r["control_age"]["median_ms"] for i, r in per_robot.items()}
    others = [m for i, m in medians.items() if i != IMPAIRED]
    floor = sorted(others)[len(others) // 2]
    expected = 2 * ONE_WAY_MS + floor
    assert abs(medians[IMPAIRED] - expected) <= TOLERANCE_MS, (medians, expected)
    assert max(others) - min(others) <= TOLERANCE_MS and max(others) < ONE_WAY_MS, medians  # the others are unaffected
    impaired = per_robot[IMPAIRED]["applied"]
    assert impaired["late"] > impaired["on_time"], impaired  # a 40 ms round trip misses every 10 ms tick
    assert per_robot[IMPAIRED]["late_arrivals"] > summary["ticks"] // 2
    assert not summary["faults"], summary["faults"]  # a robot that lags is not dead
    return floor, medians


@pytest.mark.timeout(300)
@pytest.mark.skipif(_netem_unusable() is not None, reason=str(_netem_unusable()))
def test_netem_delay_shows_in_the_control_age(tmp_path, net):
    summary = run_across_hosts(tmp_path, net, "netem")
    floor, medians = check_ages(summary)
    print(f"netem {ONE_WAY_MS:g} ms +- {JITTER_MS:g} ms on follower {IMPAIRED}: median control age {medians}, floor {floor:.2f} ms, "
          f"final formation error {summary['final_formation_error']:.3g} m")


@pytest.mark.timeout(300)
def test_relay_delay_shows_in_the_control_age(tmp_path, net):
    summary = run_across_hosts(tmp_path, net, "relay")
    floor, medians = check_ages(summary)
    print(f"relay {ONE_WAY_MS:g} ms +- {JITTER_MS:g} ms on follower {IMPAIRED}: median control age {medians}, floor {floor:.2f} ms, "
          f"final formation error {summary['final_formation_error']:.3g} m")
