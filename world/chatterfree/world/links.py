"""The link state of every tick: the scenario's topology timeline, and the outages an
operator injects (``chatterfree inject``), which take effect at the first tick after they
arrived."""

from __future__ import annotations

from collections.abc import Callable

from chatterfree.consensus.resume import ResumePoint, replay_timeline
from chatterfree.consensus.scenario import Scenario
from chatterfree.consensus.topology import LinkEvent, LinkState, TopologyTimeline
from chatterfree.transport import wire

__all__ = ["Links"]

EventSink = Callable[[str, str, dict[str, object]], None]  # (type, level, detail)


class Links:
    def __init__(self, sc: Scenario, event: EventSink, resume: ResumePoint | None = None) -> None:
        self.sc, self.event = sc, event
        self.timeline = TopologyTimeline(sc.topology, sc.n, sc.dt, sc.seed)
        if resume is not None:
            replay_timeline(self.timeline, resume.k, resume.outages)
        self.pending: list[wire.Inject] = []

    def inject(self, cmd: wire.Inject) -> None:
        self.pending.append(cmd)

    def apply_pending(self, k: int) -> None:
        """The injections that arrived before tick k take effect from it."""
        for cmd in self.pending:
            self.apply(k, cmd)
        self.pending.clear()

    def advance(self) -> LinkState:
        """The link state of the next tick (a change of it is an event)."""
        state = self.timeline.advance()
        if self.timeline.change is not None:
            ch = dict(self.timeline.change)
            self.event(ch.pop("type"), "info", {key: v for key, v in ch.items() if key != "k"})
        return state

    def apply(self, k: int, cmd: wire.Inject) -> None:
        """An injected outage from tick k, or its refusal."""
        sc = self.sc
        reason = None
        if cmd.edge is not None and tuple(sorted(cmd.edge)) not in self.timeline.index:
            reason = f"edge {cmd.edge[0]}-{cmd.edge[1]} is not in the scenario's graph"
        elif cmd.op == "restore":
            reason = "restore is not supported; give --for to bound an outage"
        if reason is not None:
            self.event("inject_refused", "warn", {"cmd_id": cmd.cmd_id, "reason": reason})
            return
        # an outage longer than what is left of the run lasts to the end
        left = (sc.ticks - k) * sc.dt
        dur = None if cmd.duration is None or cmd.duration >= left else cmd.duration
        self.timeline.inject(k, LinkEvent(op=cmd.op, start=0.0, end=dur, edge=cmd.edge, robot=cmd.robot))
        end_tick = None if dur is None else k + int(round(dur / sc.dt))
        detail: dict[str, object] = {"cmd_id": cmd.cmd_id, "op": cmd.op, "from_tick": k, "to_tick": end_tick}
        if cmd.edge is not None:
            detail["edge"] = list(cmd.edge)
        if cmd.robot is not None:
            detail["robot"] = cmd.robot
        self.event("inject", "warn", detail)
