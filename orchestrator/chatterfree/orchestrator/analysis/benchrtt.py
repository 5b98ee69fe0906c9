"""``chatterfree bench`` (a): the round trip of a bare Zenoh put and echo, the co-simulation's floor.

With the co-simulation's transport config (this process is the router; clients on TCP
loopback; a msgpack state message as payload), between two OS processes (router <-> client
echo: the RTT) and, for reference, through a third (client -> router -> client echo ->
router -> client). The echo and the pinging client are children of this module
(``python -m chatterfree.orchestrator.analysis.benchrtt --_role echo|ping ...``).
"""

from __future__ import annotations

import json
import secrets
import statistics
import subprocess
import sys
import time

RTT_COUNT = 2000


def _state_payload() -> bytes:
    from chatterfree.transport import wire

    return wire.encode(wire.state(12345, 7, (1.2345678901234, -12.345678901234, 0.123456789012)))


def _client_bus(endpoint: str, run: str, open_timeout: float = 5.0):
    from chatterfree.transport.link import Link
    from chatterfree.transport.session import open_session

    return Link(open_session(mode="client", connect=[endpoint], open_timeout=open_timeout), run)


def _get(link, timeout: float):
    return link.recv(deadline=time.monotonic() + timeout)


def _role_echo(endpoint: str, run: str) -> int:
    """Child: echo every ping back as pong until told to stop (an empty payload)."""
    from chatterfree.transport import keys

    bus = _client_bus(endpoint, run)
    ping, pong = keys.prefix(run) + "/bench/ping", keys.prefix(run) + "/bench/pong"
    bus.channel(ping, "ping")
    bus.publisher(pong)
    bus.declare_token(keys.prefix(run) + "/bench/alive/echo")
    try:
        idle_until = time.monotonic() + 60.0
        while time.monotonic() < idle_until:
            item = _get(bus, 1.0)
            if item is None:
                continue
            if not item.payload:
                break
            bus.put(pong, item.payload)
            idle_until = time.monotonic() + 60.0
    finally:
        bus.close()
    return 0


def _ping_loop(bus, run: str, count: int, payload: bytes) -> list[float]:
    from chatterfree.transport import keys

    ping = keys.prefix(run) + "/bench/ping"
    deadline = time.monotonic() + 20.0
    while True:  # wait until routes exist both ways
        bus.put(ping, payload)
        if _get(bus, 0.05) is not None:
            break
        if time.monotonic() > deadline:
            raise RuntimeError("floor: the echo process never answered")
    while _get(bus, 0.2) is not None:
        pass
    for _ in range(50):  # warm-up
        bus.put(ping, payload)
        _get(bus, 2.0)
    out = []
    for _ in range(count):
        t0 = time.perf_counter_ns()
        bus.put(ping, payload)
        if _get(bus, 2.0) is None:
            raise RuntimeError("floor: a round trip was lost")
        out.append((time.perf_counter_ns() - t0) / 1e3)
    bus.put(ping, b"")  # stop the echo
    return out


def _role_ping(endpoint: str, run: str, count: int) -> int:
    """Child: the client side of the three-process round trip; prints the samples as JSON."""
    from chatterfree.transport import keys

    bus = _client_bus(endpoint, run)
    bus.channel(keys.prefix(run) + "/bench/pong", "pong")
    try:
        out = _ping_loop(bus, run, count, _state_payload())
    finally:
        bus.close()
    sys.stdout.write(json.dumps(out))
    return 0


def _spawn_role(role: str, endpoint: str, run: str, *extra: str, stdout=subprocess.DEVNULL) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "chatterfree.orchestrator.analysis.benchrtt", "--_role", role, endpoint, run, *extra]
    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=stdout, stderr=subprocess.DEVNULL)


def _stats_us(samples: list[float]) -> dict:
    s = sorted(samples)
    return {"n": len(s), "median_us": statistics.median(s), "p99_us": s[int(0.99 * (len(s) - 1))],
            "min_us": s[0], "mean_us": statistics.fmean(s)}


def measure_floor(count: int = RTT_COUNT) -> dict:
    """Round trips between OS processes through a router in this process (the orchestrator's role)."""
    from chatterfree.transport import keys
    from chatterfree.transport.link import Link
    from chatterfree.transport.session import free_tcp_endpoint, open_session

    ep = free_tcp_endpoint()
    run = f"bench-{secrets.token_hex(4)}"
    router = Link(open_session(mode="router", listen=[ep]), run)
    out: dict = {"payload_bytes": len(_state_payload())}
    try:
        router.channel(keys.prefix(run) + "/bench/pong", "pong")
        # two processes: router (this process) <-> client echo
        echo = _spawn_role("echo", ep, run)
        try:
            out["two_process"] = _stats_us(_ping_loop(router, run, count, _state_payload()))
        finally:
            _reap(echo)
        # three processes, the lockstep path: client -> router -> client echo -> router -> client
        run3 = run + "-3"
        echo = _spawn_role("echo", ep, run3)
        ping = _spawn_role("ping", ep, run3, str(count), stdout=subprocess.PIPE)
        try:
            text, _ = ping.communicate(timeout=120)
            out["three_process"] = _stats_us(json.loads(text))
        finally:
            _reap(ping)
            _reap(echo)
    finally:
        router.close()
    return out


def _reap(p: subprocess.Popen, grace: float = 5.0) -> None:
    try:
        p.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        p.terminate()
        try:
            p.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def main(argv: list[str]) -> int:
    """Child processes of :func:`measure_floor`: ``--_role echo|ping ENDPOINT RUN [COUNT]``."""
    if argv[:1] != ["--_role"]:
        raise SystemExit("usage: python -m chatterfree.orchestrator.analysis.benchrtt --_role echo|ping ENDPOINT RUN [COUNT]")
    role, endpoint, run, *rest = argv[1:]
    if role == "echo":
        return _role_echo(endpoint, run)
    if role == "ping":
        return _role_ping(endpoint, run, int(rest[0]))
    raise SystemExit(f"unknown role {role!r}")


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
