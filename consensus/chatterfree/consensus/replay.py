"""A run's fault history, as the in-process engine replays it exactly.

What the world decided in a co-simulation, tick by tick, beyond the scenario: the link state
of every tick (random losses, scripted and injected outages all included), and each robot's
outages (marked dead at ``from_tick``, readmitted at ``to_tick``, or out to the end). Given
it, :func:`~.engine.run_inproc` (``history=``) computes the trajectory the co-simulation
integrated:

- tick k's links are the recorded ones (the segment, and so the weights, is the scenario's);
- a robot out at tick k (``from_tick <= k < to_tick``) stands still: v = omega = 0, and its
  controller does not step (the world takes no control of it);
- its neighbours see it up to and including ``from_tick`` (the clock of that tick was out
  before it was marked dead), not from ``from_tick + 1``, and again from ``to_tick`` (the
  world readmits it before publishing that tick's clock);
- at ``to_tick`` its controller starts afresh, as a replacement process does: a new
  :class:`~.agent.FollowerController`, its ``estimated`` feed-forward seeded with the value
  of ``seeds`` (the clock's estimate of that robot, which is what the follower takes on its
  first clock).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from .topology import LinkState

__all__ = ["RobotOutage", "FaultHistory"]


@dataclass(frozen=True)
class RobotOutage:
    """Robot ``robot`` out of the run from tick ``from_tick`` to ``to_tick`` (exclusive; None: to the end)."""

    robot: int
    from_tick: int
    to_tick: int | None = None


@dataclass(frozen=True, eq=False)
class FaultHistory:
    """``edge_up`` (K, E) and ``pin_up`` (K, N): the link state of every tick; ``outages``: the
    robots' outages; ``seeds``: (robot, rejoin tick) -> the feed-forward estimate its new
    controller starts from (``estimated`` mode; absent: (0, 0), a fresh controller's)."""

    edge_up: np.ndarray
    pin_up: np.ndarray
    outages: tuple[RobotOutage, ...] = ()
    seeds: Mapping[tuple[int, int], tuple[float, float]] = field(default_factory=dict)

    @property
    def ticks(self) -> int:
        return int(self.edge_up.shape[0])

    def check(self, robots: int, edges: int, ticks: int) -> None:
        """ValueError naming what does not fit a scenario of ``robots``, ``edges`` and ``ticks``."""
        if self.edge_up.shape != (ticks, edges) or self.pin_up.shape != (ticks, robots):
            raise ValueError(f"the link states cover {self.edge_up.shape} ticks x edges and {self.pin_up.shape} ticks x robots; "
                             f"the scenario needs ({ticks}, {edges}) and ({ticks}, {robots})")
        for o in self.outages:
            if not 1 <= o.robot <= robots or o.from_tick < 0 or (o.to_tick is not None and o.to_tick <= o.from_tick):
                raise ValueError(f"an outage that does not fit the run: {o}")

    def link_state(self, k: int, segment: int) -> LinkState:
        return LinkState(segment=segment, edge_up=tuple(bool(x) for x in self.edge_up[k]),
                         pin_up=tuple(bool(x) for x in self.pin_up[k]))

    def moving(self, k: int, robots: int) -> np.ndarray:
        """Which robots the world drives over tick k (the others stand still)."""
        out = np.ones(robots, dtype=bool)
        for o in self.outages:
            if o.from_tick <= k and (o.to_tick is None or k < o.to_tick):
                out[o.robot - 1] = False
        return out

    def seen(self, k: int, robots: int) -> tuple[bool, ...]:
        """Which robots tick k's clock marks alive (what the neighbours' views use)."""
        out = [True] * robots
        for o in self.outages:
            if o.from_tick < k and (o.to_tick is None or k < o.to_tick):
                out[o.robot - 1] = False
        return tuple(out)

    def rejoining(self, k: int) -> list[int]:
        """The robots readmitted at the start of tick k."""
        return sorted(o.robot for o in self.outages if o.to_tick == k)


def outages_from(faults: Sequence[tuple[int, int]], rejoins: Sequence[tuple[int, int, int]]) -> tuple[RobotOutage, ...]:
    """Outages from the world's records: ``faults`` (robot, tick marked dead) and ``rejoins``
    (robot, from_tick, to_tick). A fault without a rejoin lasts to the end."""
    closed = {(r, f) for r, f, _t in rejoins}
    out = [RobotOutage(r, f, t) for r, f, t in rejoins]
    out += [RobotOutage(r, k) for r, k in faults if (r, k) not in closed]
    return tuple(sorted(out, key=lambda o: (o.from_tick, o.robot)))
