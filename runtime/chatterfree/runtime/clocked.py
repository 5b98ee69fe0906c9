"""The base of the roles that follow the world's clock (the followers and the leader).

Such a role takes the world's ``clock`` on a channel of which only the newest sample matters
(a role that fell behind jumps to the newest tick), and only from the world's session: a
clock that comes before the world's token waits for it (:data:`~.role.DEFER`). It ends with
the world's ``done``, and aborts when the world's token is gone without one, or when no
clock came for ``idle_timeout``. Samples on the one key it publishes, from any other session,
are intrusions. A subclass acts on each clock taken in :meth:`Clocked.tick`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import ClassVar

from chatterfree.consensus.scenario import Scenario
from chatterfree.transport import keys, wire
from chatterfree.transport.link import Item

from . import exits, ticks
from .intrusions import Intrusions
from .role import DEFER, Outbox, Role, Sub
from .ticks import TickGuard
from .worldwatch import WorldWatch

__all__ = ["Clocked"]


class Clocked(Role):
    LATEST_ONLY: ClassVar[frozenset[str]] = frozenset({"clock"})

    def __init__(self, run: str, sc: Scenario, out: Outbox, *, own_key: str, idle_timeout: float,
                 now: Callable[[], float]) -> None:
        super().__init__(out, wire.Ctx(robots=sc.n, edges=len(sc.edge_list)), now)
        self.run_id, self.own_key, self.idle_timeout = run, own_key, idle_timeout
        self.guard = TickGuard(sc.ticks - 1)
        self.world = WorldWatch(run, sc.ticks, now)
        self.last_clock = now()
        self.intrusions = Intrusions(run)
        self.waiting_on = "clock"
        self.on("clock", wire.Clock, self.on_clock)
        self.on("done", wire.Done, self.on_done)
        self.on_tokens("world", self.on_world)
        self.on_raw("own", self.on_own_key)

    def subscriptions(self) -> list[Sub]:
        run = self.run_id
        # recover: the world publishes its clock with DROP congestion control (it never waits for a
        # slow reader), so a clock can be lost when the router's queue to this process is full (a
        # flood of other samples); the world waits for this role's answer to that very clock, so
        # it is fetched again from the world's cache once the publisher's heartbeat shows it missed
        return [Sub(keys.clock(run), "clock", "recover", capacity=256), Sub(keys.done(run), "done", "watch"),
                Sub(keys.alive_prefix(run, "world", 0), "world", "tokens"), Sub(self.own_key, "own", "watch")]

    def screen(self, tag: str, msg: wire.Clock, item: Item) -> str | None:
        """Only the world's clock, of a tick not yet taken, may stand for the newest (a clock
        that comes before the world's token, e.g. the last one given to a late joiner, waits)."""
        if not self.world.sessions:
            return DEFER
        if not self.world.from_world(item.source):
            return "not_from_world"
        return ticks.FUTURE if msg.k > self.guard.last else ticks.STALE if msg.k <= self.guard.taken else None

    def on_clock(self, c: wire.Clock, item: Item) -> None:
        verdict = self.guard.admit(c.k) or self.refuse(c)
        if verdict is not None:
            self.rejected.count(verdict)
            return
        self.last_clock = self.now()
        self.tick(c)

    def refuse(self, c: wire.Clock) -> str | None:
        """Why a clock of a new tick cannot be acted on (counted), or None."""
        return None

    def tick(self, c: wire.Clock) -> None:
        """Act on the clock of a tick not taken before."""
        raise NotImplementedError

    def on_done(self, d: wire.Done, item: Item) -> None:
        why = self.world.refuse_done(d, item.source, self.guard.taken)
        if why is not None:
            self.rejected.count(why)
            return
        self.finish(d.code)

    def on_world(self, key: str, present: bool) -> None:
        self.world.on_token(key, present)
        self.redo_deferred()

    def on_own_key(self, item: Item) -> None:
        self.intrusions.count(item.key, item.source)

    def deadline(self) -> float | None:
        gone = self.world.deadline()
        return gone if gone is not None else self.last_clock + self.idle_timeout

    def on_time(self) -> None:
        if self.now() >= (self.deadline() or math.inf):
            self.finish(exits.ABORTED)
