"""The lockstep floor: the real tick's message pattern on bare zenoh-python, nothing else.

A world (this process, the router, as the co-simulation's world is) and N follower processes
plus one leader process, all with the co-simulation's Zenoh configuration
(:func:`chatterfree.transport.session.open_session`). Each tick the world puts one clock of
the size a real :class:`~chatterfree.transport.wire.Clock` of N robots has; every follower
answers with a control and the leader with a reference, of their real sizes; the world, once
it has all N + 1, puts an applied of its real size and the next clock. Every process reads
its one FIFO channel handler from its own thread (no Python callback per sample), and a small
header (the tick, and in a reply the member's index) is all that is read of a message, so
there is no control law, validation or recording: what a co-simulation tick costs beyond
this is ours. ``chatterfree bench`` reports every co-simulation rate as a ratio to this floor.

Lost messages. The clock goes out with DROP congestion control, as the real one does, and a
member that has just declared its subscription may not be routed yet when the first clock
goes out. So the world never waits on one put: a resender thread puts the current tick's
clock again when the tick has not moved for ``RESEND_S``, members answer every clock they
get (the world counts each member once per tick), and the resends are reported; a resend
inside the timed ticks marks the figure as one that includes a stall. Every wait is bounded:
start-up by ``startup_timeout``, the ticks by ``run_timeout`` (then the channel is closed
under ``recv``), a member by its idle watchdog, the shutdown by ``STOP_GRACE_S``.
"""

from __future__ import annotations

import os
import secrets
import struct
import subprocess
import sys
import threading
import time

STOP = -1
RESEND_S = 0.5  # a tick that has not moved for this long gets its clock put again
MEMBER_IDLE_S = 60.0  # a member that hears nothing for this long exits (its world is gone)
STOP_GRACE_S = 10.0  # after the last tick, how long the members get to leave before they are killed
_CLOCK_HEAD = struct.Struct("<q")  # the tick
_REPLY_HEAD = struct.Struct("<qi")  # the tick answered, the member's index (0..N-1 followers, N the leader)


def payload_sizes(n: int) -> dict[str, int]:
    """The real encoded sizes of one tick's messages for N robots (their content is irrelevant here)."""
    from chatterfree.transport import wire

    poses = [(1.2345678901234 * i, -2.345678901234, 0.123456789012) for i in range(n)]
    clock = wire.clock(123456, 1234.56, [True] * n, [i == 0 for i in range(n)], [True] * n, poses,
                       (1.5, -2.5, 0.25, 1.0, 0.1), (1.0, 0.1))
    return {"clock": len(wire.encode(clock)),
            "control": len(wire.encode(wire.control(123456, n, (0.98765432109, -0.12345678901)))),
            "leader": len(wire.encode(wire.leader(123457, (1.5, -2.5, 0.25), (1.0, 0.1), (1.0, 0.1)))),
            "applied": len(wire.encode(wire.applied(123456, [(0.98765432109, -0.1234567890)] * n,
                                                    [(0.98765432109, -0.12345678901)] * n)))}


def role_member(endpoint: str, run: str, index: int, size: int, open_timeout: float = 30.0) -> int:
    """Child: follower ``index`` (0-based) or the leader (index N): answer every clock with ``size``
    bytes; its session must open within ``open_timeout`` s (the floor's start-up timeout, which
    grows with N: hundreds of members start at once). Until its first clock it waits as long as
    the start-up may last (the others are still starting), then at most MEMBER_IDLE_S between clocks."""
    import zenoh

    from chatterfree.transport.session import open_session

    last_heard = [time.monotonic()]
    idle_limit = [max(MEMBER_IDLE_S, open_timeout)]

    def idle_watchdog() -> None:
        while time.monotonic() - last_heard[0] < idle_limit[0]:
            time.sleep(1.0)
        os._exit(4)

    threading.Thread(target=idle_watchdog, daemon=True).start()
    body = b"\0" * max(0, size - _REPLY_HEAD.size)
    session = open_session(mode="client", connect=[endpoint], open_timeout=open_timeout)
    try:
        up = session.declare_publisher(f"{run}/up/{index}")
        clock = session.declare_subscriber(f"{run}/clock", zenoh.handlers.FifoChannel(64))
        session.liveliness().declare_token(f"{run}/alive/{index}")
        while True:
            k = _CLOCK_HEAD.unpack_from(clock.recv().payload.to_bytes())[0]
            last_heard[0] = time.monotonic()
            idle_limit[0] = MEMBER_IDLE_S
            if k == STOP:
                return 0
            up.put(_REPLY_HEAD.pack(k, index) + body)
    finally:
        session.close()


class _Resender(threading.Thread):
    """Puts the current clock again whenever the world's tick has not moved for ``RESEND_S``;
    at ``deadline`` closes the reply channel, so a blocked ``recv`` raises."""

    def __init__(self, clock, up, deadline: float) -> None:
        super().__init__(daemon=True)
        self.clock, self.up, self.deadline = clock, up, deadline
        self.current: tuple[int, bytes] = (-1, b"")
        self.resent: list[int] = []  # the tick of every resend
        self.expired = False
        self.halt = threading.Event()

    def run(self) -> None:
        last = -2
        while not self.halt.wait(RESEND_S):
            if time.monotonic() > self.deadline:
                self.expired = True
                self.up.undeclare()
                return
            k, frame = self.current
            if k == last and k >= 0:
                self.resent.append(k)
                self.clock.put(frame)
            last = k


