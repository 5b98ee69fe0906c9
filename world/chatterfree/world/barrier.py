"""The tick barrier: what a tick of the world waits for, and when it is judged.

A barrier holds the leader's references by tick, and for the tick in progress the controls
taken and the robots still waited for. The world asks it whether a control or a reference is
taken (:meth:`TickBarrier.control`, :meth:`TickBarrier.reference`), whether the tick can end
(:meth:`TickBarrier.ready`), when it must be judged (:meth:`TickBarrier.due`) and what the
judgement is (:meth:`TickBarrier.judge`). :class:`LockstepBarrier` is the lockstep's: a tick
ends when every live robot's control and the next reference are in; a robot still missing
at ``--deadline`` is out. :class:`PacedLockstepBarrier` is the lockstep that never runs ahead
of the wall clock (``--speed`` without ``--realtime``). The real-time barrier (``world/realtime.py``) ends each tick at its
wall-clock boundary instead.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from chatterfree.consensus.scenario import Scenario
from chatterfree.runtime import ticks
from chatterfree.transport import wire

__all__ = ["Verdict", "Judgement", "TickBarrier", "LockstepBarrier", "PacedLockstepBarrier", "LEADER_GRACE_S", "ABSENT_GRACE_S"]

LEADER_GRACE_S = 10.0  # a live leader that is late (a loaded machine) gets this much longer than a follower
ABSENT_GRACE_S = 0.5  # after the world's own absence, the transport gets at least this long to deliver what is in flight


class Verdict(NamedTuple):
    """What became of one control: ``reason`` it was refused for (None: taken, or nothing to
    count), whether its robot rejoins at the next tick, and why it is an intrusion."""

    reason: str | None = None
    rejoin: bool = False
    intrusion: str | None = None


class Judgement(NamedTuple):
    """A barrier's judgement when its tick is due: the robots that are out (with ``cause``),
    then ``then``: ``close`` (end the tick with what is there), an end reason, or None."""

    out: list[int]
    cause: str = ""
    then: str | None = None


TAKEN = Verdict()


class TickBarrier:
    """What both barriers share: the references by tick, the controls of the tick in progress."""

    #: how the world subscribes to the leader's reference (``watch``: its arrival wakes the loop)
    leader_mode = "channel"

    def __init__(self, sc: Scenario, deadline: float, now: Callable[[], float], *, first_tick: int = 0,
                 hats: list[tuple[float, float]] | None = None) -> None:
        self.sc, self.deadline_s, self.now, self.first_tick = sc, deadline, now, first_tick
        self.k = -1
        self.refs: dict[int, wire.LeaderRef] = {}
        self.commanded = np.full((sc.n, 2), np.nan)
        self.hats = hats  # every follower's newest feed-forward estimate (the estimated mode), else None
        self.waiting: set[int] = set()
        self.tick_deadline = math.inf

    # ------------------------------------------------------------------ the tick
    def begin(self, k: int) -> wire.LeaderRef:
        """Tick k begins: the leader's reference in force during it."""
        return self.take_ref(k)

    def take_ref(self, k: int) -> wire.LeaderRef:
        """Tick k is the one in progress (after the last, the end); its reference."""
        self.k = k
        return self.refs.pop(k)

    def open(self, k: int, alive: np.ndarray) -> None:
        """Tick k's clock is out: wait for every live robot's control until the deadline."""
        self.commanded = np.full((self.sc.n, 2), np.nan)
        self.waiting = {i for i in range(1, self.sc.n + 1) if alive[i - 1]}
        self.tick_deadline = self.now() + self.deadline_s

    def discard(self, i: int) -> None:
        """Robot i is out: the tick no longer waits for it."""
        self.waiting.discard(i)

    # ------------------------------------------------------------------ inputs
    def control(self, msg: wire.Control, *, mine: bool, alive: bool) -> Verdict:
        """Robot ``msg.id``'s control, from its controller's session (``mine``) or not."""
        return self.take(msg, mine=mine, alive=alive)

    def take(self, msg: wire.Control, *, mine: bool, alive: bool) -> Verdict:
        """The control of the tick in progress, once, from the robot's controller, for a live robot."""
        i = msg.id
        verdict = ticks.exact(msg.k, self.k)
        if verdict is not None:
            return Verdict(verdict, rejoin=not alive and mine)
        if not mine:
            return Verdict("not_from_controller", intrusion="control from a session that is not the robot's controller")
        if not alive:
            return Verdict("dead_robot", rejoin=True)  # stopped and continued, or fell behind: readmitted at the next tick
        if i not in self.waiting:
            return Verdict("duplicate", intrusion="a second control for the same tick")
        self.commanded[i - 1] = msg.u
        if self.hats is not None and msg.u0_hat is not None:
            self.hats[i - 1] = msg.u0_hat
        self.waiting.discard(i)
        return TAKEN

    def stale_reference(self, msg: wire.LeaderRef) -> bool:
        """A reference the barrier drops before anything else looks at it (counted by itself)."""
        return False

    def reference(self, msg: wire.LeaderRef) -> str | None:
        """The leader's reference of the next tick (of the first during start-up), or why not."""
        expected = self.k + 1 if self.k >= 0 else self.first_tick
        if msg.k != expected or msg.k in self.refs:
            return "duplicate" if msg.k in self.refs else ticks.exact(msg.k, expected) or "duplicate"
        self.refs[msg.k] = msg
        return None

    def has_reference(self, k: int) -> bool:
        return k in self.refs

    # ------------------------------------------------------------------ judging
    def ready(self) -> bool:
        """Whether the tick in progress can end now."""
        raise NotImplementedError

    def waiting_on(self) -> str:
        """The channel whose samples the tick waits for next."""
        return "control"

    def overdue(self) -> bool:
        """Whether the tick must be judged before anything queued is handled."""
        return False

    def due(self) -> float:
        """When the tick in progress is judged."""
        raise NotImplementedError

    def judge(self, alive: np.ndarray) -> Judgement:
        """The tick is due."""
        raise NotImplementedError

    def close(self, alive: np.ndarray, previous: np.ndarray) -> None:
        """The tick ends with what is there (after a ``close`` judgement)."""

    def absent(self, late: float) -> float:
        """The world itself was not running for at least ``late`` s (stopped, paused, starved);
        returns how much longer the tick waits for it."""
        return 0.0

    def applied(self, k: int, applied: np.ndarray) -> wire.Applied:
        """``applied`` k: what was integrated, and what each follower commanded for tick k."""
        cmd = tuple(None if math.isnan(c[0]) else (float(c[0]), float(c[1])) for c in self.commanded)
        return wire.Applied(k=k, u=tuple(map(tuple, applied.tolist())), cmd=cmd)

    def report(self) -> dict[str, object]:
        """The barrier's part of the world's report."""
        return {}


