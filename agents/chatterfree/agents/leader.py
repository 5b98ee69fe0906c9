"""The leader: publishes the virtual leader's reference (eq. 4), one tick ahead.

It sends the reference of the first tick as soon as it sees the world's token (the world's
subscriptions exist before its token), then, on clock k, the reference of tick k+1, so the
world has it when tick k ends. The world relays it to every follower in the next clock:
pose and velocity for the pinned ones, the feed-forward u_0 (eq. 29) for all.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from chatterfree.consensus.references import leader_trajectory
from chatterfree.consensus.scenario import Scenario
from chatterfree.runtime.clocked import Clocked
from chatterfree.runtime.process import RoleConfig, RunSetup, run_process
from chatterfree.runtime.role import Outbox
from chatterfree.transport import keys, wire

__all__ = ["LeaderConfig", "Leader", "main"]

@dataclass(frozen=True)
class LeaderConfig:
    run: str
    idle_timeout: float = 30.0
    first_tick: int = 0  # a resumed run starts later


class Leader(Clocked):
    role = "leader"

    def __init__(self, cfg: LeaderConfig, sc: Scenario, out: Outbox, *, now: Callable[[], float] = time.monotonic) -> None:
        super().__init__(cfg.run, sc, out, own_key=keys.leader(cfg.run), idle_timeout=cfg.idle_timeout, now=now)
        self.cfg, self.sc = cfg, sc
        self.ref = leader_trajectory(sc)
        self.sent = cfg.first_tick - 1

    def publish(self, k: int) -> None:
        row = self.ref[k]
        pose, vel = (row[0], row[1], row[2]), (row[3], row[4])
        u0 = self.sc.formation.leader(pose, vel)[1]
        self.out.send(self.own_key, wire.leader(k, pose, vel, u0))
        self.sent = k

    def on_world(self, key: str, present: bool) -> None:
        super().on_world(key, present)
        self.flush()  # a late joiner's first clock tells which reference the world waits for
        if present and self.sent < self.cfg.first_tick and self.guard.taken < 0:
            self.publish(self.cfg.first_tick)

    def tick(self, c: wire.Clock) -> None:
        if c.k + 1 > self.sent and c.k + 1 <= self.sc.ticks:
            self.publish(c.k + 1)

    def report(self) -> wire.Report:
        return wire.report("leader", 0, self.rejected.as_dict(), {"sent": self.sent, "skipped_clocks": self.skipped,
                                                                  "intrusions": self.intrusions.as_list()})


def build(cfg: RoleConfig, setup: RunSetup, out: Outbox, link: object) -> Leader:
    resume = setup.setting("resume", None)
    first = int(resume["k"]) if isinstance(resume, dict) else 0
    lcfg = LeaderConfig(run=cfg.connection.run, idle_timeout=max(30.0, cfg.startup_timeout), first_tick=first)
    return Leader(lcfg, setup.scenario, out)


def main(cfg: RoleConfig) -> int:
    return run_process(cfg, build)
