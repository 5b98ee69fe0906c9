"""The roles without Zenoh: feed them messages, check what they send.

The last tests wire World, Leader and Followers together through an in-memory bus (a queue
and key matching, nothing else) and check that the roles alone reproduce the in-process
engine's trajectory hash, faults and rejoins included.
"""

from __future__ import annotations

import collections
import dataclasses
import re
from dataclasses import dataclass

import pytest

from chatterfree.agents.follower import Follower, FollowerConfig
from chatterfree.agents.leader import Leader, LeaderConfig
from chatterfree.consensus.agent import FollowerController
from chatterfree.consensus.engine import run_inproc
from chatterfree.consensus.scenario import load_scenario, parse_scenario
from chatterfree.consensus.trace import trajectory_sha256
from chatterfree.runtime import exits
from chatterfree.runtime.role import Role
from chatterfree.transport import keys, wire
from chatterfree.transport.link import DELETE, PUT, Item
from chatterfree.world.lockstep import World, WorldConfig
from support.roles import Clock, Outbox

RUN = "unit"
ZID = {"world": "a0", "leader": "b0", "record": "c0", **{f"follower-{i}": f"d{i}" for i in range(1, 10)}}


def item(tag: str, key: str, msg: wire.Message | bytes, source: str | None = None) -> Item:
    payload = msg if isinstance(msg, bytes) else wire.encode(msg)
    return Item(tag, key, payload, source, 0)


def feed(role: Role, *items: Item) -> None:
    """What the process loop does: hand each item over, then the newest of the latest-only channels."""
    for it in items:
        role.handle(it)
    role.flush()


WORLD_TOKEN = Item("world", keys.alive(RUN, "world", 0, "a0"), PUT, None, 0)


def token(role: str, rid: int, zid: str, present: bool = True) -> Item:
    return Item("alive", keys.alive(RUN, role, rid, zid), PUT if present else DELETE, None, 0)


def short(name: str = "paper", duration: float = 0.5) -> object:
    text = re.sub(r"(?m)^duration = .*$", f"duration = {duration!r}", load_scenario(name).source)
    return parse_scenario(text, f"<{name} {duration} s>")


def started_world(sc, **kw) -> tuple[World, Outbox, Clock]:
    out, now = Outbox(), Clock()
    w = World(WorldConfig(run=RUN, deadline=2.0, **kw), sc, out, now=now)
    w.handle(token("leader", 0, "b0"))
    w.handle(token("record", 0, "c0"))
    for i in range(1, sc.n + 1):
        w.handle(token("follower", i, f"d{i}"))
    assert not out.of(wire.Clock), "tick 0 needs the leader's reference"
    w.handle(item("leader", keys.leader(RUN), leader_ref(sc, 0), "b0"))
    return w, out, now


def leader_ref(sc, k: int) -> wire.LeaderRef:
    lead = Leader(LeaderConfig(run=RUN), sc, Outbox())
    row = lead.ref[k]
    return wire.leader(k, row[:3], row[3:5], sc.formation.leader((row[0], row[1], row[2]), (row[3], row[4]))[1])


def control(i: int, k: int, u=(0.1, 0.2)) -> Item:
    return item("control", keys.control(RUN, i), wire.control(k, i, u), f"d{i}")


# ----------------------------------------------------------------------------- world
def test_world_waits_for_everyone_and_the_leader_then_sends_clock_0():
    sc = short()
    w, out, _ = started_world(sc)
    (c0,) = out.of(wire.Clock)
    assert c0.k == 0 and c0.poses == tuple(tuple(r.pose) for r in sc.robots)
    assert c0.leader == leader_ref(sc, 0).pose + leader_ref(sc, 0).vel and all(c0.alive)
    assert w.barrier.waiting == {1, 2, 3, 4} and w.waiting_on == "control"


def test_world_ends_a_tick_when_every_control_and_the_next_reference_are_in():
    sc = short()
    w, out, _ = started_world(sc)
    for i in (1, 2, 3, 4):
        w.handle(control(i, 0))
    assert not out.of(wire.Applied) and w.waiting_on == "leader"
    w.handle(item("leader", keys.leader(RUN), leader_ref(sc, 1), "b0"))
    (a0,) = out.of(wire.Applied)
    assert a0.k == 0 and a0.u == ((0.1, 0.2),) * 4 and a0.cmd == ((0.1, 0.2),) * 4
    assert [c.k for c in out.of(wire.Clock)] == [0, 1]


def test_world_refuses_controls_by_reason():
    sc = short()
    w, out, _ = started_world(sc)
    w.handle(control(1, 1))  # future
    w.handle(item("control", keys.control(RUN, 2), wire.control(0, 3, (0.0, 0.0)), "d2"))  # id on another key
    w.handle(item("control", keys.control(RUN, 1), b"\x00garbage"))
    w.handle(control(1, 0))
    w.handle(control(1, 0))  # the same robot twice
    assert w.rejected["future_tick"] == 1 and w.rejected["id_key_mismatch"] == 1 and w.rejected["not_msgpack"] == 1
    assert w.rejected["duplicate"] == 1 and w.barrier.waiting == {2, 3, 4}
    assert out.events("intrusion"), "a second control for the same tick is an intrusion"


def test_world_deadline_marks_only_the_late_robot_dead_after_draining():
    sc = short()
    w, out, now = started_world(sc)
    w.handle(item("leader", keys.leader(RUN), leader_ref(sc, 1), "b0"))
    for i in (1, 2, 4):
        w.handle(control(i, 0))
    now.t += 1.0
    w.on_time()
    assert not out.events("fault"), "before the deadline nothing is judged"
    now.t += 1.5
    w.on_time()
    (fault,) = out.events("fault")
    assert fault.detail == {"robot": 3, "tick": 0, "cause": "deadline"}
    (a0,) = out.of(wire.Applied)
    assert a0.cmd[2] is None and a0.u[2] == (0.0, 0.0)
    assert out.of(wire.Clock)[-1].alive == (True, True, False, True)


def drive_loop(w: World, now: Clock, script) -> None:
    """runtime.role.run on a script: each step is what one recv returns (an Item, or None after
    moving the clock); nothing is queued behind it. The loop ends when the script does."""
    from chatterfree.runtime.role import run

    steps = iter(script)

    def recv(wait_on, deadline):
        step = next(steps, None)
        if step is None:
            w.finish(w.exit_code)
            return None
        return step(deadline) if callable(step) else step

    run(w, recv, lambda: [], lambda tag: [], lambda: False)


