"""The world in real time: ticks on the wall clock, waiting for nobody.

Tick k has the wall-clock boundaries b_k = t_0 + k h and b_{k+1}, with the period
h = dt / speed. The world publishes ``clock`` k at b_k and, at b_{k+1}, applies to each
robot, whatever has arrived:

* ``on_time``: its control of tick k;
* ``late``: else the newest control of an earlier tick that arrived after its own boundary
  and is newer than the one last applied (a robot applies the newest command it receives);
* ``held``: else its last applied control again (zero-order hold);
* ``stopped``: a dead robot, or one that never sent a control: v = omega = 0.

Actuator limits apply as in lockstep. ``applied`` k says, per robot, which tick's control
was applied and why (fields ``source`` and ``control_tick``). A leader reference that is
not there at the boundary is held the same way (the last one, counted).

A robot is marked dead when its controller's liveliness token goes, or when no control at
all (on time or late) arrives for ``max_missed`` consecutive ticks; a follower that only
falls behind keeps its robot alive.

Timing, measured on the world's own monotonic clock: a control's *age* is the time from
the publication of the clock of its tick to its arrival in the world's loop (the whole
round trip: clock out, the follower's computation, control back). A tick's *lateness* is
how long after its boundary its clock went out; a lateness over one period is an
*overrun*, after which the schedule restarts from now (the world does not race to catch
up). The world's report carries the distributions (median, p99, max, in ms) and counts.
No trajectory hash equality is expected in this mode.

This is a tick barrier (:class:`RealtimeBarrier`) of the one world: the world's membership,
plant and end of the run are the lockstep's.
"""

from __future__ import annotations

import dataclasses
import math
from array import array
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np

from chatterfree.consensus.scenario import Scenario
from chatterfree.runtime.process import RoleConfig, RunSetup, run_process
from chatterfree.runtime.role import Outbox
from chatterfree.transport import wire
from chatterfree.transport.link import Link

from .barrier import Judgement, TickBarrier, Verdict
from .lockstep import World, WorldConfig
from .lockstep import build as build_world
from .plant import Plant

__all__ = ["RealtimeConfig", "RealtimeStats", "RealtimeBarrier", "realtime_world", "distribution_ms", "main"]

PUBLISHED_KEPT = 4096  # ticks whose clock publication time is kept for measuring ages


@dataclass(frozen=True)
class RealtimeConfig:
    speed: float = 1.0  # simulated seconds per wall-clock second
    max_missed: int | None = None  # consecutive ticks without any control before a robot is dead (None: --deadline's worth)