class LockstepBarrier(TickBarrier):
    """Tick k ends once every live robot's control of tick k and the leader's reference of
    tick k+1 are in. At ``--deadline`` the robots still missing are out; with every control in,
    a missing reference gets LEADER_GRACE_S more, then the run ends (``leader_lost``).

    The deadline counts time the world was there to receive. A world that finds it was away
    (its loop noticed the deadline ``late`` s after it fell) cannot tell when its absence
    began, and the controls sent meanwhile may still be in the transport, whose threads were
    away with it: the robots get as long again as the world was found away, at least
    ABSENT_GRACE_S, from its return; in all at most one more deadline per tick, so that a world
    starved every time it looks still judges.
    """

    def __init__(self, sc: Scenario, deadline: float, now: Callable[[], float], *, first_tick: int = 0,
                 hats: list[tuple[float, float]] | None = None) -> None:
        super().__init__(sc, deadline, now, first_tick=first_tick, hats=hats)
        self.credit = deadline  # what the tick in progress may still give back for absences

    def open(self, k: int, alive: np.ndarray) -> None:
        super().open(k, alive)
        self.credit = self.deadline_s

    def ready(self) -> bool:
        return not self.waiting and self.k + 1 in self.refs

    def waiting_on(self) -> str:
        return "control" if self.waiting or self.k + 1 in self.refs else "leader"

    def due(self) -> float:
        # only the leader's reference is missing: the run cannot go on without it
        return self.tick_deadline if self.waiting else self.tick_deadline + LEADER_GRACE_S

    def judge(self, alive: np.ndarray) -> Judgement:
        if self.waiting:
            return Judgement(sorted(self.waiting), "deadline")
        return Judgement([], then=None if self.k + 1 in self.refs else "leader_lost")

    def absent(self, late: float) -> float:
        grace = min(self.credit, max(late, ABSENT_GRACE_S))
        if grace > 0:
            self.credit -= grace
            self.tick_deadline = self.now() + grace
        return grace


class PacedLockstepBarrier(LockstepBarrier):
    """The lockstep at most ``speed`` simulated seconds per wall-clock second. Tick k has the
    slot b_k .. b_{k+1} of one period h = dt / speed each, and a tick whose controls and next
    reference are all in before b_{k+1} ends at b_{k+1}, not before. A tick that takes longer
    ends when everything is in; if that is more than a period past its slot, the slots start
    again from then (no racing to catch up).

    What a tick waits for, what it refuses and who is out at the deadline are the lockstep's,
    so a paced run gives the trajectory of an unpaced one, bit for bit; only the wall clock
    differs. Useful when something outside the run acts on wall time: a fault script, a
    person watching, a robot's own clock.
    """

    def __init__(self, sc: Scenario, deadline: float, now: Callable[[], float], *, speed: float, first_tick: int = 0,
                 hats: list[tuple[float, float]] | None = None) -> None:
        super().__init__(sc, deadline, now, first_tick=first_tick, hats=hats)
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be > 0, got {speed}")
        self.speed = speed
        self.period = sc.dt / speed
        self.earliest_end = -math.inf  # the end of the slot of the tick in progress
        self.held_ticks = 0  # ticks that had everything in before their period was over

    def open(self, k: int, alive: np.ndarray) -> None:
        super().open(k, alive)
        now, slot_end = self.now(), self.earliest_end + self.period
        self.earliest_end = slot_end if slot_end > now else now + self.period

    def complete(self) -> bool:
        """Whether every input of the tick in progress is in (what the lockstep ends a tick on)."""
        return super().ready()

    def ready(self) -> bool:
        return self.complete() and self.now() >= self.earliest_end

    def due(self) -> float:
        return self.earliest_end if self.complete() else super().due()

    def judge(self, alive: np.ndarray) -> Judgement:
        if self.complete():
            self.held_ticks += 1
            return Judgement([], then="close")  # its period is over
        return super().judge(alive)

    def report(self) -> dict[str, object]:
        return {"pace": {"speed": self.speed, "period_ms": self.period * 1e3, "held_ticks": self.held_ticks}}