@pytest.mark.parametrize("late, dead", [(0.0, [3, 4]), (1.0, [])])
def test_a_world_that_was_itself_away_does_not_charge_the_robots(late, dead):
    """The world stopped (SIGSTOP) while waiting: its loop notices the deadline ``late`` s after
    it fell, and the controls of robots 3 and 4 are still in the transport's receive path. A
    world that was there all along judges them late; one that was away gives them a whole
    deadline from its return, and takes them."""
    sc = short()
    w, out, now = started_world(sc)
    w.handle(item("leader", keys.leader(RUN), leader_ref(sc, 1), "b0"))
    w.handle(control(1, 0))
    w.handle(control(2, 0))

    def wake(deadline):
        now.t = deadline + late
        return None

    drive_loop(w, now, [wake, control(3, 0), control(4, 0)])
    assert [e.detail["robot"] for e in out.events("fault")] == dead
    assert out.of(wire.Applied)[0].cmd[2] == (None if dead else (0.1, 0.2))


@pytest.mark.parametrize("late, graces", [(0.2, [0.5, 0.5, 0.5, 0.5]), (1.0, [1.0, 1.0]), (5.0, [2.0])])
def test_an_absent_world_gives_back_what_it_was_away_at_most_one_deadline_per_tick(late, graces):
    """As long again as the world was found away, at least 0.5 s; in all at most one more
    deadline (2 s) per tick, then it judges."""
    sc = short()
    w, out, now = started_world(sc)
    first = w.deadline()
    seen = []

    def wake(deadline):
        seen.append((deadline, len(out.events("fault"))))
        now.t = deadline + late
        return None

    drive_loop(w, now, [wake] * 10)
    expected, t = [(first, 0)], first
    for g in graces:
        t += late + g
        expected.append((t, 0))
    assert seen[:len(expected)] == [(pytest.approx(d), n) for d, n in expected]
    assert seen[len(expected)][1] == 4, "judged at the wake after the credit ran out"
    assert [e.detail["robot"] for e in out.events("fault")][:4] == [1, 2, 3, 4]


def test_world_process_exit_then_rejoin_at_the_next_tick():
    sc = short()
    w, out, _ = started_world(sc)
    w.handle(token("follower", 2, "d2", present=False))
    assert [e.detail["cause"] for e in out.events("fault")] == ["process_exited"]
    w.handle(token("follower", 2, "e2"))  # a replacement controller
    for i in (1, 3, 4):
        w.handle(control(i, 0))
    w.handle(item("leader", keys.leader(RUN), leader_ref(sc, 1), "b0"))
    (rejoin,) = out.events("rejoined")
    assert rejoin.detail == {"robot": 2, "from_tick": 0, "to_tick": 1}
    assert out.of(wire.Clock)[-1].alive == (True, True, True, True)
    w.handle(control(2, 1))  # from the old session: not the robot's controller any more
    assert out.events("intrusion") and 2 in w.barrier.waiting
    w.handle(item("control", keys.control(RUN, 2), wire.control(1, 2, (0.0, 0.0)), "e2"))
    assert 2 not in w.barrier.waiting


def test_a_replacements_control_before_its_token_is_held_not_an_intrusion():
    """A control and its author's token travel on different paths: the replacement's first
    control can come while robot 2 has no controller. It is held, and judged once the token is
    in (a control of a dead robot: it rejoins at the next tick); nothing is an intrusion."""
    sc = short()
    w, out, _ = started_world(sc)
    w.handle(token("follower", 2, "d2", present=False))
    w.handle(item("control", keys.control(RUN, 2), wire.control(0, 2, (0.0, 0.0)), "e2"))  # before e2's token
    assert not out.events("intrusion") and not w.rejected.as_dict()
    w.handle(token("follower", 2, "e2"))
    assert not out.events("intrusion") and w.rejected.as_dict() == {"dead_robot": 1}
    for i in (1, 3, 4):
        w.handle(control(i, 0))
    w.handle(item("leader", keys.leader(RUN), leader_ref(sc, 1), "b0"))
    assert [e.detail for e in out.events("rejoined")] == [{"robot": 2, "from_tick": 0, "to_tick": 1}]


def test_a_control_from_a_session_that_never_announces_itself_is_an_intrusion_by_the_end():
    sc = short(duration=0.02)
    w, out, _ = started_world(sc)
    w.handle(token("follower", 2, "d2", present=False))
    w.handle(item("control", keys.control(RUN, 2), wire.control(0, 2, (9.0, 0.0)), "ee"))  # held: robot 2 has no controller
    assert not out.events("intrusion")
    for k in range(sc.ticks):
        for i in (1, 3, 4):
            w.handle(control(i, k))
        w.handle(item("leader", keys.leader(RUN), leader_ref(sc, k + 1), "b0"))
    assert w.reason == "completed"
    (intr,) = out.events("intrusion")
    assert intr.detail["key"] == "control/2" and intr.detail["source"] == "ee"
    assert w.rejected.as_dict() == {"not_from_controller": 1}
    assert all(a.u[1] == (0.0, 0.0) for a in out.of(wire.Applied))


def test_world_reports_a_second_live_controller_and_samples_on_its_own_keys():
    sc = short()
    w, out, _ = started_world(sc)
    w.handle(token("follower", 3, "ff"))
    (dup,) = out.events("duplicate_controller")
    assert dup.detail["robot"] == 3
    w.handle(item("own", keys.clock(RUN), b"forged", source="ee"))
    intr = out.events("intrusion")
    assert any(e.detail["key"] == "clock" and e.detail["source"] == "ee" for e in intr)


def test_world_takes_the_reference_only_from_the_leaders_session():
    sc = short()
    out, now = Outbox(), Clock()
    w = World(WorldConfig(run=RUN, deadline=2.0), sc, out, now=now)
    for i in range(1, sc.n + 1):
        w.handle(token("follower", i, f"d{i}"))
    w.handle(token("record", 0, "c0"))
    w.handle(item("leader", keys.leader(RUN), leader_ref(sc, 0), "b0"))  # before the leader's token: held
    assert not out.of(wire.Clock) and not w.rejected.as_dict()
    w.handle(token("leader", 0, "b0"))
    assert [c.k for c in out.of(wire.Clock)] == [0]
    forged = dataclasses.replace(leader_ref(sc, 1), pose=(99.0, 0.0, 0.0))
    w.handle(item("leader", keys.leader(RUN), forged, "ee"))  # first, from a stranger
    w.handle(item("leader", keys.leader(RUN), leader_ref(sc, 1), "b0"))
    for i in range(1, sc.n + 1):
        w.handle(control(i, 0))
    assert [c.k for c in out.of(wire.Clock)] == [0, 1]
    assert out.of(wire.Clock)[1].leader[:3] == leader_ref(sc, 1).pose
    assert w.rejected.as_dict() == {"not_from_leader": 1}
    (intr,) = out.events("intrusion")
    assert intr.detail["key"] == "leader" and intr.detail["source"] == "ee"