def distribution_ms(samples_s: array | list[float]) -> dict[str, float | int | None]:
    """count, median, p99, max and mean of durations in seconds, in ms (None when empty)."""
    a = np.frombuffer(samples_s, dtype=np.float64) if isinstance(samples_s, array) else np.asarray(samples_s, dtype=np.float64)
    if not a.size:
        return {"count": 0, "median_ms": None, "p99_ms": None, "max_ms": None, "mean_ms": None}
    ms = a * 1e3
    return {"count": int(a.size), "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max()), "mean_ms": float(ms.mean())}


class RealtimeStats:
    """What the real-time world measures (``realtime`` in its report): each robot's control
    ages and arrivals, which control each tick applied, the world's own lateness and overruns,
    the leader's references held and late."""

    def __init__(self, n: int) -> None:
        self.ages = [array("d") for _ in range(n)]
        self.late_arrivals = np.zeros(n, dtype=np.int64)
        self.counts = {what: np.zeros(n, dtype=np.int64) for what in sorted(wire.SOURCES)}
        self.lateness = array("d")
        self.overruns = 0
        self.leader_held = 0
        self.leader_late = 0

    def report(self, speed: float, period: float, max_missed: int) -> dict[str, object]:
        per_robot = []
        for idx in range(len(self.ages)):
            per_robot.append({"robot": idx + 1, "control_age": distribution_ms(self.ages[idx]),
                              "late_arrivals": int(self.late_arrivals[idx]),
                              "applied": {what: int(c[idx]) for what, c in self.counts.items()}})
        return {"speed": speed, "period_ms": period * 1e3, "max_missed": max_missed, "per_robot": per_robot,
                "world": {"overruns": self.overruns, "lateness": distribution_ms(self.lateness)},
                "leader": {"held": self.leader_held, "late": self.leader_late}}


class RealtimeBarrier(TickBarrier):
    """Tick k closes at its wall-clock boundary with whatever has arrived."""

    leader_mode = "watch"  # a reference's arrival wakes the loop at once: one that came in time is never taken after the boundary

    def __init__(self, sc: Scenario, deadline: float, now: Callable[[], float], *, realtime: RealtimeConfig,
                 first_tick: int = 0, hats: list[tuple[float, float]] | None = None) -> None:
        super().__init__(sc, deadline, now, first_tick=first_tick, hats=hats)
        if not (math.isfinite(realtime.speed) and realtime.speed > 0):
            raise ValueError(f"speed must be > 0, got {realtime.speed}")
        n = sc.n
        self.speed = realtime.speed
        self.period = sc.dt / realtime.speed
        self.max_missed = realtime.max_missed or max(1, math.ceil(deadline / self.period))
        self.t0 = 0.0  # the boundary of tick 0 (moved forward after an overrun)
        self.published: dict[int, float] = {}
        self.stats = RealtimeStats(n)
        self.newest: list[tuple[int, tuple[float, float], tuple[float, float] | None] | None] = [None] * n  # late, not applied
        self.applied_tick: list[int | None] = [None] * n  # the tick of the control last applied
        self.arrived = np.zeros(n, dtype=bool)  # some control of robot i arrived during this tick
        self.missed_run = np.zeros(n, dtype=np.int64)
        self.on_time_cmd: list[tuple[float, float] | None] = [None] * n
        self.sources: tuple[str, ...] = ()
        self.control_ticks: tuple[int | None, ...] = ()
        self.ref_now: wire.LeaderRef | None = None

    # ------------------------------------------------------------------ the schedule
    def boundary(self, k: int) -> float:
        return self.t0 + k * self.period

    def begin(self, k: int) -> wire.LeaderRef:
        now = self.now()
        if k == 0:
            self.t0 = now
        late = now - self.boundary(k)
        self.stats.lateness.append(max(late, 0.0))
        if late > self.period:
            self.stats.overruns += 1
            self.t0 += late  # start again from now, a full period for this tick
        self.ref_now = self.refs.get(k)
        self.arrived[:] = False
        self.on_time_cmd = [None] * self.sc.n
        return super().begin(k)

    def open(self, k: int, alive: np.ndarray) -> None:
        super().open(k, alive)
        self.published[k] = self.now()
        self.published.pop(k - PUBLISHED_KEPT, None)
        self.tick_deadline = self.boundary(k + 1)

    def ready(self) -> bool:
        return False  # a real-time tick ends at its boundary, not when everything is in

    def overdue(self) -> bool:
        return self.now() >= self.tick_deadline  # what is handled after the boundary is late

    def due(self) -> float:
        # the tick closes at its boundary, whoever has answered: no extra grace for a late
        # leader (the reference is held instead)
        return self.tick_deadline

    # ------------------------------------------------------------------ inputs
    def control(self, msg: wire.Control, *, mine: bool, alive: bool) -> Verdict:
        i = msg.id
        if mine and self.k >= 0:
            sent = self.published.get(msg.k)
            if sent is not None:
                self.stats.ages[i - 1].append(self.now() - sent)
            if msg.k < self.k:
                self.stats.late_arrivals[i - 1] += 1
                self.arrived[i - 1] = True
                if not alive:
                    return Verdict(rejoin=True)  # fell far behind, or stopped and continued: readmitted at the next tick
                newest = self.newest[i - 1]
                applied = self.applied_tick[i - 1]
                if (newest is None or msg.k > newest[0]) and (applied is None or msg.k > applied):
                    self.newest[i - 1] = (msg.k, msg.u, msg.u0_hat)
                return Verdict()
        waiting = i in self.waiting
        verdict = self.take(msg, mine=mine, alive=alive)
        if mine and waiting and i not in self.waiting:
            self.arrived[i - 1] = True
            self.on_time_cmd[i - 1] = msg.u
        return verdict

    def stale_reference(self, msg: wire.LeaderRef) -> bool:
        if self.k >= 0 and msg.k <= self.k:
            self.stats.leader_late += 1  # its tick already began with the reference held
            return True
        return False

    # ------------------------------------------------------------------ the boundary
    def judge(self, alive: np.ndarray) -> Judgement:
        """Tick k's boundary: a robot silent for max_missed ticks is out, then the tick closes."""
        self.missed_run = np.where(self.arrived, 0, self.missed_run + 1)
        silent = np.nonzero((self.missed_run >= self.max_missed) & alive)[0]
        return Judgement([int(idx) + 1 for idx in silent], "missed_ticks", "close")

    def close(self, alive: np.ndarray, previous: np.ndarray) -> None:
        """Pick each robot's control, hold what is missing."""
        k = self.k
        sources: list[str] = []
        ticks: list[int | None] = []
        for idx in range(self.sc.n):
            newest, self.newest[idx] = self.newest[idx], None
            if not alive[idx]:
                what, tick = "stopped", None
                self.commanded[idx] = np.nan
            elif idx + 1 not in self.waiting:
                what, tick = "on_time", k
            elif newest is not None:
                what, tick = "late", newest[0]
                self.commanded[idx] = newest[1]
                if self.hats is not None and newest[2] is not None:
                    self.hats[idx] = newest[2]
            elif self.applied_tick[idx] is not None:
                what, tick = "held", self.applied_tick[idx]
                self.commanded[idx] = previous[idx]
            else:
                what, tick = "stopped", None  # no control yet
            if tick is not None:
                self.applied_tick[idx] = tick
            sources.append(what)
            ticks.append(tick)
            self.stats.counts[what][idx] += 1
        self.sources, self.control_ticks = tuple(sources), tuple(ticks)
        self.waiting.clear()
        if k + 1 not in self.refs and self.ref_now is not None:
            self.refs[k + 1] = dataclasses.replace(self.ref_now, k=k + 1)  # the leader's reference held
            self.stats.leader_held += 1

    def applied(self, k: int, applied: np.ndarray) -> wire.Applied:
        cmd = tuple(self.on_time_cmd)
        u: tuple[tuple[float, float], ...] = tuple((float(v), float(w)) for v, w in applied.tolist())
        return wire.Applied(k=k, u=u, cmd=cmd, source=self.sources, control_tick=self.control_ticks)

    def report(self) -> dict[str, object]:
        return {"realtime": self.stats.report(self.speed, self.period, self.max_missed)}


def realtime_world(cfg: WorldConfig, sc: Scenario, out: Outbox, *, realtime: RealtimeConfig, now: Callable[[], float],
                   plant: Plant | None = None) -> World:
    """A world on the wall clock (the unit tests' way to build one)."""
    return World(cfg, sc, out, now=now, barrier=partial(RealtimeBarrier, realtime=realtime), plant=plant)


def build(cfg: RoleConfig, setup: RunSetup, out: Outbox, link: Link, plant: Plant | None = None) -> World:
    """The world process of ``chatterfree world --realtime``: the lockstep world's settings, on
    the wall clock, driving ``plant`` (the built-in integrator when None)."""
    missed = cfg.extra.get("max_missed")
    rt = RealtimeConfig(speed=float(str(cfg.extra.get("speed", 1.0))), max_missed=None if missed is None else int(str(missed)))
    return build_world(cfg, setup, out, link, barrier=partial(RealtimeBarrier, realtime=rt), plant=plant)


def main(cfg: RoleConfig) -> int:
    return run_process(cfg, build)