def measure_lockstep(n: int, ticks: int, warmup: int = 50, *, startup_timeout: float | None = None,
                     run_timeout: float | None = None) -> dict:
    """ticks/s of the bare lockstep with N followers and a leader, after ``warmup`` ticks.

    Raises RuntimeError (one line) when the members do not come up within ``startup_timeout``
    (default 30 s + 1 s per member) or the ticks do not finish within ``run_timeout``
    (default 60 s + 50 ms per tick per member)."""
    import zenoh

    from chatterfree.transport.session import free_tcp_endpoint, open_session

    members = n + 1
    startup_timeout = 30.0 + 1.0 * members if startup_timeout is None else startup_timeout
    run_timeout = 60.0 + 0.05 * (warmup + ticks) * members if run_timeout is None else run_timeout
    ep = free_tcp_endpoint()
    run = f"chatterfree/floor-{secrets.token_hex(4)}"
    sizes = payload_sizes(n)
    clock_body = b"\0" * (sizes["clock"] - _CLOCK_HEAD.size)
    applied_body = b"\0" * (sizes["applied"] - _CLOCK_HEAD.size)
    session = open_session(mode="router", listen=[ep])
    procs: list[subprocess.Popen] = []
    clock = None
    try:
        clock = session.declare_publisher(f"{run}/clock", congestion_control=zenoh.CongestionControl.DROP)
        applied = session.declare_publisher(f"{run}/applied", congestion_control=zenoh.CongestionControl.DROP)
        up = session.declare_subscriber(f"{run}/up/*", zenoh.handlers.FifoChannel(4 * members + 64))
        alive = session.liveliness().declare_subscriber(f"{run}/alive/*", zenoh.handlers.FifoChannel(4 * members + 64),
                                                        history=True)
        t_spawn = time.monotonic()
        for index in range(members):
            size = sizes["leader"] if index == n else sizes["control"]
            cmd = [sys.executable, "-m", "chatterfree.orchestrator.analysis.floor", "--_member", ep, run, str(index), str(size),
                   repr(startup_timeout)]
            procs.append(subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        present: set[str] = set()
        next_look = 0.0  # when the members' exits are looked at next (a waitpid each: not every 5 ms)
        while len(present) < members:
            sample = alive.try_recv()
            if sample is not None:
                present.add(str(sample.key_expr))
                continue
            now = time.monotonic()
            if now - t_spawn > startup_timeout:
                raise RuntimeError(f"floor: only {len(present)} of {members} processes came up within {startup_timeout:g} s")
            if now >= next_look:
                next_look = now + 0.25
                gone = next((i for i, p in enumerate(procs) if p.poll() is not None), None)
                if gone is not None:
                    raise RuntimeError(f"floor: member {gone} of {members} exited (code {procs[gone].returncode}) "
                                       f"during start-up, {len(present)} up after {now - t_spawn:.1f} s")
            time.sleep(0.005)
        startup_s = time.monotonic() - t_spawn
        resender = _Resender(clock, up, time.monotonic() + run_timeout)
        resender.start()
        seen = bytearray(members)
        t0 = time.perf_counter()
        t_first = None
        try:
            for k in range(warmup + ticks):
                if k == warmup:
                    t0 = time.perf_counter()
                frame = _CLOCK_HEAD.pack(k) + clock_body
                resender.current = (k, frame)
                clock.put(frame)
                seen[:] = bytes(members)
                got = 0
                while got < members:
                    tick, index = _REPLY_HEAD.unpack_from(up.recv().payload.to_bytes())
                    if tick == k and 0 <= index < members and not seen[index]:
                        seen[index] = 1
                        got += 1
                if t_first is None:
                    t_first = time.monotonic()
                applied.put(_CLOCK_HEAD.pack(k) + applied_body)
        except Exception as exc:  # the resender closed the channel under recv at the run's deadline
            raise RuntimeError(f"floor: N = {n} did not finish {warmup + ticks} ticks within {run_timeout:g} s "
                               f"({type(exc).__name__}; {len(resender.resent)} clocks resent)") from None
        finally:
            resender.halt.set()
            resender.join()
        wall = time.perf_counter() - t0
        timed_resends = [k for k in resender.resent if k >= warmup]
        return {"n": n, "ticks": ticks, "warmup": warmup, "ticks_per_s": ticks / wall, "tick_period_us": 1e6 * wall / ticks,
                "startup_s": startup_s, "first_tick_s": (t_first or t_spawn) - t_spawn,
                "clock_resends": len(resender.resent), "clock_resends_timed": len(timed_resends),
                "resent_ticks": resender.resent[:20], "clock_bytes": sizes["clock"], "applied_bytes": sizes["applied"]}
    finally:
        _stop_members(clock, procs)
        session.close()


def _stop_members(clock, procs: list[subprocess.Popen]) -> None:
    """Put STOP until every member has left (a STOP may be dropped too), then kill what is left."""
    deadline = time.monotonic() + STOP_GRACE_S
    while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
        if clock is not None:
            clock.put(_CLOCK_HEAD.pack(STOP))
        time.sleep(0.2)
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait()


def main(argv: list[str]) -> int:
    if argv[:1] == ["--_member"]:
        return role_member(argv[1], argv[2], int(argv[3]), int(argv[4]), *(float(a) for a in argv[5:6]))
    n, ticks = (int(a) for a in argv[:2]) if len(argv) >= 2 else (4, 2000)
    print(measure_lockstep(n, ticks))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