def test_world_start_up_timeout_names_who_never_came():
    sc = short()
    out, now = Outbox(), Clock()
    w = World(WorldConfig(run=RUN, startup_timeout=5.0), sc, out, now=now)
    w.handle(token("leader", 0, "b0"))
    now.t += 6.0
    w.on_time()
    (ev,) = out.events("startup_timeout")
    assert "follower/1" in ev.detail["missing"] and "record/0" in ev.detail["missing"]
    assert "the leader's reference of tick 0" in ev.detail["missing"]
    (done,) = out.of(wire.Done)
    assert done.reason == "startup_timeout" and done.code == exits.ABORTED
    assert not w.finished  # the leader is still there: a router stays until the others left
    w.handle(token("leader", 0, "b0", present=False))
    assert w.finished and w.exit_code == exits.ABORTED


def test_world_awaits_the_observers_started_with_the_run_before_tick_0_and_never_after():
    """``world --await viewer``: tick 0 waits for the viewer's token (a short run would otherwise end
    before a slow viewer joins); its leaving later ends nothing."""
    sc = short()
    w, out, _ = started_world(sc, awaited=("viewer",))
    assert not out.of(wire.Clock) and w.members.missing() == ["viewer/0"]
    w.handle(token("viewer", 0, "e0"))
    (c0,) = out.of(wire.Clock)
    w.handle(token("viewer", 0, "e0", present=False))
    for i in (1, 2, 3, 4):
        w.handle(control(i, 0))
    w.handle(item("leader", keys.leader(RUN), leader_ref(sc, 1), "b0"))
    assert [c.k for c in out.of(wire.Clock)] == [0, 1] and not out.events("fault") and not out.of(wire.Done)


def test_the_plan_makes_the_world_await_the_viewer_and_the_bridge_it_starts():
    from chatterfree.orchestrator.launch.plan import plan

    def world_argv(**kw) -> tuple[str, ...]:
        (world,) = [s for s in plan("paper", 2, run="p", connect="tcp/127.0.0.1:7447", out="/tmp/o", **kw) if s.role == "world"]
        return world.argv

    assert "--await" not in world_argv()
    argv = world_argv(viewer=("--save", "x.rrd"), ros2=())
    assert [argv[i + 1] for i, a in enumerate(argv) if a == "--await"] == ["viewer", "ros2"]
    for kw in ({"awaited": ("ros2",)}, {"ros2": (), "awaited": ("ros2",)}):  # run --await: a bridge started on its own
        argv = world_argv(**kw)
        assert [argv[i + 1] for i, a in enumerate(argv) if a == "--await"] == ["ros2"]


def test_world_leader_loss_ends_the_run_after_a_moment():
    sc = short()
    w, out, now = started_world(sc)
    w.handle(token("leader", 0, "b0", present=False))
    assert not out.of(wire.Done)
    now.t += 0.5
    w.on_time()
    (done,) = out.of(wire.Done)
    assert done.reason == "leader_lost" and w.reason == "leader_lost"
    now.t += 61.0
    w.on_time()  # the followers and the recorder never left: the world leaves at its grace's end
    assert w.finished


@pytest.mark.parametrize("duration, to_tick", [(0.05, 5), (1e300, None)])
def test_world_injection_takes_effect_at_the_next_tick(duration, to_tick):
    sc = short()
    w, out, _ = started_world(sc)
    w.handle(item("inject", keys.inject(RUN), wire.inject("c1", "drop", edge=[1, 2], duration=duration)))
    for i in (1, 2, 3, 4):
        w.handle(control(i, 0))
    w.handle(item("leader", keys.leader(RUN), leader_ref(sc, 1), "b0"))
    (ev,) = out.events("inject")
    assert ev.detail["from_tick"] == 1 and ev.detail["to_tick"] == (None if to_tick is None else 1 + to_tick)
    edge = sc.edge_list.index((1, 2))
    assert out.of(wire.Clock)[-1].edges_up[edge] is False


def test_world_refuses_an_injection_on_an_edge_it_does_not_have():
    sc = short()
    w, out, _ = started_world(sc)
    w.handle(item("inject", keys.inject(RUN), wire.inject("c2", "drop", edge=[1, 3], duration=1.0)))
    for i in (1, 2, 3, 4):
        w.handle(control(i, 0))
    w.handle(item("leader", keys.leader(RUN), leader_ref(sc, 1), "b0"))
    (ev,) = out.events("inject_refused")
    assert "1-3" in ev.detail["reason"] and not w.finished


# ----------------------------------------------------------------------------- follower and leader
def test_follower_sends_what_the_core_controller_computes():
    sc = short()
    w, wout, _ = started_world(sc)
    c0 = wout.of(wire.Clock)[0]
    out = Outbox()
    f = Follower(FollowerConfig(run=RUN, id=2), sc, out)
    feed(f, WORLD_TOKEN)
    feed(f, item("clock", keys.clock(RUN), c0, source="bb"))
    assert f.rejected["not_from_world"] == 1 and not out.of(wire.Control)
    feed(f, item("clock", keys.clock(RUN), c0, source="a0"))
    (ctl,) = out.of(wire.Control)
    ref = FollowerController(sc.agent_config(2))
    from chatterfree.consensus.topology import LinkState
    from chatterfree.consensus.views import leader_input, neighbour_inputs, neighbour_links

    state = LinkState(c0.segment, c0.edges_up, c0.pins_up)
    ew, pw = f.timeline.weights(0)
    nbs = neighbour_inputs(2, neighbour_links(f.timeline.edges, 2), state, ew, c0.alive, lambda j: c0.poses[j - 1], lambda j: None)
    expect = ref.step(c0.poses[1], nbs, leader_input(2, state, pw, c0.leader), c0.u0)
    assert ctl.k == 0 and ctl.id == 2 and ctl.u == (expect.v, expect.omega)
    feed(f, item("clock", keys.clock(RUN), c0, source="a0"))
    assert f.rejected["stale_tick"] == 1 and len(out.of(wire.Control)) == 1


def test_follower_ends_on_done_and_aborts_when_the_world_goes_without_one():
    sc = short()
    now = Clock()
    f = Follower(FollowerConfig(run=RUN, id=1), sc, Outbox(), now=now)
    feed(f, WORLD_TOKEN)
    done = wire.done(sc.ticks, "0" * 64, "completed", [r.pose for r in sc.robots], [0.0] * 5)
    feed(f, item("done", keys.done(RUN), wire.done(sc.ticks + 5, "0" * 64, "completed", [r.pose for r in sc.robots], [0.0] * 5), "a0"))
    assert not f.finished and f.rejected["future_tick"] == 1  # beyond the scenario: forged
    feed(f, item("done", keys.done(RUN), done, "ee"))
    assert not f.finished and f.rejected["not_from_world"] == 1  # not from the world's session
    feed(f, Item("world", keys.alive(RUN, "world", 0, "a0"), DELETE, None, 0))
    f.on_time()
    assert not f.finished
    now.t += 1.5
    f.on_time()
    assert f.finished and f.exit_code == exits.ABORTED


