"""The paced lockstep (``--speed`` without ``--realtime``) without Zenoh: a clock the test moves.

A paced world ends a tick that has everything in only once one period (dt / speed) has passed
since its clock went out; a slower tick ends when everything is in; the deadline judges as in
the lockstep. Fed the same inputs, it sends what the unpaced lockstep sends, bit for bit (its report adds ``pace``).
"""

from __future__ import annotations

from functools import partial

import pytest
from test_realtime import RUN, control, joined, ref, short

from chatterfree.orchestrator.cli import build_parser, role_config
from chatterfree.orchestrator.launch.plan import plan
from chatterfree.transport import wire
from chatterfree.world.barrier import LockstepBarrier, PacedLockstepBarrier
from chatterfree.world.lockstep import World, WorldConfig
from support.roles import Clock, Outbox


def started(sc, barrier) -> tuple[World, Outbox, Clock]:
    out, now = Outbox(), Clock(50.0)
    return joined(World(WorldConfig(run=RUN, record=False, deadline=2.0), sc, out, now=now, barrier=barrier), out, now, sc)


def answer(w: World, sc, k: int, robots=None) -> None:
    for i in robots or range(1, sc.n + 1):
        w.handle(control(i, k, (0.3 + 0.01 * i, 0.1 * k)))
    w.handle(ref(sc, k + 1))


def test_a_tick_with_everything_in_ends_one_period_after_its_clock():
    sc = short()
    w, out, now = started(sc, partial(PacedLockstepBarrier, speed=2.0))
    period = sc.dt / 2.0
    answer(w, sc, 0)
    assert not out.of(wire.Applied), "everything is in, but the period is not over"
    assert w.deadline() == pytest.approx(50.0 + period)
    now.t = 50.0 + period
    w.on_time()
    assert [a.k for a in out.of(wire.Applied)] == [0] and [c.k for c in out.of(wire.Clock)] == [0, 1]
    answer(w, sc, 1)
    assert w.deadline() == pytest.approx(now.t + period)  # tick 1 gets its own period


def test_ticks_keep_their_slots_when_handling_takes_time():
    sc = short()
    w, out, now = started(sc, partial(PacedLockstepBarrier, speed=1.0))
    for k in range(5):
        answer(w, sc, k)
        now.t = w.deadline()
        w.on_time()
        now.t += 0.003  # what handling the tick and the next clock takes
    assert [a.k for a in out.of(wire.Applied)] == [0, 1, 2, 3, 4]
    answer(w, sc, 5)
    assert w.deadline() == pytest.approx(50.0 + 6 * sc.dt), "the slots do not drift by the handling time"


def test_a_slow_tick_ends_when_everything_is_in_and_the_next_gets_a_full_period():
    sc = short()
    w, out, now = started(sc, partial(PacedLockstepBarrier, speed=1.0))
    now.t = 50.5  # fifty periods later the controls come in: the tick ends at once
    answer(w, sc, 0)
    assert [a.k for a in out.of(wire.Applied)] == [0]
    answer(w, sc, 1)
    assert w.deadline() == pytest.approx(50.5 + sc.dt), "no racing to catch up"


def test_the_deadline_judges_as_in_the_lockstep():
    sc = short()
    w, out, now = started(sc, partial(PacedLockstepBarrier, speed=1.0))
    answer(w, sc, 0, robots=[1, 2, 3])
    assert w.deadline() == pytest.approx(50.0 + 2.0)  # robot 4 is missing: the deadline, not the pace
    now.t = 52.0
    w.on_time()
    assert out.of(wire.Applied)[0].u[3] == (0.0, 0.0) and not w.alive[3]
    assert [e.detail["robot"] for e in out.events("fault")] == [4]


def test_paced_and_unpaced_worlds_send_the_same_messages():
    sc = short(0.1)
    sent = []
    for barrier in (LockstepBarrier, partial(PacedLockstepBarrier, speed=0.5)):
        w, out, now = started(sc, barrier)
        for k in range(sc.ticks):
            answer(w, sc, k, robots=None if k != 3 else [1, 2, 4])  # robot 3 misses tick 3
            if w.k == k:  # waiting: for the pace, or for robot 3 until the deadline
                now.t = w.deadline()
                w.on_time()
        assert w.reason == "completed"
        sent.append(([(key, wire.encode(m)) for key, m in out.sent if not isinstance(m, wire.Report)], w.drive.sha.hexdigest()))
        assert (w.report().extra.get("pace") or {}).get("held_ticks", 0) == (0 if barrier is LockstepBarrier else sc.ticks - 1)
    assert sent[0] == sent[1]


def test_speed_without_realtime_paces_the_world_process():
    args = build_parser().parse_args(["world", "--run", "r", "--speed", "0.5"])
    assert role_config(args).extra["pace"] == 0.5 and "speed" not in role_config(args).extra
    rt = build_parser().parse_args(["world", "--run", "r", "--realtime", "--speed", "0.5"])
    assert role_config(rt).extra["speed"] == 0.5 and "pace" not in role_config(rt).extra
    world = next(s for s in plan("paper", 4, run="r", connect="tcp/127.0.0.1:7447", out="o", pace=0.5) if s.role == "world")
    assert world.argv[-2:] == ("--speed", "0.5") and "--realtime" not in world.argv
    with pytest.raises(ValueError, match="pace is the lockstep's"):
        plan("paper", 4, run="r", connect="tcp/127.0.0.1:7447", out="o", pace=0.5, realtime={"speed": 1.0})
