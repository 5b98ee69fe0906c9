"""A read-only observer of a running swarm: a client session that follows the clock and the end.

Used by the soak benchmark and the tests to know how far a run is, without taking part in it.
Each wait runs the observer's role (:class:`Watch`) on the one role loop until what it waits
for is seen or its time is up.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from chatterfree.runtime import exits
from chatterfree.runtime.inputs import Inputs
from chatterfree.runtime.role import NOWHERE, Role, Sub, run
from chatterfree.transport import keys, wire
from chatterfree.transport.link import Item, Link
from chatterfree.transport.session import open_session


class Watch(Role):
    """Takes the newest ``clock`` tick and the run's ``done``; :meth:`until` says what to wait for."""

    role = "observer"

    def __init__(self, run_id: str, now: Callable[[], float] = time.monotonic) -> None:
        super().__init__(NOWHERE, wire.Ctx(), now)
        self.run_id = run_id
        self.tick = -1
        self.done: wire.Done | None = None
        self.goal: Callable[[], bool] = lambda: True
        self.end = math.inf
        self.waiting_on = "clock"
        self.on("clock", wire.Clock, self.on_clock)
        self.on("done", wire.Done, self.on_done)

    def subscriptions(self) -> list[Sub]:
        return [Sub(keys.clock(self.run_id), "clock", "ring", capacity=8), Sub(keys.done(self.run_id), "done", "watch")]

    def until(self, goal: Callable[[], bool], end: float) -> None:
        """The next run of the loop ends once ``goal()`` holds, or at ``end``."""
        self.goal, self.end = goal, end
        self.finished = goal()

    def on_clock(self, c: wire.Clock, item: Item) -> None:
        self.tick = max(self.tick, c.k)
        self.finished = self.finished or self.goal()

    def on_done(self, d: wire.Done, item: Item) -> None:
        if self.done is None:
            self.done = d
        self.finished = self.finished or self.goal()

    def deadline(self) -> float | None:
        return self.end

    def on_time(self) -> None:
        if self.now() >= self.end:
            self.finish(exits.OK)


class Observer:
    """Follows ``clock`` (newest only) and ``done`` of one run; every wait has a deadline."""

    def __init__(self, endpoint: str, run_id: str, *, open_timeout: float = 10.0, zenoh_config: str | None = None) -> None:
        self.link = Link(open_session(mode="client", connect=[endpoint], config_file=zenoh_config, open_timeout=open_timeout), run_id)
        self.watch = Watch(run_id)
        self.inputs = Inputs(self.link).declare(self.watch.subscriptions())

    @property
    def tick(self) -> int:
        return self.watch.tick

    @property
    def done(self) -> wire.Done | None:
        return self.watch.done

    def _wait(self, goal: Callable[[], bool], timeout: float) -> None:
        self.watch.until(goal, time.monotonic() + timeout)
        run(self.watch, self.inputs.recv, self.inputs.drain, self.link.take_all, lambda: False)

    def wait_tick(self, k: int, timeout: float) -> int:
        """Wait until a clock with tick >= k was seen; the newest tick (TimeoutError otherwise)."""
        self._wait(lambda: self.tick >= k or self.done is not None, timeout)
        if self.tick < k:
            if self.done is not None:
                raise TimeoutError(f"the run ended at tick {self.done.k} before tick {k}")
            raise TimeoutError(f"tick {k} not reached within {timeout:g} s (at {self.tick})")
        return self.tick

    def wait_done(self, timeout: float) -> wire.Done | None:
        self._wait(lambda: self.done is not None, timeout)
        return self.done

    def close(self) -> None:
        self.link.close()

    def __enter__(self) -> Observer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