def test_follower_refuses_an_id_outside_the_scenario():
    from chatterfree.runtime.exits import UsageError

    with pytest.raises(UsageError, match="robots 1..4"):
        Follower(FollowerConfig(run=RUN, id=9), short(), Outbox())


def test_leader_sends_tick_0_when_it_sees_the_world_then_one_tick_ahead():
    sc = short()
    out = Outbox()
    lead = Leader(LeaderConfig(run=RUN), sc, out)
    feed(lead, WORLD_TOKEN)
    w, wout, _ = started_world(sc)
    feed(lead, item("clock", keys.clock(RUN), wout.of(wire.Clock)[0], "a0"))
    assert [m.k for m in out.of(wire.LeaderRef)] == [0, 1]
    assert out.of(wire.LeaderRef)[1] == leader_ref(sc, 1)


# ----------------------------------------------------------------------------- all together, in memory
@dataclass
class Member:
    name: str
    role: Role
    zid: str


class MemoryBus:
    """Delivers every sent message, in order, to the roles whose subscriptions match its key."""

    def __init__(self) -> None:
        self.members: list[Member] = []
        self.queue: collections.deque[tuple[str, str, bytes]] = collections.deque()
        self.log: list[tuple[str, str, bytes]] = []
        self.gone: set[int] = set()

    def add(self, name: str, build) -> Member:
        sender = self

        class Out:
            def send(self, key: str, msg: wire.Message) -> None:
                sender.queue.append((name, key, wire.encode(msg)))
                sender.log.append(sender.queue[-1])

        m = Member(name, build(Out()), ZID[name])
        self.members.append(m)
        return m

    @staticmethod
    def matches(expr: str, key: str) -> bool:
        pattern = "^" + re.escape(expr).replace(r"\*\*", ".*").replace(r"\*", "[^/]*") + "$"
        return re.match(pattern, key) is not None

    def announce(self, m: Member, present: bool = True) -> None:
        role, rid = (m.name.split("-") + ["0"])[:2]
        key = keys.alive(RUN, role, int(rid), m.zid)
        for other in self.members:
            for sub in other.role.subscriptions():
                if sub.mode == "tokens" and self.matches(sub.key_expr, key):
                    other.role.handle(Item(sub.tag, key, PUT if present else DELETE, None, 0))

    def history(self, m: Member) -> None:
        """What a liveliness subscription declared with history gets: every token alive now."""
        for other in self.members:
            if other is not m:
                role, rid = (other.name.split("-") + ["0"])[:2]
                key = keys.alive(RUN, role, int(rid), other.zid)
                for sub in m.role.subscriptions():
                    if sub.mode == "tokens" and self.matches(sub.key_expr, key):
                        feed(m.role, Item(sub.tag, key, PUT, None, 0))

    def pump(self, limit: int = 10_000_000) -> None:
        for _ in range(limit):
            if not self.queue:
                return
            name, key, payload = self.queue.popleft()
            zid = ZID[name]
            for m in self.members:
                if m.role.finished:
                    continue
                for sub in m.role.subscriptions():
                    if sub.mode == "tokens" or not self.matches(sub.key_expr, key):
                        continue
                    if sub.mode == "watch" and m.name == name:
                        continue  # watches see other sessions only
                    feed(m.role, Item(sub.tag, key, payload, zid, 0))
                if m.role.finished and id(m) not in self.gone:
                    self.gone.add(id(m))  # the process ends: its token goes with it
                    self.announce(m, present=False)
        raise AssertionError("the roles never went quiet")


def swarm(sc, names=None):
    bus = MemoryBus()
    world = bus.add("world", lambda out: World(WorldConfig(run=RUN, record=False), sc, out))
    bus.add("leader", lambda out: Leader(LeaderConfig(run=RUN), sc, out))
    for i in range(1, sc.n + 1):
        bus.add(f"follower-{i}", lambda out, i=i: Follower(FollowerConfig(run=RUN, id=i), sc, out))
    for m in bus.members:
        bus.announce(m)
    return bus, world


@pytest.mark.parametrize("name", ["paper", "lossy", "paper-switching", "apf-obstacles", "paper-limits", "delayed"])
def test_roles_alone_reproduce_the_inproc_hash(name):
    sc = short(name, duration=0.6)
    bus, world = swarm(sc)
    bus.pump()
    sent = bus.log
    assert world.role.finished and world.role.reason == "completed"
    import numpy as np

    clocks = [wire.decode(p, wire.Clock) for _n, k, p in sent if k == keys.clock(RUN)]
    done = next(wire.decode(p, wire.Done) for _n, k, p in sent if k == keys.done(RUN))
    poses = np.array([c.poses for c in clocks] + [done.poses])
    ref = run_inproc(sc)
    assert trajectory_sha256(poses) == trajectory_sha256(ref.poses) == done.sha256


def test_estimated_feedforward_in_memory_equals_inproc():
    text = re.sub(r'feedforward = "broadcast"', 'feedforward = "estimated"', short("paper", 0.6).source)
    sc = parse_scenario(text, "<estimated>")
    assert sc.feedforward == "estimated"
    bus, world = swarm(sc)
    bus.pump()
    ref = run_inproc(sc)
    assert world.role.drive.sha.hexdigest() == trajectory_sha256(ref.poses)


@pytest.mark.parametrize("feedforward", ["broadcast", "estimated"])
def test_delayed_roles_in_memory_equal_inproc(feedforward):
    """Delays from the world's clock, histories in the followers: the in-process run exactly."""
    text = short("paper", 0.8).source.replace('feedforward = "broadcast"', f'feedforward = "{feedforward}"')
    text += ('\n[topology.delay]\nmodel = "uniform"\nmin = 0\nmax = 7\nleader = 3\n'
             '[[topology.delay.links]]\nto = 2\nfrom = 1\nticks = 9\n')
    sc = parse_scenario(text, "<delayed in memory>")
    bus, world = swarm(sc)
    bus.pump()
    clocks = [wire.decode(p, wire.Clock) for _n, k, p in bus.log if k == keys.clock(RUN)]
    assert all(c.delays is not None and len(c.delays) == 2 * len(sc.edge_list) + sc.n for c in clocks)
    assert {c.delays[sc.edge_list.index((1, 2)) * 2 + 1] for c in clocks} == {9}  # 2 <- 1 is the second of edge (1, 2)
    ref = run_inproc(sc)
    assert world.role.reason == "completed" and world.role.drive.sha.hexdigest() == trajectory_sha256(ref.poses)
    undelayed = run_inproc(parse_scenario(text.split("\n[topology.delay]")[0], "<plain>"))
    assert trajectory_sha256(undelayed.poses) != trajectory_sha256(ref.poses)


