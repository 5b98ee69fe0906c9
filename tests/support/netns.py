"""Emulated hosts for the multi-host tests: one network namespace per host, all on one bridge.

A :class:`Network` owns every name that starts with its prefix: the bridge lives in a namespace
of its own (``<prefix>br``; nothing is added to the root namespace's network), and each host
namespace gets one end of a veth pair (``eth0`` inside, ``<prefix>b<idx>`` on the bridge) with
an address in ``<subnet>.0/24``, and ``lo`` up. :meth:`Network.session` takes a lock file (so
that two test sessions on this machine never share the names), removes the left-overs of a
crashed run first, and everything it made at the end.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from chatterfree.orchestrator.launch.plan import Service
from chatterfree.orchestrator.launch.swarm import Swarm


def unusable() -> str | None:
    """Why network namespaces cannot be made here, or None."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "iproute2 (`ip`) is not installed"
    res = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=30)
    return None if res.returncode == 0 else f"`ip netns` is unavailable: {res.stderr.strip()}"


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=check)


class Network:
    def __init__(self, prefix: str, subnet: str, lock: Path) -> None:
        self.prefix, self.subnet, self.lock = prefix, subnet, lock
        self.bridge = f"{prefix}br"

    def address(self, host: int) -> str:
        """The address of host ``host`` (0-based): ``<subnet>.<host + 1>``."""
        return f"{self.subnet}.{host + 1}"

    @staticmethod
    def exec(ns: str) -> list[str]:
        """The command prefix that runs a command inside namespace ``ns``."""
        return ["ip", "netns", "exec", ns]

    def ours(self) -> list[str]:
        """The namespaces of this network that exist now."""
        lines = ip("netns", "list", check=False).stdout.splitlines()
        return [ln.split()[0] for ln in lines if ln.strip() and ln.split()[0].startswith(self.prefix)]

    def cleanup(self) -> None:
        """Delete every namespace and root-namespace link of this network."""
        for ns in self.ours():
            ip("netns", "del", ns, check=False)  # takes its veth ends, their peers and their qdiscs with it
        for line in ip("-o", "link", "show", check=False).stdout.splitlines():
            parts = line.split(":")
            if len(parts) > 1 and parts[1].strip().split("@")[0].startswith(self.prefix):
                ip("link", "del", parts[1].strip().split("@")[0], check=False)

    def build(self, hosts: list[tuple[str, str]]) -> None:
        """``hosts``: [(namespace, address)]; host idx's veth is eth0 in it and ``<prefix>b<idx>`` on the bridge."""
        ip("netns", "add", self.bridge)
        self.inside(self.bridge, "ip", "link", "set", "lo", "up")
        self.inside(self.bridge, "ip", "link", "add", "br0", "type", "bridge")
        self.inside(self.bridge, "ip", "link", "set", "br0", "up")
        for idx, (ns, addr) in enumerate(hosts):
            host_end, bridge_end = f"{self.prefix}h{idx}", f"{self.prefix}b{idx}"
            ip("netns", "add", ns)
            ip("link", "add", host_end, "type", "veth", "peer", "name", bridge_end)
            ip("link", "set", host_end, "netns", ns)
            ip("link", "set", bridge_end, "netns", self.bridge)
            self.inside(self.bridge, "ip", "link", "set", bridge_end, "master", "br0")
            self.inside(self.bridge, "ip", "link", "set", bridge_end, "up")
            self.inside(ns, "ip", "link", "set", "lo", "up")
            self.inside(ns, "ip", "link", "set", host_end, "name", "eth0")
            self.inside(ns, "ip", "addr", "add", f"{addr}/24", "dev", "eth0")
            self.inside(ns, "ip", "link", "set", "eth0", "up")

    def inside(self, ns: str, *cmd: str, check: bool = True) -> subprocess.CompletedProcess[str]:
        """``cmd`` inside namespace ``ns`` (30 s at most)."""
        return ip("netns", "exec", ns, *cmd, check=check)

    def routes(self, ns: str) -> str:
        """The IPv4 routes of namespace ``ns``."""
        return self.inside(ns, "ip", "-4", "route", "show").stdout

    def run_swarm(self, hosts: list[tuple[str, str]], services: list[Service], log_dir: Path, timeout: float, *,
                  prepare: Callable[[], None] | None = None, pause_after_first: float = 0.0) -> tuple[Swarm, dict[str, int | None]]:
        """Build ``hosts``, run ``prepare`` (checks, impairments), start service i in the namespace of
        host i (the first ``pause_after_first`` s before the others), and wait up to ``timeout`` s for
        all of them; the swarm and its exit codes. Every process is killed and every name of this
        network removed before it returns."""
        swarm = Swarm(log_dir)
        try:
            self.build(hosts)
            if prepare is not None:
                prepare()
            for i, (svc, (ns, _addr)) in enumerate(zip(services, hosts)):
                swarm.spawn(svc, prefix=self.exec(ns))
                if i == 0:
                    time.sleep(pause_after_first)
            codes = swarm.wait(timeout)
        finally:
            swarm.kill()
            self.cleanup()
        return swarm, codes

    @contextmanager
    def session(self) -> Iterator[Network]:
        """This network's names for one test: locked, clean before, removed after (the test is
        skipped if another session holds the lock)."""
        with open(self.lock, "w") as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                pytest.skip(f"another test session holds {self.lock} (its namespaces are in use)")
            try:
                self.cleanup()
                yield self
            finally:
                self.cleanup()
                fcntl.flock(fh, fcntl.LOCK_UN)


def fixture(net: Network):
    """A pytest fixture that yields ``net`` inside :meth:`Network.session`."""

    @pytest.fixture
    def _net() -> Iterator[Network]:
        with net.session() as network:
            yield network

    return _net


#: skips a test module where namespaces cannot be made
needs_netns = pytest.mark.skipif(unusable() is not None, reason=str(unusable()))
