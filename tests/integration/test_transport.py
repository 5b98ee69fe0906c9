"""Link, keys and sessions against real Zenoh on loopback (no mocks)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from chatterfree.transport import keys, wire
from chatterfree.transport.link import DELETE, MAX_BLOCK_S, PUT, Link
from chatterfree.transport.session import TransportError, build_config, free_tcp_endpoint, open_session

pytestmark = pytest.mark.timeout(30)


def new_run() -> str:
    return "t" + uuid.uuid4().hex[:12]


def wait_matching(link: Link, key: str, timeout: float = 10.0) -> None:
    """Wait (bounded) until the publisher on ``key`` sees a matching subscriber."""
    assert link.wait_matched(key, timeout), f"no subscriber matched {key}"


def get(link: Link, timeout: float, wait_on: str | None = None):
    return link.recv(wait_on, time.monotonic() + timeout)


@pytest.fixture
def endpoint() -> str:
    return free_tcp_endpoint()


@pytest.fixture
def run() -> str:
    return new_run()


@pytest.fixture
def router(endpoint: str, run: str) -> Iterator[Link]:
    bus = Link(open_session(mode="router", listen=[endpoint]), run)
    try:
        yield bus
    finally:
        bus.close()


@pytest.fixture
def client(router: Link, endpoint: str, run: str) -> Iterator[Link]:
    bus = Link(open_session(mode="client", connect=[endpoint]), run)
    try:
        yield bus
    finally:
        bus.close()


# ----------------------------------------------------------------------------- keys

def test_keys_layout() -> None:
    assert keys.prefix("r1") == "chatterfree/r1"
    assert keys.state("r1", 3) == "chatterfree/r1/state/3"
    assert keys.alive("r1", "follower", 3, "ab12") == "chatterfree/r1/alive/follower/3/ab12"
    assert keys.parse_alive("r1", "chatterfree/r1/alive/follower/3/ab12") == ("follower", 3, "ab12")
    assert keys.parse_alive("r1", "chatterfree/r1/alive/follower/x/ab12") is None
    assert keys.alive_prefix("r1", "follower", 3) == "chatterfree/r1/alive/follower/3/*"
    assert keys.report("r1", "leader", 0) == "chatterfree/r1/report/leader/0"
    assert keys.all_keys("r1") == "chatterfree/r1/**"
    assert keys.control("r1", "*") == "chatterfree/r1/control/*"
    assert keys.strip_prefix("r1", keys.control("r1", 2)) == "control/2"
    assert keys.spec_of("control/2").publisher == "follower" and keys.spec_of("clock").publisher == "world"
    assert {s.kind for s in keys.KEY_TABLE if s.kind} <= set(wire.KINDS)
    for fn in (keys.clock, keys.leader, keys.event, keys.inject, keys.done, keys.scenario):
        assert fn("r1").startswith("chatterfree/r1/")
    with pytest.raises(ValueError):
        keys.strip_prefix("r1", "chatterfree/r10/state/1")


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "x" * 65, "é", "a b", "$", None])
def test_keys_reject_bad_run_id(bad: object) -> None:
    with pytest.raises(ValueError, match="run_id"):
        keys.prefix(bad)  # type: ignore[arg-type]


def test_keys_reject_bad_ids() -> None:
    for bad in (0, -1, True, 1.5):
        with pytest.raises(ValueError):
            keys.state("r", bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        keys.alive("r", "a/b", 1, "ab")
    with pytest.raises(ValueError):
        keys.alive("r", "world", 0, "not-a-zid")


# ----------------------------------------------------------------------------- sessions

def test_connect_refused_fails_fast() -> None:
    dead = free_tcp_endpoint()
    t0 = time.monotonic()
    with pytest.raises(TransportError, match="cannot open zenoh session") as info:
        open_session(mode="client", connect=[dead], open_timeout=1.0)
    assert time.monotonic() - t0 < 8.0  # bounded by open_timeout, not by zenoh's own 10 s
    assert "\n" not in str(info.value)


def test_client_may_start_before_router(run: str) -> None:
    ep = free_tcp_endpoint()
    box: dict = {}

    def connect() -> None:
        try:
            box["bus"] = Link(open_session(mode="client", connect=[ep], open_timeout=5.0), run)
        except TransportError as exc:
            box["error"] = exc

    thread = threading.Thread(target=connect)
    thread.start()
    time.sleep(0.3)
    router = Link(open_session(mode="router", listen=[ep]), run)
    try:
        thread.join(6.0)
        assert "bus" in box, box
        token = keys.alive(run, "follower", 1, box["bus"].zid)
        box["bus"].declare_token(token)
        deadline = time.monotonic() + 10.0  # declarations propagate asynchronously
        while not router.liveliness_alive(keys.all_keys(run), 0.5):
            assert time.monotonic() < deadline
            time.sleep(0.02)
        assert router.liveliness_alive(keys.all_keys(run), 1.0) == {token}
    finally:
        if "bus" in box:
            box["bus"].close()
        router.close()


def test_connect_to_silent_listener_is_bounded() -> None:
    with socket.socket() as silent:  # accepts TCP, never speaks Zenoh
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        ep = f"tcp/127.0.0.1:{silent.getsockname()[1]}"
        t0 = time.monotonic()
        with pytest.raises(TransportError):
            open_session(mode="client", connect=[ep], open_timeout=1.0)
        assert time.monotonic() - t0 < 8.0  # bounded by open_timeout, not by zenoh's own 10 s


def test_listen_on_taken_port_fails(router: Link, endpoint: str) -> None:
    with pytest.raises(TransportError, match="Address already in use"):
        open_session(mode="router", listen=[endpoint])


def test_config_precedence(tmp_path: Path) -> None:
    path = tmp_path / "z.json5"
    path.write_text('{ // user file\n connect: { timeout_ms: 1234, endpoints: ["tcp/127.0.0.1:9"] },\n'
                    ' scouting: { gossip: { enabled: true } } }\n')
    cfg = build_config(mode="client", config_file=str(path))
    get = lambda key: json.loads(cfg.get_json(key))  # noqa: E731
    assert get("mode") == "client"
    assert get("connect/timeout_ms") == 1234  # file beats our default
    assert get("scouting/gossip/enabled") is True
    assert get("scouting/multicast/enabled") is False  # our default where the file is silent
    assert get("listen/endpoints") == []
    assert get("connect/endpoints") == ["tcp/127.0.0.1:9"]
    cfg = build_config(mode="client", connect=["tcp/127.0.0.1:7"], config_file=str(path))
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7"]  # args win
    with pytest.raises(TransportError, match="cannot load"):
        build_config(mode="client", config_file=str(tmp_path / "missing.json5"))
    with pytest.raises(ValueError):
        build_config(mode="hub")


def test_defaults_listen_nowhere() -> None:
    cfg = build_config(mode="router")
    assert json.loads(cfg.get_json("listen/endpoints")) == []
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


# ----------------------------------------------------------------------------- link

def test_channel_delivery_and_order_of_1000(router: Link, client: Link, run: str) -> None:
    key = keys.state(run, 1)
    client.channel(key, "st", capacity=2048)
    wait_matching(router, key)
    sent = [wire.encode(wire.state(k, 1, (k * 0.5, -k * 1e-300, 0.0))) for k in range(1000)]
    for payload in sent:
        router.put(key, payload)
    got = []
    deadline = time.monotonic() + 20.0
    while len(got) < len(sent) and time.monotonic() < deadline:
        item = get(client, 1.0)
        if item is not None:
            assert item.tag == "st" and item.key == key and item.t_ns > 0 and item.source == router.zid
            got.append(item.payload)
    assert got == sent  # none lost, in order, bytes identical


def test_ring_channel_keeps_the_newest_and_take_all_drains(router: Link, client: Link, run: str) -> None:
    key = keys.clock(run)
    client.channel(key, "clock", capacity=4, ring=True)
    wait_matching(router, key)
    for k in range(50):
        router.put(key, bytes([k + 1]))
    deadline = time.monotonic() + 10.0
    newest = None
    while newest != bytes([50]) and time.monotonic() < deadline:
        item = get(client, 0.5)
        if item is not None:
            newest = item.payload
            later = client.take_all("clock")
            if later:
                assert all(a.payload < b.payload for a, b in zip([item, *later], later))  # oldest first
                newest = later[-1].payload
    assert newest == bytes([50])  # the ring dropped old samples, never the newest


def test_watch_sees_only_other_sessions(router: Link, client: Link, run: str) -> None:
    key = keys.control(run, 2)
    router.channel(key, "ctl")
    client.watch(key, "own")  # the session that puts must not see its own puts
    wait_matching(client, key)
    for i in range(50):
        client.put(key, bytes([i + 1]))
    got = [get(router, 5.0) for _ in range(50)]
    assert [g.payload for g in got if g] == [bytes([i + 1]) for i in range(50)]
    assert get(client, 0.3) is None


@pytest.mark.parametrize("timeout", [0.0, 0.2, 0.5])
def test_recv_on_empty_link_returns_at_its_deadline(router: Link, run: str, timeout: float) -> None:
    router.channel(keys.control(run, "*"), "ctl")
    t0 = time.monotonic()
    assert get(router, timeout) is None
    assert time.monotonic() - t0 >= timeout  # never before the deadline


def test_a_nearer_deadline_is_kept_while_a_later_timer_is_pending(router: Link, client: Link, run: str) -> None:
    """A wait with a far deadline leaves its timer pending; a later wait with a nearer deadline
    must still end at its own deadline, not at the far one."""
    key = keys.control(run, 1)
    router.channel(key, "ctl")
    wait_matching(client, key)
    client.put(key, b"x")
    assert get(router, 60.0) is not None  # the data ends this wait; its 60 s timer stays pending
    t0 = time.monotonic()
    assert get(router, 0.3) is None
    assert 0.3 <= time.monotonic() - t0 < 30.0


def test_waits_share_timers(router: Link, client: Link, run: str) -> None:
    """Many short waits (a tick's) share the pending timer: at most one timer query per
    MAX_BLOCK_S of waiting, not one per wait."""
    key = keys.control(run, 1)
    router.channel(key, "ctl")
    wait_matching(client, key)
    queries: list[str] = []
    router._timers._session = _Counting(router.session, queries)  # type: ignore[assignment]
    t0 = time.monotonic()
    for i in range(40):
        threading.Timer(0.005, client.put, args=(key, bytes([i + 1]))).start()  # the wait blocks before it comes
        item = get(router, 30.0)
        assert item is not None and item.payload == bytes([i + 1])
    assert len(queries) <= (time.monotonic() - t0) / MAX_BLOCK_S + 1  # one per wait would be 40


def test_a_wait_looks_at_the_other_channels(router: Link, client: Link, run: str) -> None:
    """A sample on another channel than the one waited on is taken within MAX_BLOCK_S, not at the deadline."""
    router.channel(keys.control(run, "*"), "ctl")
    router.channel(keys.leader(run), "lead")
    wait_matching(client, keys.leader(run))
    client.put(keys.leader(run), b"ref")
    t0 = time.monotonic()
    item = get(router, 60.0, "ctl")
    assert item is not None and item.tag == "lead" and time.monotonic() - t0 < 30.0


class _Counting:
    """A session whose gets are counted before they are sent."""

    def __init__(self, session, log: list) -> None:
        self._session, self._log = session, log

    def get(self, *args, **kwargs):
        self._log.append(args[0])
        return self._session.get(*args, **kwargs)


def test_waits_with_deadlines_start_no_python_thread(endpoint: str, run: str) -> None:
    """Channels and waits with deadlines need no thread of the Link's (no waker): the deadlines
    are Zenoh query timeouts."""
    with Link(open_session(mode="router", listen=[endpoint]), run) as link:
        link.channel(keys.control(run, "*"), "ctl")
        before = threading.active_count()
        for timeout in (0.0, 0.05, 0.2, 0.1):
            assert get(link, timeout, "ctl") is None
        assert threading.active_count() == before


def test_signal_handlers_run_while_recv_blocks(router: Link, run: str) -> None:
    """A role's StopFlag is a signal handler: it must run while the role waits on a channel."""
    import signal

    router.channel(keys.control(run, "*"), "ctl")
    seen: list[float] = []
    old = signal.signal(signal.SIGALRM, lambda *_: seen.append(time.monotonic()))
    try:
        t0 = time.monotonic()
        signal.setitimer(signal.ITIMER_REAL, 0.2)
        assert get(router, 3.0) is None
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    assert len(seen) == 1 and seen[0] - t0 < 2.0  # during the 3 s wait, not after it


def test_a_watched_sample_wakes_a_blocked_recv(router: Link, client: Link, run: str) -> None:
    router.channel(keys.control(run, "*"), "ctl")
    router.watch(keys.inject(run), "inject")
    wait_matching(client, keys.inject(run))
    threading.Timer(0.3, client.put, args=(keys.inject(run), b"cmd")).start()
    item = get(router, 30.0, "ctl")
    assert item is not None and (item.tag, item.payload) == ("inject", b"cmd")


def test_liveliness_put_and_delete(router: Link, endpoint: str, run: str) -> None:
    pattern = keys.alive_prefix(run)
    router.watch_liveliness(pattern, "live")
    other = Link(open_session(mode="client", connect=[endpoint]), run)
    token_key = keys.alive(run, "follower", 3, other.zid)
    try:
        other.declare_token(token_key)
        item = get(router, 10.0)
        assert item is not None and (item.tag, item.key, item.payload) == ("live", token_key, PUT)
        assert router.liveliness_alive(pattern, 2.0) == {token_key}
    finally:
        other.close()
        other.close()  # idempotent
    item = get(router, 10.0)
    assert item is not None and (item.key, item.payload) == (token_key, DELETE)
    assert router.liveliness_alive(pattern, 1.0) == set()


def test_liveliness_history(router: Link, client: Link, run: str) -> None:
    key = keys.alive(run, "world", 0, router.zid)
    router.declare_token(key)
    client.watch_liveliness(keys.alive_prefix(run, "world"), "h", history=True)
    item = get(client, 10.0)
    assert item is not None and (item.key, item.payload) == (key, PUT)


def test_query_serve_late_server(router: Link, client: Link, run: str) -> None:
    key = keys.scenario(run)
    payload = wire.encode(wire.run_config("x = 1", "inline", record=True))
    timer = threading.Timer(0.4, router.serve, args=(key, lambda: payload))
    timer.start()
    try:
        t0 = time.monotonic()
        assert client.query(key, 20.0) == payload
        assert time.monotonic() - t0 >= 0.35
        assert client.query(key, 5.0) == payload  # server already up
    finally:
        timer.cancel()


def test_query_without_server_times_out(client: Link, run: str) -> None:
    t0 = time.monotonic()
    assert client.query(keys.scenario(run), 0.5) is None
    assert time.monotonic() - t0 >= 0.5


def test_failing_server_callback_gives_none(router: Link, client: Link, run: str) -> None:
    def broken() -> bytes:
        raise RuntimeError("boom")

    router.serve(keys.scenario(run), broken)
    assert client.query(keys.scenario(run), 0.5) is None


def test_runs_are_isolated(router: Link, endpoint: str) -> None:
    run_a, run_b = "iso", "iso0"  # one is a string prefix of the other
    a = Link(open_session(mode="client", connect=[endpoint]), run_a)
    b = Link(open_session(mode="client", connect=[endpoint]), run_b)
    try:
        a.channel(keys.all_keys(run_a), "a")
        b.channel(keys.all_keys(run_b), "b")
        with pytest.raises(ValueError, match="outside run"):
            a.put(keys.state(run_b, 1), b"no")
        b2 = Link(open_session(mode="client", connect=[endpoint]), run_b)
        try:
            b2.channel(keys.all_keys(run_b), "b2")
            wait_matching(b, keys.state(run_b, 2))
            wait_matching(a, keys.state(run_a, 1))
            b.put(keys.state(run_b, 2), b"b-only")
            item = get(b2, 5.0)
            assert item is not None and item.key == keys.state(run_b, 2)
            assert get(a, 0.3) is None  # nothing of run b reaches run a
        finally:
            b2.close()
    finally:
        a.close()
        b.close()


def test_close_idempotent_and_context_manager(endpoint: str, run: str) -> None:
    with Link(open_session(mode="router", listen=[endpoint]), run) as link:
        link.channel(keys.control(run, "*"), "c")
        link.declare_token(keys.alive(run, "world", 0, link.zid))
        link.serve(keys.scenario(run), lambda: b"")
        link.put(keys.clock(run), b"x")
    assert link.closed and link.session.is_closed()
    link.close()
    with pytest.raises(TransportError):
        link.put(keys.clock(run), b"x")
    assert get(link, 0.0) is None


# ----------------------------------------------------------------------------- processes

ECHO = textwrap.dedent("""
    import sys, time
    from chatterfree.transport import keys
    from chatterfree.transport.link import Link
    from chatterfree.transport.session import open_session
    run, ep = sys.argv[1], sys.argv[2]
    with Link(open_session(mode="client", connect=[ep]), run) as link:
        link.channel(keys.control(run, 1), "ping")
        link.watch(keys.done(run), "done")
        link.publisher(keys.state(run, 1))
        link.declare_token(keys.alive(run, "follower", 1, link.zid))
        while True:
            item = link.recv("ping", time.monotonic() + 30.0)
            if item is None or item.tag == "done":
                break
            link.put(keys.state(run, 1), item.payload)
""")


@pytest.mark.integration
def test_messages_cross_processes(router: Link, endpoint: str, run: str) -> None:
    router.watch_liveliness(keys.alive_prefix(run, "follower", 1), "live")
    router.channel(keys.state(run, 1), "pong")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    child = subprocess.Popen([sys.executable, "-c", ECHO, run, endpoint], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        ready = get(router, 30.0)
        assert ready is not None and ready.payload == PUT, "echo process never came up"
        wait_matching(router, keys.control(run, 1))
        for k in range(300):
            payload = wire.encode(wire.control(k, 1, (0.1 * k, -0.0)))
            router.put(keys.control(run, 1), payload)
            item = get(router, 10.0)
            assert item is not None and item.tag == "pong" and item.payload == payload
        router.put(keys.done(run), b"x")
        assert child.wait(timeout=30.0) == 0, child.stderr.read().decode()  # type: ignore[union-attr]
        item = get(router, 20.0)  # its token goes away with it
        assert item is not None and item.payload == DELETE
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=5.0)


_SEGMENTS_OF_A_ROUTER_AND_CLIENT = """
import os, sys
from chatterfree.transport.session import free_tcp_endpoint, open_session
ep = free_tcp_endpoint()
extra = {"transport/shared_memory/enabled": True} if sys.argv[1] == "on" else None
router = open_session(mode="router", listen=[ep], settings=extra)
client = open_session(mode="client", connect=[ep], settings=extra)
with open(f"/proc/{os.getpid()}/maps") as maps:
    print(len({line.split()[-1] for line in maps if line.rstrip().endswith(".zenoh")}))
client.close(); router.close()
"""


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="needs /proc")
def test_sessions_keep_zenohs_shared_memory_off() -> None:
    """Zenoh's shared memory (its default) maps a segment per session on a router, which refused
    local sessions beyond about 360 here; ours are opened with it off and map none, while the
    same pair with it on maps segments. Each pair runs in a fresh process: a process that once
    turned it on keeps its segments."""
    def segments(mode: str) -> int:
        out = subprocess.run([sys.executable, "-c", _SEGMENTS_OF_A_ROUTER_AND_CLIENT, mode],
                             capture_output=True, text=True, timeout=25, check=True)
        return int(out.stdout.split()[-1])
    assert json.loads(build_config(mode="client").get_json("transport/shared_memory/enabled")) is False
    assert segments("off") == 0
    assert segments("on") > 0
