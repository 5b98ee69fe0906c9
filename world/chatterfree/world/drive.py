"""The world's side of the plant: what goes out of each tick and what goes into the robots.

As tick k begins, the plant's poses of tick k go out in ``clock`` k (and on ``state/i``
while someone listens) and into the trajectory hash. As it ends, the world's policy and the
actuator limits (:func:`~chatterfree.consensus.engine.world_apply`) turn the commanded
controls into the applied ones, ``applied`` k goes out, and the plant gets them.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from chatterfree.consensus.engine import initial_poses, world_apply
from chatterfree.consensus.resume import ResumePoint
from chatterfree.consensus.scenario import Scenario
from chatterfree.consensus.topology import LinkState
from chatterfree.runtime.role import Outbox
from chatterfree.transport import keys, wire

from .plant import Integrator, Plant

__all__ = ["Start", "Drive"]

EventSink = Callable[[str, str, dict[str, object]], None]  # (type, level, detail)


@dataclass(frozen=True)
class Start:
    """Where the world starts: tick 0 of the scenario, or a resume point."""

    k: int
    poses: np.ndarray
    previous: np.ndarray  # the controls applied over the tick before (for the rate limits)
    alive: np.ndarray
    hats: list[tuple[float, float]] | None  # every follower's feed-forward estimate (the estimated mode)

    @staticmethod
    def of(sc: Scenario, point: ResumePoint | None) -> Start:
        hats = [(0.0, 0.0)] * sc.n if sc.feedforward == "estimated" else None
        if point is None:
            return Start(0, initial_poses(sc), np.zeros((sc.n, 2)), np.ones(sc.n, dtype=bool), hats)
        if hats is not None and point.hats is not None:
            hats = list(point.hats)
        return Start(point.k, np.array(point.poses, dtype=np.float64), np.array(point.previous, dtype=np.float64),
                     np.array(point.alive, dtype=bool), hats)


class Drive:
    def __init__(self, sc: Scenario, run: str, out: Outbox, start: Start, plant: Plant | None, *,
                 observed: Callable[[str], bool], event: EventSink) -> None:
        self.sc, self.out, self.observed, self.event = sc, out, observed, event
        self.poses = start.poses  # of the tick in progress (before tick 0: where the run starts)
        self.previous = start.previous
        self.leader: tuple[float, ...] = (0.0,) * 5  # the leader's pose and velocity in force (the last reference)
        self.plant = plant if plant is not None else Integrator(start.poses, sc.dt)
        self.stopped = False
        self.sha = hashlib.sha256()  # of the poses of the ticks this world ran (from the first on)
        self.k_clock, self.k_applied = keys.clock(run), keys.applied(run)
        self.k_state = [keys.state(run, i) for i in range(1, sc.n + 1)]

    def clock(self, k: int, state: LinkState, alive: np.ndarray, ref: wire.LeaderRef,
              hats: list[tuple[float, float]] | None) -> None:
        """``clock`` k: the plant's poses, link state, robots alive and leader's reference of tick k."""
        self.poses = self.plant.poses(k)
        self.out.send(self.k_clock, wire.Clock(
            k=k, t=k * self.sc.dt, segment=state.segment, edges_up=state.edge_up, pins_up=state.pin_up,
            alive=tuple(bool(a) for a in alive), poses=tuple(map(tuple, self.poses.tolist())),
            leader=self.leader_of(ref), u0=ref.u0, hats=None if hats is None else tuple(hats), delays=state.delay))
        self.states(k)

    def leader_of(self, ref: wire.LeaderRef) -> tuple[float, ...]:
        """The leader's pose and velocity from its reference, kept as the one in force."""
        self.leader = (*ref.pose, *ref.vel)
        return self.leader

    def final(self, k: int) -> None:
        """The poses after the last tick, as a completed run ends."""
        self.poses = self.plant.poses(k)
        self.states(k)

    def states(self, k: int) -> None:
        self.sha.update(np.ascontiguousarray(self.poses, dtype="<f8").tobytes())
        for i in range(self.sc.n):
            if self.observed(self.k_state[i]):
                self.out.send(self.k_state[i], wire.state(k, i + 1, self.poses[i]))

    def apply(self, k: int, commanded: np.ndarray, alive: np.ndarray,
              message: Callable[[int, np.ndarray], wire.Applied]) -> None:
        """Tick k ends: robots out or without a control stop, the limits apply, ``applied`` k
        (built by ``message``) goes out, and the plant gets the applied controls."""
        applied, clipped = world_apply(commanded, self.previous, alive, self.sc.limits, self.sc.dt)
        for idx in np.nonzero(clipped)[0]:
            self.event("clip", "warn", {"robot": int(idx) + 1})
        self.out.send(self.k_applied, message(k, applied))
        self.previous = applied
        self.plant.apply(k, applied)

    def stop(self, reason: str) -> None:
        """The run is over (``reason``), or the process leaves: the plant is told once."""
        if not self.stopped:
            self.stopped = True
            self.plant.stop(reason)