def test_a_follower_without_the_clocks_delays_sends_nothing():
    text = short("paper", 0.5).source + '\n[topology.delay]\nmodel = "fixed"\nticks = 2\n'
    sc = parse_scenario(text, "<delayed>")
    plain = short("paper", 0.5)
    w, wout, _ = started_world(plain)  # a world that does not know the delay model
    out = Outbox()
    f = Follower(FollowerConfig(run=RUN, id=2), sc, out)
    feed(f, WORLD_TOKEN)
    feed(f, item("clock", keys.clock(RUN), wout.of(wire.Clock)[0], source="a0"))
    assert f.rejected["missing_delays"] == 1 and not out.of(wire.Control)


def test_a_replacement_follower_rejoins_in_memory():
    sc = short("paper", duration=0.6)
    bus, world = swarm(sc)
    f2 = next(m for m in bus.members if m.name == "follower-2")
    # run 20 ticks, then follower 2's process dies and a new one takes its place
    w: World = world.role  # type: ignore[assignment]
    while w.k < 20:
        try:
            bus.pump(limit=1)
        except AssertionError:  # one message delivered, more queued
            pass
    bus.announce(f2, present=False)
    bus.members.remove(f2)
    ZID["follower-2"] = "e2"
    new = bus.add("follower-2", lambda out: Follower(FollowerConfig(run=RUN, id=2), sc, out))
    bus.history(new)
    bus.announce(new)
    bus.pump()
    assert w.finished and w.reason == "completed"
    assert [o["robot"] for o in w.members.outages] == [2] and w.alive.all()
    ZID["follower-2"] = "d2"


# ----------------------------------------------------------------------------- resume
def builder_of(sc, sent, until: int):
    """What a recorder would have logged of ``sent`` before the world died at tick ``until``."""
    from chatterfree.recorder.tracebuild import TraceBuilder

    b = TraceBuilder(sc)
    for _name, key, payload in sent:
        for cls, k in ((wire.Clock, keys.clock(RUN)), (wire.Applied, keys.applied(RUN)), (wire.Event, keys.event(RUN))):
            if key == k:
                msg = wire.decode(payload, cls)
                if msg.k < until:
                    b.add(msg)
    return b


def loaded(sc, b):
    from chatterfree.recorder.runlog import LoadedRun
    from chatterfree.runtime.rejections import Rejections

    return LoadedRun(sc, b.finish(), b, None, Rejections())  # type: ignore[arg-type]


@pytest.mark.parametrize("name,ff", [("paper", "broadcast"), ("lossy", "broadcast"), ("paper-switching", "broadcast"),
                                     ("paper", "estimated")])
def test_a_world_resumed_from_the_log_goes_on_as_if_never_stopped(name, ff):
    from chatterfree.consensus.resume import ResumePoint
    from chatterfree.orchestrator.resume import resume_point

    text = re.sub(r'feedforward = "broadcast"', f'feedforward = "{ff}"', short(name, 0.6).source)
    sc = parse_scenario(text, f"<{name} {ff}>")
    bus, world = swarm(sc)
    bus.pump()
    full = world.role.drive.sha.hexdigest()
    cut = 37
    point = resume_point(loaded(sc, builder_of(sc, bus.log, cut + 1)))
    assert point.k == cut and ResumePoint.from_map(point.to_map(), sc.n) == point
    # a fresh swarm from the resume point: world and leader start at tick `cut`
    bus2 = MemoryBus()
    w2 = bus2.add("world", lambda out: World(WorldConfig(run=RUN, record=False, resume=point), sc, out))
    bus2.add("leader", lambda out: Leader(LeaderConfig(run=RUN, first_tick=cut), sc, out))
    for i in range(1, sc.n + 1):
        bus2.add(f"follower-{i}", lambda out, i=i: Follower(FollowerConfig(run=RUN, id=i), sc, out))
    for m in bus2.members:
        bus2.announce(m)
    bus2.pump()
    assert w2.role.finished and w2.role.reason == "completed"  # type: ignore[attr-defined]
    clocks = [wire.decode(p, wire.Clock) for _n, k, p in bus2.log if k == keys.clock(RUN)]
    done = next(wire.decode(p, wire.Done) for _n, k, p in bus2.log if k == keys.done(RUN))
    assert clocks[0].k == cut
    head = builder_of(sc, bus.log, cut).poses[:cut]
    import numpy as np

    assert trajectory_sha256(np.concatenate([head, [c.poses for c in clocks], [done.poses]])) == full == trajectory_sha256(run_inproc(sc).poses)
    tail = run_inproc(sc, start=point)  # the in-process engine from the same point
    assert trajectory_sha256(np.concatenate([head, tail.poses])) == full


def test_what_a_resume_cannot_restore_exactly_is_refused():
    from chatterfree.consensus.resume import ResumeRefused
    from chatterfree.orchestrator.resume import resume_point

    sc = short("paper", 0.3)
    bus, _world = swarm(sc)
    bus.pump()
    b = builder_of(sc, bus.log, 20)
    with pytest.raises(ResumeRefused, match="no complete tick"):
        resume_point(loaded(sc, builder_of(sc, bus.log, 1)))
    b.alive[19, 1] = False
    with pytest.raises(ResumeRefused, match=r"robots \[2\] were out of the run at tick 19"):
        resume_point(loaded(sc, b))
    done = builder_of(sc, bus.log, sc.ticks + 1)
    done.add(next(wire.decode(p, wire.Done) for _n, k, p in bus.log if k == keys.done(RUN)))
    with pytest.raises(ResumeRefused, match="the run completed"):
        resume_point(loaded(sc, done))
    est = parse_scenario(re.sub(r'feedforward = "broadcast"', 'feedforward = "estimated"', sc.source), "<estimated>")
    with pytest.raises(ResumeRefused, match="lacks the followers' feed-forward estimates"):
        resume_point(loaded(est, builder_of(est, bus.log, 20)))  # broadcast clocks carry no estimates
    delayed = short("delayed", 0.3)
    dbus, _dworld = swarm(delayed)
    dbus.pump()
    with pytest.raises(ResumeRefused, match="delay model"):
        resume_point(loaded(delayed, builder_of(delayed, dbus.log, 20)))
    wall = builder_of(sc, bus.log, 20)
    late = dataclasses.replace(wire.decode(next(p for _n, k, p in bus.log if k == keys.applied(RUN)), wire.Applied),
                               k=20, source=("on_time",) * sc.n, control_tick=(20,) * sc.n)
    assert wall.add(wire.decode(wire.encode(late), wire.Applied)) is None
    with pytest.raises(ResumeRefused, match="wall clock"):
        resume_point(loaded(sc, wall))


def test_a_stateful_user_law_in_memory_equals_inproc():
    """The event-triggered example: one instance per follower role holds its events, as in run_inproc."""
    from pathlib import Path

    example = Path(__file__).resolve().parents[2] / "examples" / "event-triggered.toml"
    sc = load_scenario(str(example)).with_changes({"duration": 1.0})
    bus, world = swarm(sc)
    bus.pump()
    assert world.role.finished and world.role.reason == "completed"
    assert world.role.drive.sha.hexdigest() == trajectory_sha256(run_inproc(sc).poses)
    from chatterfree.consensus.resume import ResumeRefused
    from chatterfree.orchestrator.resume import resume_point

    with pytest.raises(ResumeRefused, match="sampled"):  # its per-agent state is not in the log
        resume_point(loaded(sc, builder_of(sc, bus.log, 50)))


