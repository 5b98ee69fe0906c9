"""A follower: one robot's controller, knowing only what reaches it over Zenoh.

Per tick it takes the world's ``clock`` (a ring channel: a follower that fell behind jumps
to the newest tick), reads its own pose and the poses of the neighbours whose link the
clock marks up, evaluates eq. (6) with the same core function as the in-process engine
(:meth:`FollowerController.step`), and publishes its control tagged with the tick.

A follower started for a robot whose controller died (or that was stopped and continued)
simply acts on the newest clock; the world readmits it at the next tick. Its only per-agent
state, the ``estimated`` feed-forward u_0 estimate, is restored from the clock, which
carries every follower's estimate of the previous tick.

With a delay model the clock also carries the delay d_ij(k) of every directed link (the
world decides it, as it decides link state); the follower keeps its neighbours' poses and
estimates and the leader's reference of its last max-delay + 1 clocks and evaluates eq. (6)
on neighbour j's state of tick k - d_ij(k) (:class:`~chatterfree.consensus.delay.StateHistory`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from chatterfree.consensus.agent import FollowerController, LeaderInput, NeighbourInput
from chatterfree.consensus.delay import StateHistory, delay_links
from chatterfree.consensus.scenario import Scenario
from chatterfree.consensus.topology import LinkState, TopologyTimeline
from chatterfree.consensus.views import leader_input, neighbour_inputs, neighbour_links
from chatterfree.runtime.clocked import Clocked
from chatterfree.runtime.exits import UsageError
from chatterfree.runtime.process import RoleConfig, RunSetup, run_process
from chatterfree.runtime.role import Outbox
from chatterfree.runtime.say import say
from chatterfree.transport import keys, wire
from chatterfree.transport.link import Link

__all__ = ["FollowerConfig", "Follower", "main"]

@dataclass(frozen=True)
class FollowerConfig:
    run: str
    id: int
    idle_timeout: float = 30.0  # no clock for this long: the run is gone


class Follower(Clocked):
    role = "follower"

    def __init__(self, cfg: FollowerConfig, sc: Scenario, out: Outbox, *, now: Callable[[], float] = time.monotonic) -> None:
        if not 1 <= cfg.id <= sc.n:
            raise UsageError(f"--id {cfg.id}: scenario {sc.name!r} has robots 1..{sc.n}")
        super().__init__(cfg.run, sc, out, own_key=keys.control(cfg.run, cfg.id), idle_timeout=cfg.idle_timeout, now=now)
        self.cfg, self.sc, self.i = cfg, sc, cfg.id
        self.timeline = TopologyTimeline(sc.topology, sc.n, sc.dt, sc.seed)  # segment weights only
        self.links = neighbour_links(self.timeline.edges, self.i)
        self.estimated = sc.feedforward == "estimated"
        self.ctrl = FollowerController(sc.agent_config(self.i))
        self.k_control = self.own_key
        self.first = True
        delay = sc.topology.delay
        self.history = None if delay is None else StateHistory(delay.max_ticks + 1)
        self.link_position = {link: p for p, link in enumerate(delay_links(self.timeline.edges, sc.n))}

    def refuse(self, c: wire.Clock) -> str | None:
        return "bad_segment" if c.segment >= len(self.timeline.seg_weights) else None

    def tick(self, c: wire.Clock) -> None:
        i = self.i
        if self.first:
            self.first = False
            hat = c.hats[i - 1] if self.estimated and c.hats is not None else None
            if hat is not None:
                self.ctrl.u0_hat = hat
        state = LinkState(segment=c.segment, edge_up=c.edges_up, pin_up=c.pins_up)
        edge_w, pin_w = self.timeline.weights(c.segment)
        if self.history is None:
            hats = c.hats
            nbs = neighbour_inputs(i, self.links, state, edge_w, c.alive, lambda j: c.poses[j - 1],
                                   lambda j: None if hats is None else hats[j - 1])
            lead = leader_input(i, state, pin_w, c.leader)
        else:
            view = self.delayed_view(c, state, edge_w, pin_w)
            if view is None:
                return
            nbs, lead = view
        try:
            out = self.ctrl.step(c.poses[i - 1], nbs, lead, c.u0)
            finite = math.isfinite(out.v) and math.isfinite(out.omega)
        except OverflowError:  # math.pow and friends raise where numpy would give inf
            finite = False
        if not finite:
            # the law diverged: no command can be sent, so the world's deadline takes the robot out
            if not self.rejected.as_dict().get("non_finite_control"):
                say(f"follower {i}: the control of tick {c.k} is not finite (the law diverged); no control sent")
            self.rejected.count("non_finite_control")
            return
        self.out.send(self.k_control, wire.Control(k=c.k, id=i, u=(out.v, out.omega),
                                                    u0_hat=out.u0_hat if self.estimated else None))

    def delayed_view(self, c: wire.Clock, state: LinkState, edge_w: tuple[float, ...],
                     pin_w: tuple[float, ...]) -> tuple[list[NeighbourInput], LeaderInput | None] | None:
        """The neighbours and the leader as robot i hears them under the clock's delays: j's
        state of tick k - d_ij(k) and the reference of tick k - d_i0(k) (consensus.delay), from
        the history of the clocks taken. None (and counted) if the clock carries no delays."""
        assert self.history is not None
        if c.delays is None:
            self.rejected.count("missing_delays")
            return None
        i, hats = self.i, c.hats
        self.history.add(c.k, {j: (c.poses[j - 1], None if hats is None else hats[j - 1]) for _idx, j in self.links}, c.leader)
        heard = {j: self.history.at(c.k - c.delays[self.link_position[(i, j)]])[0] for _idx, j in self.links}
        nbs = neighbour_inputs(i, self.links, state, edge_w, c.alive, lambda j: heard[j][j][0], lambda j: heard[j][j][1])
        reference = self.history.at(c.k - c.delays[self.link_position[(i, 0)]])[1]
        return nbs, leader_input(i, state, pin_w, reference)

    def report(self) -> wire.Report:
        extra = {"last_tick": self.guard.taken, "skipped_clocks": self.skipped, "intrusions": self.intrusions.as_list()}
        return wire.report("follower", self.i, self.rejected.as_dict(), extra)


def build(cfg: RoleConfig, setup: RunSetup, out: Outbox, link: Link) -> Follower:
    run = cfg.connection.run
    fcfg = FollowerConfig(run=run, id=cfg.id, idle_timeout=max(30.0, cfg.startup_timeout))
    role = Follower(fcfg, setup.scenario, out)
    # one controller per robot: refuse to start beside a live one
    others = link.liveliness_alive(keys.alive_prefix(run, "follower", cfg.id), timeout=2.0)
    if others:
        zids = ", ".join(sorted(k.rsplit("/", 1)[1] for k in others))
        raise UsageError(f"robot {cfg.id} already has a controller (zid {zids})")
    return role


def main(cfg: RoleConfig) -> int:
    return run_process(cfg, build)
