"""The real-time world without Zenoh: a fake clock, controls fed by hand, and what it applies.

Each test drives a world with the real-time tick barrier the way the process loop does (handle an item, call
``on_time`` at the deadline) with a clock the test moves, so no timing is measured here.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from chatterfree.agents.leader import Leader, LeaderConfig
from chatterfree.consensus.scenario import load_scenario, parse_scenario
from chatterfree.orchestrator.cli import main
from chatterfree.orchestrator.launch.plan import plan
from chatterfree.transport import keys, wire
from chatterfree.transport.link import PUT, Item
from chatterfree.world.lockstep import World, WorldConfig
from chatterfree.world.realtime import RealtimeConfig, distribution_ms, realtime_world
from support.roles import Clock, Outbox

RUN = "rt"


def short(duration: float = 0.2):
    text = re.sub(r"(?m)^duration = .*$", f"duration = {duration!r}", load_scenario("paper").source)
    return parse_scenario(text, "<paper short>")


def item(tag: str, key: str, msg: wire.Message, source: str | None) -> Item:
    return Item(tag, key, wire.encode(msg), source, 0)


def token(role: str, rid: int, zid: str) -> Item:
    return Item("alive", keys.alive(RUN, role, rid, zid), PUT, None, 0)


def ref(sc, k: int) -> Item:
    row = Leader(LeaderConfig(run=RUN), sc, Outbox()).ref[k]
    msg = wire.leader(k, row[:3], row[3:5], sc.formation.leader((row[0], row[1], row[2]), (row[3], row[4]))[1])
    return item("leader", keys.leader(RUN), msg, "b0")


def control(i: int, k: int, u=(0.5, 0.1)) -> Item:
    return item("control", keys.control(RUN, i), wire.control(k, i, u), f"d{i}")


def joined(w: World, out: Outbox, now: Clock, sc) -> tuple[World, Outbox, Clock]:
    """``w`` after the leader's and every follower's token and the reference of tick 0: tick 0 is out."""
    w.handle(token("leader", 0, "b0"))
    for i in range(1, sc.n + 1):
        w.handle(token("follower", i, f"d{i}"))
    w.handle(ref(sc, 0))
    assert [c.k for c in out.of(wire.Clock)] == [0]
    return w, out, now


def started(sc, speed: float = 1.0, max_missed: int | None = None):
    out, now = Outbox(), Clock(50.0)
    return joined(realtime_world(WorldConfig(run=RUN, record=False), sc, out, now=now, realtime=RealtimeConfig(speed, max_missed)),
                  out, now, sc)


def boundary(w: World, now: Clock, sc, *, with_ref: bool = True) -> wire.Applied:
    """Move the clock to the tick's boundary and let the world judge."""
    if with_ref:
        w.handle(ref(sc, w.k + 1))
    now.t = w.deadline()  # type: ignore[assignment]
    w.on_time()
    return w.out.of(wire.Applied)[-1]  # type: ignore[attr-defined]


def test_the_world_waits_for_nobody_and_holds_what_is_missing():
    sc = short()
    w, out, now = started(sc)
    assert w.deadline() == pytest.approx(now.t + sc.dt)  # one period of the wall clock per tick
    for i in (1, 2, 3):
        w.handle(control(i, 0, (0.5 + i, 0.1)))
    w.handle(ref(sc, 1))
    assert not out.of(wire.Applied), "a tick ends at its boundary, not when the controls are in"
    a0 = boundary(w, now, sc, with_ref=False)
    assert a0.source == ("on_time", "on_time", "on_time", "stopped") and a0.control_tick == (0, 0, 0, None)
    assert a0.cmd[3] is None and a0.u[3] == (0.0, 0.0)
    # tick 1: robot 4's control of tick 0 comes in late and is applied; robot 1 says nothing
    w.handle(control(4, 0, (0.7, 0.2)))
    for i in (2, 3):
        w.handle(control(i, 1))
    a1 = boundary(w, now, sc)
    assert a1.source == ("held", "on_time", "on_time", "late") and a1.control_tick == (0, 1, 1, 0)
    assert a1.u[0] == a0.u[0] and a1.u[3] == (0.7, 0.2) and a1.cmd[0] is None and a1.cmd[3] is None
    # tick 2: robot 4 again nothing new: its late control is held
    a2 = boundary(w, now, sc)
    assert a2.source[3] == "held" and a2.control_tick[3] == 0 and a2.u[3] == (0.7, 0.2)
    rep = w.report().extra["realtime"]
    r4 = rep["per_robot"][3]
    assert r4["late_arrivals"] == 1 and r4["applied"] == {"on_time": 0, "late": 1, "held": 1, "stopped": 1}
    assert rep["per_robot"][1]["applied"]["on_time"] == 2 and not w.members.faulted


def test_a_tick_with_every_control_in_still_closes_at_its_boundary():
    """Everything of tick k in early: the next wake-up is the boundary, not the lockstep's grace for a late leader."""
    sc = short()
    w, out, now = started(sc, speed=2.0)
    t0 = now.t
    for k in range(3):
        for i in range(1, sc.n + 1):
            w.handle(control(i, k))
        w.handle(ref(sc, k + 1))
        assert w.deadline() == pytest.approx(t0 + (k + 1) * sc.dt / 2.0)
        now.t = w.deadline()  # type: ignore[assignment]
        w.on_time()
    assert [a.k for a in out.of(wire.Applied)] == [0, 1, 2] and w.barrier.stats.overruns == 0