def test_realtime_world_in_memory_with_instant_delivery_equals_inproc():
    """Every control arrives before its boundary: the real-time world integrates what lockstep does."""
    from chatterfree.world.realtime import RealtimeConfig, realtime_world

    sc = short("paper", duration=0.3)
    now = Clock()
    bus = MemoryBus()
    world = bus.add("world", lambda out: realtime_world(WorldConfig(run=RUN, record=False), sc, out, now=now,
                                                        realtime=RealtimeConfig(speed=1.0)))
    bus.add("leader", lambda out: Leader(LeaderConfig(run=RUN), sc, out))
    for i in range(1, sc.n + 1):
        bus.add(f"follower-{i}", lambda out, i=i: Follower(FollowerConfig(run=RUN, id=i), sc, out))
    for m in bus.members:
        bus.announce(m)
    w: World = world.role  # type: ignore[assignment]
    for _ in range(sc.ticks + 1):
        bus.pump()
        if w.reason:
            break
        now.t = w.deadline()  # type: ignore[assignment]
        w.on_time()
    bus.pump()
    assert w.reason == "completed" and w.drive.sha.hexdigest() == trajectory_sha256(run_inproc(sc).poses)
    applied = [wire.decode(p, wire.Applied) for _n, k, p in bus.log if k == keys.applied(RUN)]
    assert len(applied) == sc.ticks and all(a.source == ("on_time",) * sc.n for a in applied)


def test_recorder_holds_the_worlds_samples_until_its_token_then_refuses_other_sessions(tmp_path):
    """The world may start before the recorder's token history query answers: its first clock
    and applied must wait for the world's token, not be refused as coming from a stranger."""
    from chatterfree.recorder.recorder import Recorder, RecorderConfig

    sc = short("paper", 0.3)
    bus, _world = swarm(sc)
    bus.pump()
    rec = Recorder(RecorderConfig(run=RUN, out=tmp_path, mcap=False, figures=False), sc, Outbox())
    world_samples = [(k, p) for n, k, p in bus.log if n == "world" and k in (keys.clock(RUN), keys.applied(RUN))][:6]
    tag = {keys.clock(RUN): "clock", keys.applied(RUN): "applied"}
    for k, p in world_samples[:4]:
        feed(rec, Item(tag[k], k, p, ZID["world"], 0))
    assert not rec.builder.clock_seen[0] and not rec.rejected.as_dict()
    feed(rec, token("world", 0, ZID["world"]))
    assert rec.builder.clock_seen[0] and rec.builder.clock_seen[1] and not rec.rejected.as_dict()
    k, p = world_samples[4]
    feed(rec, Item(tag[k], k, p, "e0", 0))  # the same bytes from another session
    assert rec.rejected.as_dict() == {"wrong_source": 1}
    feed(rec, *(Item(tag[k], k, p, ZID["world"], 0) for k, p in world_samples[4:]))
    assert rec.builder.clock_seen[2] and rec.rejected.as_dict() == {"wrong_source": 1}


# ----------------------------------------------------------------------------- the plant seam
def odom(i: int, pose, key: str | None = None) -> Item:
    import json

    return Item("plant.odom", key or f"robots/{i}/odom", json.dumps(list(pose)).encode(), "f0", 0)


def plant_world(sc, plant_now: Clock | None = None, **kw):
    from support.roles import ScriptedPlant

    out, now = Outbox(), plant_now or Clock()
    plant = ScriptedPlant(sc.n, now)
    w = World(WorldConfig(run=RUN, record=False, **kw), sc, out, now=now, plant=plant)
    w.handle(token("leader", 0, "b0"))
    for i in range(1, sc.n + 1):
        w.handle(token("follower", i, f"d{i}"))
    w.handle(item("leader", keys.leader(RUN), leader_ref(sc, 0), "b0"))
    return w, out, now, plant


def one_tick(w: World, sc, poses: dict[int, tuple[float, float, float]], u=(0.1, 0.2), robots=(1, 2, 3, 4)) -> None:
    """The robots in ``poses`` report where they are, ``robots`` send their control, the next reference comes."""
    for i, pose in poses.items():
        w.handle(odom(i, pose))
    for i in robots:
        w.handle(control(i, w.k, u))
    w.handle(item("leader", keys.leader(RUN), leader_ref(sc, w.k + 1), "b0"))


def test_a_plant_holds_tick_0_until_it_is_ready_then_gives_the_poses_and_takes_the_applied_controls():
    sc = short("paper-limits", 0.1)
    w, out, now, plant = plant_world(sc)
    subs = w.subscriptions()
    assert subs[-1].key_expr == "robots/*/odom" and not subs[-1].key_expr.startswith(keys.prefix(RUN))
    assert not out.of(wire.Clock), "every process and the reference are there, but the plant is not ready"
    for i in (1, 2, 3):
        w.handle(odom(i, (float(i), 0.0, 0.0)))
    w.handle(odom(0, (0.0, 0.0, 0.0), key="robots/x/odom"))
    w.handle(odom(9, (0.0, 0.0, 0.0)))
    assert not out.of(wire.Clock) and w.rejected["bad_odometry"] == 1 and w.rejected["unknown_robot"] == 1
    w.handle(odom(4, (4.0, 0.5, 1.0)))
    (c0,) = out.of(wire.Clock)
    assert c0.poses == ((1.0, 0.0, 0.0), (2.0, 0.0, 0.0), (3.0, 0.0, 0.0), (4.0, 0.5, 1.0))
    poses1 = {1: (1.5, 0.1, 0.0), 2: (2.5, 0.1, 0.0), 3: (3.5, 0.1, 0.0), 4: (4.5, 0.6, 1.0)}
    one_tick(w, sc, poses1, u=(50.0, 50.0))  # far beyond [limits]
    (a0,) = out.of(wire.Applied)
    assert plant.applied == [(0, [list(u) for u in a0.u])], "the plant gets exactly what was applied"
    assert all(abs(v) <= sc.limits.v_max and abs(om) <= sc.limits.omega_max for v, om in a0.u)
    assert a0.cmd[0] == (50.0, 50.0) and a0.u[0] != (50.0, 50.0)
    assert out.of(wire.Clock)[1].poses == tuple(poses1.values()), "tick 1's poses are the plant's, not an integration"


