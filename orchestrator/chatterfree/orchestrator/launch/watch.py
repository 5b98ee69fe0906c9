"""The orchestrator's watch over a local run: a role on the one loop, :func:`chatterfree.runtime.role.run`.

:class:`RunWatch` follows the run's clock (progress, and the first tick that ends the start-up
report) and the liveliness tokens of its processes (who is up yet), and at every deadline
looks at the children's exits: the run is over when every process has exited, when the world
(the run's router) exits with a code other than 0 or 3, or when the processes outlive the
world by more than their grace. It sends nothing; :func:`.local.run_local` stops the swarm
once it finishes.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

from chatterfree.runtime import exits
from chatterfree.runtime.role import Outbox, Role, Sub
from chatterfree.transport import keys, wire
from chatterfree.transport.link import Item, Link

from .plan import Service
from .swarm import GRACE_S

RECORDER_GRACE_S = 60.0  # the recorder also writes the viewer channels and the figures


class Process(Protocol):
    returncode: int | None

    def poll(self) -> int | None: ...


class Children(Protocol):
    """What the watch needs of the run's processes (a :class:`.swarm.Swarm`)."""

    def get(self, role: str) -> Process: ...

    def alive(self) -> Sequence[Process]: ...


@dataclass(frozen=True)
class WatchConfig:
    run: str
    every_s: float = 0.05  # how often the children's exits are looked at
    grace_s: float = GRACE_S
    recorder_grace_s: float = RECORDER_GRACE_S


class StartupReport:
    """Tells the user, after a second of silence and then every few seconds, what the run's
    start-up waits for, until the first tick: the launcher spawning the processes, the world's
    router, the processes' liveliness tokens (how many are up, which are missing), or the
    leader's first reference. ``t0`` is when the command started (:func:`..progress.command_started`),
    so every figure counts from the command, the interpreter's and the spawning's time included."""

    def __init__(self, services: list[Service], say: Callable[[str], None] | None, t0: float,
                 now: Callable[[], float] = time.monotonic) -> None:
        self.expected = {(s.role, s.id) for s in services if s.role in ("world", "leader", "follower", "record")}
        self.up: set[tuple[str, int]] = set()
        self.say, self.t0, self.next, self.now = say, t0, t0 + 1.0, now
        self.running = False
        self.stage = "tokens"  # or "spawning" (with spawned/to_spawn) or "router" (with router)
        self.spawned = self.to_spawn = 0
        self.router = ""

    def spawning(self, total: int) -> None:
        """The launcher (again) starts processes, ``total`` of them in all."""
        self.stage, self.to_spawn = "spawning", total

    def spawned_one(self) -> None:
        self.spawned += 1
        self.tell(self.now())

    def waiting_for_router(self, endpoint: str) -> None:
        self.stage, self.router = "router", endpoint

    def waiting_for_tokens(self) -> None:
        self.stage = "tokens"

    def token(self, run: str, key: str, present: bool) -> None:
        parsed = keys.parse_alive(run, key)
        if parsed is not None:
            (self.up.add if present else self.up.discard)((parsed[0], parsed[1]))

    def started(self) -> None:
        if not self.running and self.say is not None and self.now() > self.t0 + 1.0:
            self.say(f"all {len(self.expected)} processes ready after {self.now() - self.t0:.1f} s; running")
        self.running = True

    def tell(self, now: float) -> None:
        if self.running or self.say is None or now < self.next:
            return
        self.next = now + 3.0
        ready = f"starting: {len(self.expected & self.up)}/{len(self.expected)} processes ready after {now - self.t0:.1f} s"
        if self.stage == "spawning":
            self.say(f"{ready}; spawning them ({self.spawned}/{self.to_spawn} started)")
            return
        if self.stage == "router":
            self.say(f"{ready}; waiting for the world's router on {self.router}")
            return
        missing = sorted(f"{r}/{i}" for r, i in self.expected - self.up)
        shown = ", ".join(missing[:6]) + (f" and {len(missing) - 6} more" if len(missing) > 6 else "")
        self.say(ready + (f"; waiting for {shown}" if missing else "; waiting for the leader's first reference"))


def tick_of(payload: bytes) -> int:
    """The tick of a clock payload (0 for one that does not decode)."""
    try:
        return wire.decode(payload, wire.Clock).k
    except wire.WireError:
        return 0


class RunWatch(Role):
    """Progress and start-up from the clock and the tokens; the end of the run from the children's exits."""

    role = "orchestrator"
    #: progress needs no tick at once: the clocks that came in this long are taken together
    #: (the ring keeps the newest four), instead of a wake-up and a decode for every tick
    PACE_S = 0.05

    def __init__(self, cfg: WatchConfig, children: Children, startup: StartupReport, out: Outbox, ctx: wire.Ctx, *,
                 progress: Callable[[int], None] | None = None, now: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        super().__init__(out, ctx, now)
        self.cfg, self.children, self.startup, self.progress, self.sleep = cfg, children, startup, progress, sleep
        self.world, self.recorder = children.get("world"), children.get("record")
        self.world_exit_at: float | None = None
        self.next = now() + cfg.every_s
        self.waiting_on = "clock"
        self.on_raw("clock", self.on_clock)
        self.on_tokens("alive", lambda key, present: startup.token(cfg.run, key, present))

    def nap(self, seconds: float) -> None:
        self.sleep(seconds)

    def subscriptions(self) -> list[Sub]:
        return [Sub(keys.clock(self.cfg.run), "clock", mode="ring", capacity=4),
                Sub(keys.alive_prefix(self.cfg.run), "alive", mode="tokens")]

    def on_clock(self, item: Item) -> None:
        """Any clock ends the start-up report; progress shows the tick it carries (1-based)."""
        self.startup.started()
        if self.progress is not None:
            self.progress(tick_of(item.payload) + 1)

    def deadline(self) -> float:
        return self.next

    def on_time(self) -> None:
        now = self.now()
        self.next = now + self.cfg.every_s
        self.startup.tell(now)
        world, recorder = self.world, self.recorder
        if world.poll() is not None and self.world_exit_at is None:
            self.world_exit_at = now
            if world.returncode not in (exits.OK, exits.DEGRADED):
                self.finish(exits.OK)  # the world (the run's router) ended the run badly: nothing else can finish
                return
        if recorder.poll() is not None and world.poll() is None:
            self.sleep(0.2)  # the world ends the run on the recorder's lost token; give it a moment
        alive = self.children.alive()
        if not alive:
            self.finish(exits.OK)
            return
        if self.world_exit_at is not None:
            late = now - self.world_exit_at
            others = [p for p in alive if p is not recorder]
            if (others and late > self.cfg.grace_s) or late > self.cfg.recorder_grace_s:
                self.finish(exits.OK)


def declare(link: Link, subs: list[Sub]) -> None:
    """The watch's inputs on ``link``: its ring channels and its token watches."""
    for sub in subs:
        if sub.mode == "tokens":
            link.watch_liveliness(sub.key_expr, sub.tag, history=True)
        else:
            link.channel(sub.key_expr, sub.tag, capacity=sub.capacity, ring=sub.mode == "ring")