def test_control_age_is_the_time_from_clock_to_arrival():
    sc = short()
    w, out, now = started(sc)
    now.t += 0.003
    w.handle(control(1, 0))
    now.t += 0.004
    w.handle(control(2, 0))
    boundary(w, now, sc)
    now.t += 0.005
    w.handle(control(3, 0))  # late: 0.01 + 0.005 after clock 0
    ages = w.report().extra["realtime"]["per_robot"]
    assert ages[0]["control_age"]["median_ms"] == pytest.approx(3.0)
    assert ages[1]["control_age"]["max_ms"] == pytest.approx(7.0)
    assert ages[2]["control_age"]["max_ms"] == pytest.approx(15.0) and ages[2]["late_arrivals"] == 1
    assert ages[3]["control_age"]["count"] == 0


def test_a_robot_is_dead_only_after_max_missed_silent_ticks():
    sc = short()
    w, out, now = started(sc, max_missed=3)
    for k in range(6):
        for i in (1, 2, 3):
            w.handle(control(i, k))
        if k >= 1:
            w.handle(control(4, k - 1))  # robot 4 is always one tick behind: late, never silent
        boundary(w, now, sc)
    assert w.alive.all() and not [e for e in out.of(wire.Event) if e.type == "fault"]
    for _ in range(3):  # now robot 4 is silent
        for i in (1, 2, 3):
            w.handle(control(i, w.k))
        boundary(w, now, sc)
    faults = [e for e in out.of(wire.Event) if e.type == "fault"]
    assert [(e.detail["robot"], e.detail["cause"]) for e in faults] == [(4, "missed_ticks")]
    assert out.of(wire.Applied)[-1].source[3] == "stopped"
    w.handle(control(4, w.k - 2))  # it comes back (late): readmitted at the next tick
    boundary(w, now, sc)
    assert w.alive[3] and [e.type for e in out.of(wire.Event) if e.type == "rejoined"] == ["rejoined"]


def test_a_missing_reference_is_held_and_an_overrun_restarts_the_schedule():
    sc = short()
    w, out, now = started(sc, speed=2.0)
    assert w.barrier.period == pytest.approx(sc.dt / 2)
    boundary(w, now, sc, with_ref=False)  # the leader's reference of tick 1 did not come
    c1 = out.of(wire.Clock)[-1]
    assert c1.k == 1 and c1.leader == out.of(wire.Clock)[0].leader
    w.handle(ref(sc, 1))  # it comes, too late
    rep = w.report().extra["realtime"]
    assert rep["leader"] == {"held": 1, "late": 1}
    # the world stalls for three periods: one overrun, and tick 3 gets a full period from now
    w.handle(ref(sc, 2))
    now.t = w.deadline() + 3 * w.barrier.period  # type: ignore[operator]
    w.on_time()
    assert w.report().extra["realtime"]["world"]["overruns"] == 1
    assert w.deadline() == pytest.approx(now.t + w.barrier.period)


def test_a_control_handled_after_the_boundary_belongs_to_the_next_tick():
    sc = short()
    w, out, now = started(sc)
    w.handle(ref(sc, 1))
    now.t = w.deadline() + 1e-4  # type: ignore[operator]
    w.handle(control(1, 0))  # the loop had not judged yet: the boundary comes first
    a0 = out.of(wire.Applied)[0]
    assert a0.source[0] == "stopped" and w.k == 1
    a1 = boundary(w, now, sc)
    assert a1.source[0] == "late" and a1.control_tick[0] == 0


def test_distribution_in_ms():
    d = distribution_ms([0.001, 0.002, 0.003, 0.010])
    assert d["count"] == 4 and d["median_ms"] == pytest.approx(2.5) and d["max_ms"] == pytest.approx(10.0)
    assert distribution_ms([])["median_ms"] is None


def test_plan_gives_the_world_its_realtime_flags():
    services = plan("paper", 4, run="r", connect="tcp/127.0.0.1:7447", out="o", realtime={"speed": 2.0, "max_missed": 40})
    world = next(s for s in services if s.role == "world")
    assert world.argv[-5:] == ("--realtime", "--speed", "2", "--max-missed", "40")
    assert all("--realtime" not in s.argv for s in services if s.role != "world")


@pytest.mark.parametrize("argv, word", [
    (["run", "paper", "--max-missed", "5"], "--max-missed needs --realtime"),
    (["run", "paper", "--realtime", "--engine", "inproc"], "--realtime runs the co-simulation"),
    (["run", "paper", "--speed", "2", "--engine", "vectorized"], "--speed runs the co-simulation"),
    (["run", "paper", "--speed", "5000"], "at most 1000"),
    (["run", "paper", "--realtime", "--speed", "0"], "--speed"),
    (["run", "paper", "--realtime", "--speed", "5000"], "at most 1000"),
    (["run", "paper", "--realtime", "--max-missed", "0"], "--max-missed"),
])
def test_bad_realtime_flags_exit_2(argv, word, capsys, tmp_path):
    try:
        code = main(argv + ["--out", str(tmp_path / "o")])
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err
    assert word in err and len(err.strip().splitlines()) == 1


def test_realtime_applied_fields_round_trip():
    ctx = wire.Ctx(robots=2, edges=1)
    a = wire.applied(3, [[0.1, 0.0], [0.0, 0.0]], [None, None], source=["late", "stopped"], control_tick=[1, None])
    back = wire.decode(wire.encode(a), wire.Applied, ctx)
    assert back.source == ("late", "stopped") and back.control_tick == (1, None)
    bad = wire.to_map(a)
    bad["source"] = ["soon", "stopped"]
    import msgpack

    with pytest.raises(wire.WireError):
        wire.decode(msgpack.packb(bad), wire.Applied, ctx)
    assert np.isfinite(back.u).all()