def test_a_robot_the_plant_cannot_drive_is_out_like_a_dead_follower_and_rejoins_when_it_can():
    sc = short("paper", 0.5)
    w, out, now, plant = plant_world(sc)
    here = {i: (float(i), 0.0, 0.0) for i in range(1, 5)}
    without_3 = {i: p for i, p in here.items() if i != 3}
    for i, pose in here.items():
        w.handle(odom(i, pose))
    for _ in range(3):
        one_tick(w, sc, here)
    now.t += 1.5  # robot 3's odometry stops; the others keep coming
    one_tick(w, sc, without_3)
    k_out = w.k
    (fault,) = out.events("fault")
    assert fault.detail == {"robot": 3, "tick": k_out, "cause": "odometry_stale"}
    assert out.of(wire.Clock)[-1].alive == (True, True, False, True) and w.barrier.waiting == {1, 2, 4}
    one_tick(w, sc, without_3)  # its follower still speaks: counted, not readmitted while the plant cannot drive it
    assert w.rejected["dead_robot"] == 1 and not out.events("rejoined")
    assert out.of(wire.Applied)[-1].u[2] == (0.0, 0.0) and plant.applied[-1][1][2] == [0.0, 0.0]
    one_tick(w, sc, here)  # its odometry is back (and its control of this tick is refused: it was out)
    (rejoin,) = out.events("rejoined")
    assert rejoin.detail == {"robot": 3, "from_tick": k_out, "to_tick": w.k}
    assert out.of(wire.Clock)[-1].alive == (True,) * 4
    while not w.reason:
        one_tick(w, sc, here)
    (done,) = out.of(wire.Done)
    assert done.reason == "completed" and done.code == exits.DEGRADED and plant.stopped == ["completed"]
    rep = out.of(wire.Report)[-1]
    assert rep.extra["outages"] == [{"robot": 3, "from_tick": k_out, "to_tick": rejoin.detail["to_tick"]}]
    assert set(rep.extra["plant"]["pose_age_s"]) == {"1", "2", "3", "4"}


@pytest.mark.parametrize("end", ["startup_timeout", "interrupted", "leader_lost", "closed"])
def test_every_end_of_the_run_stops_the_plant_once(end):
    sc = short("paper", 0.5)
    w, out, now, plant = plant_world(sc, startup_timeout=5.0)
    if end == "startup_timeout":
        w.handle(odom(1, (0.0, 0.0, 0.0)))
        now.t += 6.0
        w.on_time()
        (ev,) = out.events("startup_timeout")
        assert ev.detail["missing"] == ["odometry of robot 2", "odometry of robot 3", "odometry of robot 4"]
        assert out.of(wire.Done)[0].code == exits.ABORTED
    else:
        for i in range(1, 5):
            w.handle(odom(i, (float(i), 0.0, 0.0)))
        assert out.of(wire.Clock)
        if end == "interrupted":
            w.stop()  # SIGINT or SIGTERM
            assert out.of(wire.Done)[0].code == exits.INTERRUPTED
        elif end == "leader_lost":
            w.handle(token("leader", 0, "b0", present=False))
            now.t += 0.5
            w.on_time()
        else:
            assert not plant.stopped
    w.close()  # the process leaves (after the loop, or on an error in it)
    w.close()
    assert plant.stopped == [end]


def test_the_realtime_barrier_drives_a_plant_through_the_same_seam():
    from chatterfree.world.realtime import RealtimeConfig, realtime_world
    from support.roles import ScriptedPlant

    sc = short("paper", 0.1)
    out, now = Outbox(), Clock()
    plant = ScriptedPlant(sc.n, now, stale_after=0.05)
    w = realtime_world(WorldConfig(run=RUN, record=False), sc, out, now=now, realtime=RealtimeConfig(), plant=plant)
    for who in [token("leader", 0, "b0"), *(token("follower", i, f"d{i}") for i in range(1, 5)),
                item("leader", keys.leader(RUN), leader_ref(sc, 0), "b0"), *(odom(i, (float(i), 0.0, 0.0)) for i in range(1, 5))]:
        w.handle(who)
    for k in range(3):
        for i in range(1, 5):
            w.handle(odom(i, (float(i), 0.1 * k, 0.0)))
            w.handle(control(i, k))
        w.handle(item("leader", keys.leader(RUN), leader_ref(sc, k + 1), "b0"))
        now.t = w.deadline()  # type: ignore[assignment]
        w.on_time()
    assert [k for k, _u in plant.applied] == [0, 1, 2] and out.of(wire.Clock)[-1].poses[0] == (1.0, 0.2, 0.0)
    assert [a.source for a in out.of(wire.Applied)] == [("on_time",) * 4] * 3
    rep = w.report().extra
    assert "realtime" in rep and "plant" in rep and not out.events("fault")


def test_inputs_outside_the_run_reach_the_loop_bounded_and_without_waking_it():
    """runtime.inputs on a stand-in Link: a key outside the run is subscribed on the session with
    a callback that only appends; the loop takes its samples first, then waits on the Link for at
    most OUTSIDE_POLL_S."""
    import time

    from chatterfree.runtime.inputs import OUTSIDE_POLL_S, Inputs
    from chatterfree.runtime.role import Sub

    class Sample:
        def __init__(self, key: str, payload: bytes) -> None:
            self.key_expr, self.source_info, self.attachment = key, None, None
            self.payload = type("P", (), {"to_bytes": lambda _s: payload})()

    class Session:
        def __init__(self) -> None:
            self.subscribers: dict[str, object] = {}

        def declare_subscriber(self, key: str, callback) -> object:
            self.subscribers[key] = callback
            return object()

    class StandIn:
        run_id = RUN

        def __init__(self) -> None:
            self.session, self.waits, self.declared = Session(), [], []

        def channel(self, key, tag, **kw) -> None:
            self.declared.append((key, tag))

        def recv(self, wait_on, deadline):
            self.waits.append(deadline)
            return None

        def drain(self) -> list:
            return []

    link = StandIn()
    inputs = Inputs(link).declare([Sub(keys.clock(RUN), "clock", "ring"), Sub("robots/*/odom", "odom", "ring", capacity=2)])  # type: ignore[arg-type]
    assert link.declared == [(keys.clock(RUN), "clock")] and list(link.session.subscribers) == ["robots/*/odom"]
    deliver = link.session.subscribers["robots/*/odom"]
    for n in range(3):
        deliver(Sample(f"robots/{n}/odom", b"%d" % n))  # type: ignore[operator]
    assert inputs.dropped_outside == 1
    first = inputs.recv("clock", None)
    assert first is not None and first.key == "robots/1/odom" and first.tag == "odom"  # the ring kept the newest two
    assert [it.payload for it in inputs.drain()] == [b"2"]
    t0 = time.monotonic()
    assert inputs.recv("clock", t0 + 60.0) is None and t0 <= link.waits[-1] <= time.monotonic() + OUTSIDE_POLL_S
    with pytest.raises(ValueError, match="samples only"):
        Inputs(link).declare([Sub("robots/*", "t", "tokens")])  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- the tools' watches on the role loop
