"""The world: the lockstep tick master that drives every unicycle.

Tick k, in :meth:`World.begin_tick` and :meth:`World.end_tick`:

1. injected link commands that arrived before tick k take effect, dead robots with a
   controller again rejoin; the topology timeline gives the link state of tick k;
2. publish ``clock`` k: the poses the plant gives for tick k, the link state, the robots
   alive, the leader's reference of tick k (and, in the estimated feed-forward mode, every
   follower's estimate of tick k-1; with a delay model, the delay d_ij(k) of every link);
3. the tick barrier decides what the tick waits for and when it is judged: in lockstep the
   control of tick k of every live robot until the deadline, and the leader's reference of
   tick k+1 (``world/barrier.py``); in real time the tick's wall-clock boundary
   (``world/realtime.py``). A control of another tick, of a dead robot, or a second one for
   the same tick is refused and counted;
4. apply the policy (robots without a control stop) and the actuator limits, publish
   ``applied`` k, hand the applied controls to the plant (``runtime/plant.py``; by default the
   exact unicycle step), and begin tick k+1.

Who takes part, and which robot is out or rejoins, is ``world/membership.py``; the end of
the run, ``world/ending.py``. A robot whose controller's token disappears, that misses the
deadline, or that the plant cannot drive, is marked dead and stops. A controller that
announces itself for a dead robot is readmitted at the next tick (``rejoined``). The world
also watches its own keys: a sample on them from another session, or a control from a
session that is not the robot's controller, is an ``intrusion``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import partial

from chatterfree.consensus.resume import ResumePoint, ResumeRefused
from chatterfree.consensus.scenario import Scenario
from chatterfree.runtime import exits
from chatterfree.runtime.intrusions import Intrusions
from chatterfree.runtime.process import RoleConfig, RunSetup, run_process
from chatterfree.runtime.role import Outbox, Role, Sub
from chatterfree.runtime.say import say
from chatterfree.transport import keys, wire
from chatterfree.transport.link import Item, Link

from .barrier import LockstepBarrier, PacedLockstepBarrier, TickBarrier
from .drive import Drive, Start
from .ending import RunEnd
from .links import Links
from .membership import Membership
from .plant import Plant

__all__ = ["WorldConfig", "World", "BarrierFactory", "main"]

BarrierFactory = Callable[..., TickBarrier]  # (sc, deadline, now, *, first_tick, hats) -> barrier


@dataclass(frozen=True)
class WorldConfig:
    run: str
    deadline: float = 2.0
    startup_timeout: float = 30.0
    record: bool = True  # a recorder takes part: wait for it before tick 0
    awaited: tuple[str, ...] = ()  # observers of the run (viewer, ros2) whose token tick 0 waits for
    resume: ResumePoint | None = None  # go on from there instead of tick 0


class World(Role):
    role = "world"

    def __init__(self, cfg: WorldConfig, sc: Scenario, out: Outbox, *, now: Callable[[], float] = time.monotonic,
                 observed: Callable[[str], bool] = lambda key: False, barrier: BarrierFactory = LockstepBarrier,
                 plant: Plant | None = None) -> None:
        super().__init__(out, wire.Ctx(robots=sc.n, edges=len(sc.edge_list)), now)
        self.cfg, self.sc, self.run_id = cfg, sc, cfg.run
        start = Start.of(sc, cfg.resume)
        self.barrier = barrier(sc, cfg.deadline, now, first_tick=start.k, hats=start.hats)
        self.links = Links(sc, self.event, cfg.resume)
        self.members = Membership(cfg.run, sc.n, record=cfg.record, alive=start.alive, event=self.event, now=now,
                                  startup_timeout=cfg.startup_timeout, awaited=cfg.awaited)
        self.alive = self.members.alive
        self.drive = Drive(sc, cfg.run, out, start, plant, observed=observed, event=self.event)
        self.plant = self.drive.plant
        self.ending = RunEnd(cfg.run, out, now)
        self.intrusions = Intrusions(cfg.run, self.event)
        self.on("control", wire.Control, self.on_control)
        self.on("leader", wire.LeaderRef, self.on_leader)
        self.on("inject", wire.Inject, lambda msg, item: self.links.inject(msg))
        self.on_tokens("alive", self.on_token)
        self.on_raw("own", lambda item: self.intrusions.count(item.key, item.source, "a message on a key only the world publishes"))
        for sub in self.plant.subscriptions():
            self.on_raw(sub.tag, self.on_plant)

    @property
    def k(self) -> int:  # the tick in progress; -1 during start-up
        return self.barrier.k

    @property
    def reason(self) -> str:  # why the run ended, once it has
        return self.ending.reason

    def subscriptions(self) -> list[Sub]:
        return world_inputs(self.run_id, self.sc.n, self.barrier.leader_mode) + self.plant.subscriptions()

    def on_token(self, key: str, present: bool) -> None:
        change = self.members.on_token(key, present, self.k, over=bool(self.reason))
        if change is None:
            return
        for msg, item in change.released:
            self.on_leader(msg, item)
        for control, item in change.controls:
            self.on_control(control, item)
        if self.reason:
            self.maybe_leave()  # the run is over: who leaves now is no fault
            return
        if change.exited is not None:
            self.mark_dead(change.exited, "process_exited")
        self.maybe_begin()

    def maybe_begin(self) -> None:
        if self.k >= 0 or self.finished or self.reason:
            return
        first = self.barrier.first_tick
        if not self.members.missing() and self.barrier.has_reference(first) and not self.plant.missing():
            self.ending.started()
            self.begin_tick(first)

    def on_control(self, msg: wire.Control, item: Item) -> None:
        i = msg.id
        if self.members.own_control.get(item.key) != i:
            self.rejected.count("id_key_mismatch")
            return
        mine = self.members.controls(i, item.source)
        if not mine and not self.reason and self.members.hold_control(msg, item):
            return  # robot i has no controller yet: judged once a token for it arrives
        verdict = self.barrier.control(msg, mine=mine, alive=bool(self.alive[i - 1]))
        if verdict.rejoin:
            self.members.rejoining.add(i)
        if verdict.intrusion is not None:
            self.intrusions.count(item.key, item.source, verdict.intrusion)
        if verdict.reason is not None:
            self.rejected.count(verdict.reason)
        else:
            self.maybe_end_tick()

    def on_leader(self, msg: wire.LeaderRef, item: Item) -> None:
        if self.barrier.stale_reference(msg) or (vouched := self.members.vouch_leader(msg, item)) == "held":
            return
        if vouched == "refused":
            self.rejected.count("not_from_leader")
            self.intrusions.count(item.key, item.source, "a leader reference from a session that is not the leader's")
        elif (why := self.barrier.reference(msg)) is not None:
            self.rejected.count(why)
        elif self.k < 0:
            self.maybe_begin()
        else:
            self.maybe_end_tick()

    def on_plant(self, item: Item) -> None:
        why = self.plant.take(item)
        if why is not None:
            self.rejected.count(why)
        self.maybe_begin()

    def begin_tick(self, k: int) -> None:
        ref = self.barrier.begin(k)
        self.links.apply_pending(k)
        for i in self.members.admit(k, self.plant.faults()):
            self.barrier.discard(i)
        self.drive.clock(k, self.links.advance(), self.alive, ref, self.barrier.hats)
        self.barrier.open(k, self.alive)
        self.waiting_on = self.barrier.waiting_on()
        self.maybe_end_tick()

    def maybe_end_tick(self) -> None:
        if self.k < 0 or self.finished or self.reason:
            return
        if self.barrier.ready():
            self.end_tick()
        else:
            self.waiting_on = self.barrier.waiting_on()

    def end_tick(self) -> None:
        k = self.k
        self.drive.apply(k, self.barrier.commanded, self.alive, self.barrier.applied)
        if k + 1 >= self.sc.ticks:
            self.drive.leader_of(self.barrier.take_ref(k + 1))
            self.end_run("completed")
        else:
            self.begin_tick(k + 1)

    def mark_dead(self, i: int, cause: str) -> None:
        if self.members.mark_dead(i, cause, self.k):
            self.barrier.discard(i)
            self.maybe_end_tick()

    def judge(self) -> None:
        """The tick is due: the robots the barrier finds late are out, then it may end the tick or the run."""
        verdict = self.barrier.judge(self.alive)
        for i in verdict.out:
            self.mark_dead(i, verdict.cause)
        if verdict.then == "close":
            self.barrier.close(self.alive, self.drive.previous)
            self.end_tick()
        elif verdict.then is not None:
            self.end_run(verdict.then)

    def handle(self, item: Item) -> None:
        if self.k >= 0 and not self.reason and not self.finished and self.barrier.overdue():
            self.judge()  # a real-time boundary that passed while items were queued comes first
        super().handle(item)

    def deadline(self) -> float | None:
        if self.finished or self.reason:  # over: the world waits only for the others to leave
            return None if self.finished else self.ending.leave_by
        due = self.members.startup_deadline if self.k < 0 else self.barrier.due()
        lost = self.members.core_lost
        return due if lost is None else min(due, lost[1])

    def on_time(self) -> None:
        if self.finished or self.now() < (self.deadline() or math.inf):
            return
        lost = self.members.core_lost
        if self.reason:
            self.maybe_leave()
        elif lost is not None and self.now() >= lost[1]:
            self.end_run(lost[0])
        elif self.k < 0:
            first = self.barrier.first_tick
            self.members.timed_out(self.cfg.startup_timeout, first, self.barrier.has_reference(first), self.plant.missing())
            self.end_run("startup_timeout")
        else:
            self.judge()

    def absent(self, late_s: float) -> None:
        if self.k >= 0 and not self.reason and (grace := self.barrier.absent(late_s)) > 0:
            say(f"world: away {late_s:.2f} s past the deadline of tick {self.k} (stopped, paused or starved): {grace:.2f} s more")

    def stop(self) -> None:
        if self.reason:  # already over: leave now
            self.finish(self.ending.code)
        else:
            self.end_run("interrupted")

    def close(self) -> None:
        self.drive.stop("closed")

    def end_run(self, reason: str) -> None:
        if self.finished or self.reason:
            return
        k = max(self.k, 0)
        for _control, item in self.members.never_vouched():
            self.rejected.count("not_from_controller")
            self.intrusions.count(item.key, item.source, "control from a session that never announced itself as the robot's controller")
        if reason == "completed":
            self.drive.final(k)
        self.drive.stop(reason)
        self.ending.end(reason, k=k, sha256=self.drive.sha.hexdigest(), poses=self.drive.poses, leader=self.drive.leader,
                        degraded=self.members.degraded() or bool(self.intrusions), report=self.report)
        self.reported = True
        self.maybe_leave()

    def maybe_leave(self) -> None:
        if self.ending.may_leave(self.members.others_present()):
            self.finish(self.ending.code)

    def report(self) -> wire.Report:
        plant = self.plant.report()
        return self.ending.report(max(self.k, 0), self.rejected.as_dict(), self.members.dead(), self.members.outages,
                                  self.intrusions.as_list(), self.barrier.report(), None if plant is None else {"plant": plant})

    def event(self, type_: str, level: str, detail: dict[str, object]) -> None:
        self.out.send(keys.event(self.run_id), wire.event(max(self.k, 0), type_, level, detail))


def world_inputs(run: str, n: int, leader_mode: str) -> list[Sub]:
    """The world's own inputs: controls, the leader's reference, injections, tokens, and
    watches on the keys only it publishes."""
    subs = [Sub(keys.control(run, "*"), "control", capacity=4 * n + 64), Sub(keys.leader(run), "leader", leader_mode, capacity=64),
            Sub(keys.inject(run), "inject", "watch"), Sub(keys.alive_prefix(run), "alive", "tokens")]
    for key in (keys.clock(run), keys.applied(run), keys.done(run), keys.event(run), f"{keys.prefix(run)}/state/*"):
        subs.append(Sub(key, "own", "watch"))
    return subs


CACHE_BYTES = 64 << 20  # per key: what a stalled recorder can get back


def cache_samples(sc: Scenario, per_robot_bytes: int) -> int:
    """How many samples of one per-tick key the world keeps for subscribers that missed them."""
    return max(1000, min(sc.ticks + 1, CACHE_BYTES // (256 + per_robot_bytes * sc.n)))


def _roles(value: object) -> tuple[str, ...]:
    return tuple(str(r) for r in value) if isinstance(value, (tuple, list)) else ()


def build(cfg: RoleConfig, setup: RunSetup, out: Outbox, link: Link, *, barrier: BarrierFactory = LockstepBarrier,
          plant: Plant | None = None) -> World:
    """The world of a role process: its settings from the run config, its per-tick publishers,
    the tick ``barrier`` and the ``plant`` (the built-in integrator when None)."""
    sc = setup.scenario
    resume = setup.setting("resume", None)
    try:
        if resume is not None and not isinstance(resume, Mapping):
            raise ResumeRefused(f"malformed resume point: a {type(resume).__name__}, not a map")
        point = None if resume is None else ResumePoint.from_map(resume, sc.n)
    except ResumeRefused as exc:
        raise exits.RunAborted(str(exc)) from None
    wcfg = WorldConfig(run=cfg.connection.run, deadline=cfg.number("deadline", 2.0),
                       startup_timeout=cfg.startup_timeout, record=setup.config.record, resume=point,
                       awaited=_roles(cfg.extra.get("awaited", ())))
    run = wcfg.run
    # The world never waits for a slow reader of its per-tick keys (a stopped follower or
    # recorder, a viewer on a slow link): their samples are dropped and kept in a cache from
    # which the recorder fetches what it missed. Only done must reach everyone.
    link.publisher(keys.clock(run), "clock", drop=True, cache=cache_samples(sc, 40))
    link.publisher(keys.applied(run), "applied", drop=True, cache=cache_samples(sc, 40))
    link.publisher(keys.event(run), "event", drop=True, cache=cache_samples(sc, 4))
    for i in range(1, sc.n + 1):
        link.publisher(keys.state(run, i), "state", drop=True)
    return World(wcfg, sc, out, observed=link.matched, barrier=barrier, plant=plant)


def main(cfg: RoleConfig) -> int:
    """``chatterfree world`` in lockstep; with ``pace`` (``--speed``) never ahead of the wall clock at that speed."""
    pace = cfg.extra.get("pace")
    barrier: BarrierFactory = LockstepBarrier if pace is None else partial(PacedLockstepBarrier, speed=float(str(pace)))
    return run_process(cfg, partial(build, barrier=barrier))
