"""The orchestrator's watch over a local run (launch/watch.py), without Zenoh: clock items and
tokens fed by hand, the time from a test clock, the children real processes that exit when told."""

from __future__ import annotations

import subprocess
import sys

import pytest

from chatterfree.orchestrator.launch.plan import Service
from chatterfree.orchestrator.launch.watch import RunWatch, StartupReport, WatchConfig
from chatterfree.runtime import exits
from chatterfree.runtime.role import run
from chatterfree.transport import keys, wire
from chatterfree.transport.link import DELETE, PUT, Item
from support.roles import Clock, Outbox

RUN = "watch"
SERVICES = [Service("recorder", "record", 0, ()), Service("world", "world", 0, ()), Service("leader", "leader", 0, ()),
            Service("follower-1", "follower", 1, ())]


class Children:
    """Real processes by role: each sleeps until :meth:`end` makes it exit with a given code."""

    def __init__(self) -> None:
        code = "import sys; sys.exit(int(sys.stdin.readline()))"
        self.procs = {s.role: subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, text=True) for s in SERVICES}

    def end(self, role: str, code: int) -> None:
        proc = self.procs[role]
        assert proc.stdin is not None
        proc.stdin.write(f"{code}\n")
        proc.stdin.close()
        assert proc.wait(timeout=30) == code

    def get(self, role: str) -> subprocess.Popen[str]:
        return self.procs[role]

    def alive(self) -> list[subprocess.Popen[str]]:
        return [p for p in self.procs.values() if p.poll() is None]

    def close(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
            p.wait(timeout=30)


@pytest.fixture
def children():
    kids = Children()
    yield kids
    kids.close()


def watch(children: Children, said: list[str] | None = None, ticks: list[int] | None = None) -> tuple[RunWatch, Clock]:
    now = Clock()
    startup = StartupReport(SERVICES, None if said is None else said.append, now(), now=now)
    role = RunWatch(WatchConfig(RUN, grace_s=5.0, recorder_grace_s=60.0), children, startup, Outbox(), wire.NO_CTX,
                    progress=None if ticks is None else ticks.append, now=now,
                    sleep=lambda s: setattr(now, "t", now.t + s))
    return role, now


def clock_item(k: int) -> Item:
    clock = wire.clock(k, k * 0.01, [], [True], [True], [(0.0, 0.0, 0.0)], (0.0, 0.0, 0.0, 1.0, 0.1), (1.0, 0.1))
    return Item("clock", keys.clock(RUN), wire.encode(clock), None, 0)


def token(role: str, rid: int, present: bool = True) -> Item:
    return Item("alive", keys.alive(RUN, role, rid, "a0"), PUT if present else DELETE, None, 0)


def test_subscribes_to_the_clock_ring_and_the_tokens(children):
    role, _now = watch(children)
    assert [(s.key_expr, s.tag, s.mode, s.capacity) for s in role.subscriptions()] == [
        (keys.clock(RUN), "clock", "ring", 4), (keys.alive_prefix(RUN), "alive", "tokens", 256)]
    assert role.waiting_on == "clock"


def test_progress_is_the_clock_tick_plus_one_and_ends_the_startup_report(children):
    said: list[str] = []
    ticks: list[int] = []
    role, now = watch(children, said, ticks)
    role.handle(token("world", 0))
    role.handle(token("follower", 1))
    role.handle(token("follower", 1, present=False))
    now.t += 1.5
    role.on_time()
    assert said == ["starting: 1/4 processes ready after 1.5 s; waiting for follower/1, leader/0, record/0"]
    role.handle(clock_item(0))
    role.handle(Item("clock", keys.clock(RUN), b"not a clock", None, 0))  # any clock ends the start-up; it shows tick 1
    role.handle(clock_item(41))
    assert ticks == [1, 1, 42] and said[-1] == "all 4 processes ready after 1.5 s; running"
    now.t += 10.0
    role.on_time()
    assert len(said) == 2 and not role.finished  # no more start-up lines once running


def test_a_world_that_fails_ends_the_watch_at_once(children):
    role, _now = watch(children)
    children.end("world", exits.ABORTED)
    role.on_time()
    assert role.finished and role.exit_code == exits.OK


def test_after_a_clean_world_the_others_get_their_grace(children):
    role, now = watch(children)
    children.end("world", exits.OK)
    role.on_time()
    assert not role.finished
    now.t += 4.9
    role.on_time()
    assert not role.finished
    now.t += 0.2  # the leader and a follower are still there 5 s after the world
    role.on_time()
    assert role.finished


def test_the_recorder_alone_gets_the_longer_grace(children):
    role, now = watch(children)
    children.end("world", exits.DEGRADED)
    for r in ("leader", "follower"):
        children.end(r, exits.OK)
    role.on_time()
    now.t += 30.0
    role.on_time()
    assert not role.finished  # still writing the figures
    now.t += 30.1
    role.on_time()
    assert role.finished


def test_the_watch_ends_when_every_child_has_exited(children):
    role, _now = watch(children)
    for r in ("follower", "leader", "record"):
        children.end(r, exits.OK)
    role.on_time()
    assert not role.finished
    children.end("world", exits.OK)
    role.on_time()
    assert role.finished


def test_on_the_one_loop_a_stop_ends_it_interrupted(children):
    role, now = watch(children)
    queued = [clock_item(3), token("world", 0)]

    def recv(_tag: str | None, deadline: float | None) -> Item | None:
        if queued:
            return queued.pop(0)
        now.t = max(now.t, deadline or now.t)
        return None

    # the stop comes once both items were taken (the paced loop looks at it while it rests too)
    assert run(role, recv, lambda: [], lambda _tag: [], lambda: not queued) == exits.INTERRUPTED
    assert role.startup.running and role.startup.up == {("world", 0)}