def world_clock(sc, k: int) -> wire.Clock:
    w, wout, _ = started_world(sc)
    return dataclasses.replace(wout.of(wire.Clock)[0], k=k)


def test_serve_watches_the_run_and_leaves_with_its_code_once_everyone_is_gone(capsys):
    from chatterfree.orchestrator.launch.serve import ServedConfig, ServeWatch

    sc = short()
    now = Clock()
    config = ServedConfig(sc, record=True)
    sw = ServeWatch(RUN, sc, config, idle_timeout=120.0, grace=60.0, now=now)
    assert [s.tag for s in sw.subscriptions()] == ["done", "clock", "alive"]
    for who in (token("world", 0, "a0"), token("leader", 0, "b0")):
        feed(sw, who)
    done = wire.done(sc.ticks, "0" * 64, "completed", [r.pose for r in sc.robots], [0.0] * 5, exits.DEGRADED)
    feed(sw, item("done", keys.done(RUN), b"\x00bad", "a0"), item("done", keys.done(RUN), done, "ee"))
    assert sw.done is None and "ignored a malformed done message" in capsys.readouterr().out
    feed(sw, item("done", keys.done(RUN), done, "a0"))
    assert sw.done == done and not sw.finished
    assert wire.decode(config(), wire.RunConfig).settings["over"] == "completed"  # a process started late ends at once
    feed(sw, token("leader", 0, "b0", present=False))
    assert not sw.finished  # the world is still there
    feed(sw, token("world", 0, "a0", present=False))
    assert sw.finished and sw.exit_code == exits.DEGRADED
    assert "done after" in capsys.readouterr().out


@pytest.mark.parametrize("how, code, said", [
    ("idle", exits.ABORTED, "no world appeared for 120 s"),
    ("world_lost", exits.ABORTED, "the world left without announcing done"),
    ("signal", exits.INTERRUPTED, "interrupted"),
    ("signal_after_done", exits.OK, "stopped while the others were leaving"),
    ("grace", exits.OK, "still alive 60 s after the end: alive/leader/0/b0"),
])
def test_serve_ends_by_reason(how, code, said, capsys):
    from chatterfree.orchestrator.launch.serve import ServedConfig, ServeWatch

    sc = short()
    now = Clock()
    sw = ServeWatch(RUN, sc, ServedConfig(sc, record=True), idle_timeout=120.0, grace=60.0, now=now)
    done = wire.done(sc.ticks, "0" * 64, "completed", [r.pose for r in sc.robots], [0.0] * 5, exits.OK)
    if how != "idle":
        feed(sw, token("world", 0, "a0"), token("leader", 0, "b0"))
    if how in ("signal_after_done", "grace"):
        feed(sw, item("done", keys.done(RUN), done, "a0"))
    if how == "world_lost":
        feed(sw, token("world", 0, "a0", present=False), token("leader", 0, "b0", present=False))
        now.t += 0.5
        sw.on_time()
        assert not sw.finished  # its done may still be on its way
    if how.startswith("signal"):
        sw.stop()
    else:
        now.t = sw.deadline()  # type: ignore[assignment]
        sw.on_time()
    assert sw.finished and sw.exit_code == code
    assert said in capsys.readouterr().out


def test_the_live_view_draws_the_newest_tick_at_most_max_fps_and_ends_with_done():
    from chatterfree.orchestrator.view.live import LiveConfig, LiveFollow, LiveViewer
    from chatterfree.runtime.process import Connection, RunSetup

    sc = short()
    now = Clock()
    viewer = LiveViewer(RunSetup(sc, wire.run_config(sc.source, sc.origin, record=True, settings={})))
    lf = LiveFollow(viewer, LiveConfig(Connection(run=RUN), max_fps=10.0), RUN, now=now)
    assert [s.tag for s in lf.subscriptions()] == ["clock", "applied", "event", "done", "world"]
    feed(lf, item("clock", keys.clock(RUN), world_clock(sc, 0), "a0"))  # the first frame is due at once
    for k in (1, 2, 3):
        feed(lf, item("clock", keys.clock(RUN), world_clock(sc, k), "a0"))  # before the next frame: only the newest stays
    assert viewer.stats.frames == 1 and lf.deadline() == pytest.approx(now.t + 0.1)
    now.t += 0.1
    lf.on_time()
    lf.flush()
    assert (viewer.stats.frames, viewer.stats.last_tick, viewer.stats.dropped) == (2, 3, 2)
    feed(lf, item("event", keys.event(RUN), wire.event(3, "fault", "error", {"robot": 2}), "a0"))
    assert viewer.stats.events == 1
    feed(lf, item("done", keys.done(RUN), wire.done(9, "0" * 64, "completed", [r.pose for r in sc.robots], [0.0] * 5), "a0"))
    assert lf.finished and lf.exit_code == exits.OK and viewer.stats.done and viewer.stats.last_tick == 9


def test_the_live_view_ends_a_moment_after_the_world_goes_or_when_the_run_is_silent(capsys):
    from chatterfree.orchestrator.view.live import LiveConfig, LiveFollow, LiveViewer
    from chatterfree.runtime.process import Connection, RunSetup

    sc = short()
    for gone in (True, False):
        now = Clock()
        viewer = LiveViewer(RunSetup(sc, wire.run_config(sc.source, sc.origin, record=True, settings={})))
        lf = LiveFollow(viewer, LiveConfig(Connection(run=RUN), idle_timeout=30.0), RUN, now=now)
        if gone:
            feed(lf, Item("world", keys.alive(RUN, "world", 0, "a0"), DELETE, None, 0))
            assert lf.deadline() == pytest.approx(now.t + 1.0)
        now.t = lf.deadline()  # type: ignore[assignment]
        lf.on_time()
        assert lf.finished and lf.exit_code == exits.OK
    assert "no message of run 'unit' for 30 s" in capsys.readouterr().out


def test_the_observer_waits_for_a_tick_or_the_end_on_the_role_loop():
    from chatterfree.orchestrator.observe import Watch
    from chatterfree.runtime.role import run

    sc = short()
    now = Clock()
    watch = Watch(RUN, now=now)
    queue = collections.deque([item("clock", keys.clock(RUN), world_clock(sc, k), "a0") for k in (3, 7, 5)])

    def recv(wait_on, deadline):
        if queue:
            return queue.popleft()
        now.t = deadline
        return None

    watch.until(lambda: watch.tick >= 7, now.t + 5.0)
    run(watch, recv, lambda: [], lambda tag: [], lambda: False)
    assert watch.tick == 7 and len(queue) == 1  # it stopped as soon as tick 7 was seen
    watch.until(lambda: watch.done is not None, now.t + 5.0)
    run(watch, recv, lambda: [], lambda tag: [], lambda: False)
    assert watch.done is None and watch.tick == 7 and now.t == pytest.approx(105.0)  # the time ran out
