"""``chatterfree ros2``: a read-only mirror of a running swarm on a ROS 2 graph.

It joins the run like the live viewer (a client of its router that fetches the run config and
reads the world's ``clock``, ``applied`` and ``done``) and republishes every tick it sees as
ROS 2 messages (:mod:`chatterfree.transport.ros2.messages`: ``/clock``, ``/tf``,
``/<ns>/odom``, ``/leader/odom``, and ``/<ns>/cmd_vel`` only when asked), in rmw_zenoh's
format (keys, liveliness tokens, attachments) or the DDS bridge's.

It never makes the lockstep wait: the world publishes its per-tick keys with DROP congestion
control, and this role reads them on ring channels of :data:`RING` samples (a mirror that keeps
up gets every tick; one that falls behind loses the oldest, which are counted as dropped). It
takes them in batches (:attr:`Bridge.PACE_S`): a tick goes out at most 20 ms after it came, and
the bridge's thread wakes once for all the ticks of that time rather than once for each. A
bridge that joins late first gets the ticks the world still keeps in its cache. Tick k is
published once its clock (the poses p_k) and its applied (the twist u_k) are both there; the
run's final poses (tick K, from ``done``) are always published, after the ticks it still holds.
It puts nothing on the run's keys and never makes a tick wait; it declares its liveliness token
``alive/ros2/0/<zid>`` like every process of the run, so that a world that is the run's router
stays (at most a minute) until the bridge has published what it holds. Its
ROS 2 publishers use BLOCK congestion control: a ROS 2 subscriber that keeps up gets every
tick, and one that cannot slows this bridge down (whose ring then drops old ticks, counted),
never the world.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

from chatterfree.consensus.scenario import Scenario
from chatterfree.runtime import exits
from chatterfree.runtime.process import RoleConfig, RunSetup, run_process
from chatterfree.runtime.role import Outbox, Role, Sub
from chatterfree.runtime.ticks import TickGuard
from chatterfree.runtime.worldwatch import WorldWatch
from chatterfree.transport import keys, wire
from chatterfree.transport.link import Item, Link
from chatterfree.transport.ros2.messages import RunTopics, Topic

if TYPE_CHECKING:
    from chatterfree.transport.ros2.node import RosPublisher

__all__ = ["BridgeConfig", "BridgeStats", "Bridge", "RosOut", "NodeOut", "RING", "node_name", "main"]

#: samples a ring channel keeps: 10 s of a 10 ms tick, what the world's cache holds at least
RING = 1000
LINGER_S = 1.0  # the session stays open this long after the last tick: what is queued still goes out
DONE_GRACE_S = 1.0  # after done, the bridge ends once no queued tick has come out for this long


@dataclass(frozen=True)
class BridgeConfig:
    """What ``chatterfree ros2`` is asked to do (the run and its router come from the RoleConfig)."""

    run: str
    domain: int = 0
    namespace: str = "robot{i}"
    format: str = "rmw_zenoh"
    distro: str = "jazzy"
    cmd_vel: bool = False
    startup_timeout: float = 30.0  # no tick of the run for this long ends the bridge
    idle_timeout: float = 30.0  # no tick for this long once the run went on ends it


class RosOut(Protocol):
    """Where the ROS 2 messages go: a ROS 2 node on Zenoh in a process, a list in a unit test."""

    def open(self) -> None:
        """Declare the node and its publishers (after the bridge's subscriptions: they come first)."""

    def publish(self, topic: Topic, payload: bytes) -> None: ...


@dataclass
class BridgeStats:
    published: int = 0  # ticks published
    first_tick: int | None = None
    last_tick: int | None = None
    dropped: int = 0  # ticks between the first and the last published that were never published
    final: bool = False  # the run's final poses were published
    cpu_s: float = 0.0  # CPU of the bridge's thread spent publishing the ticks (encode, put)
    started: float = field(default_factory=time.process_time)

    def line(self, rejected: dict[str, int]) -> str:
        span = "no tick" if self.first_tick is None else f"ticks {self.first_tick}..{self.last_tick}"
        total = time.process_time() - self.started  # every thread of the process: decoding, Zenoh's own
        per_tick = (f", {1e6 * self.cpu_s / self.published:.0f} us CPU per tick publishing, {1e6 * total / self.published:.0f} us "
                    "CPU per tick in all" if self.published else "")
        rej = f"; rejected {rejected}" if rejected else ""
        return (f"ros2: published {self.published} ticks ({span}), {self.dropped} dropped{per_tick}, final pose "
                f"{'published' if self.final else 'not published'}{rej}")


class _ReadOnly:
    """The bridge's outbox of wire messages: it sends none."""

    def send(self, key: str, msg: wire.Message) -> None:
        raise RuntimeError(f"the ROS 2 bridge is read-only; it does not send on {key}")


class Bridge(Role):
    role = "ros2"
    #: the ticks that came in meanwhile are published every 20 ms, not one wake-up per tick: at 250
    #: ticks/s a wake-up for five (the bridge's CPU per tick about a third lower, docs/performance.md)
    PACE_S = 0.02

    def __init__(self, cfg: BridgeConfig, sc: Scenario, ros: RosOut, *, now: Callable[[], float] = time.monotonic,
                 cpu: Callable[[], float] = time.thread_time) -> None:
        super().__init__(_ReadOnly(), wire.Ctx(robots=sc.n, edges=len(sc.edge_list)), now)
        self.cfg, self.sc, self.ros = cfg, sc, ros
        self.topics = RunTopics(sc.n, cfg.namespace, cmd_vel=cfg.cmd_vel)
        self._tick_topics = self.topics.topics()  # in the order of RunTopics.payloads
        self.dt_ns = sc.dt * 1e9
        self.stats = BridgeStats()
        self.world = WorldWatch(cfg.run, sc.ticks, now)
        self.clock_guard, self.applied_guard = TickGuard(sc.ticks - 1), TickGuard(sc.ticks - 1)
        self._clocks: dict[int, wire.Clock] = {}
        self._applied: dict[int, wire.Applied] = {}
        self._early: list[tuple[str, wire.Message, Item]] = []  # before the world's token was seen
        self._cpu = cpu
        self.done: wire.Done | None = None
        self.done_at = 0.0
        self.last_seen = now()
        self.waiting_on = "applied"
        self.on("clock", wire.Clock, self.on_clock)
        self.on("applied", wire.Applied, self.on_applied)
        self.on("done", wire.Done, self.on_done)
        self.on_tokens("world", self.on_world)

    def start(self) -> None:
        self.ros.open()
        self.stats.started = time.process_time()  # the CPU per tick leaves out start-up (type hashes)

    def subscriptions(self) -> list[Sub]:
        run = self.cfg.run
        return [Sub(keys.clock(run), "clock", "ring", RING, history=RING), Sub(keys.applied(run), "applied", "ring", RING, history=RING),
                Sub(keys.done(run), "done", "watch"), Sub(keys.alive_prefix(run, "world", 0), "world", "tokens")]

    # ------------------------------------------------------------------ inputs
    def _admit(self, tag: str, msg: wire.Clock | wire.Applied, item: Item, guard: TickGuard) -> bool:
        if not self.world.sessions:
            if len(self._early) < 2 * RING:
                self._early.append((tag, msg, item))
            else:
                self.rejected.count("before_world")
            return False
        if not self.world.from_world(item.source):
            self.rejected.count("not_from_world")
            return False
        if self.stats.last_tick is not None and msg.k <= self.stats.last_tick:
            self.rejected.count("stale_tick")
            return False
        why = guard.admit(msg.k)
        if why is not None:
            self.rejected.count(why)
            return False
        self.last_seen = self.now()
        return True

    def on_clock(self, msg: wire.Clock, item: Item) -> None:
        if self._admit("clock", msg, item, self.clock_guard):
            self._half(msg.k, msg, self._clocks, self._applied)

    def on_applied(self, msg: wire.Applied, item: Item) -> None:
        if self._admit("applied", msg, item, self.applied_guard):
            self._half(msg.k, msg, self._applied, self._clocks)

    def _half(self, k: int, msg: wire.Clock | wire.Applied, mine: dict[int, Any], other: dict[int, Any]) -> None:
        """One half of tick k: publish the tick if the other is in, else keep it until that comes
        (a tick whose other half the ring lost never pairs)."""
        partner = other.pop(k, None)
        if partner is None:
            mine[k] = msg
            while len(mine) > RING:
                mine.pop(min(mine))
        elif isinstance(msg, wire.Clock):
            self._pair(k, msg, partner)
        else:
            self._pair(k, partner, msg)

    def _pair(self, k: int, clock: wire.Clock, applied: wire.Applied) -> None:
        """Both halves of tick k are in: publish it; the halves held of older ticks never pair now."""
        self._publish(k, clock.poses, clock.leader, applied.u)
        for pending in (self._clocks, self._applied):
            if pending:
                for old in [j for j in pending if j <= k]:
                    del pending[old]
        if self.done is not None:
            self._maybe_end()

    def on_done(self, msg: wire.Done, item: Item) -> None:
        """The run is over: publish its final poses once the ticks still queued before it are out
        (done travels apart from the per-tick keys and a bridge may be behind), or once none has
        come out for :data:`DONE_GRACE_S` (the rest were lost)."""
        why = self.world.refuse_done(msg, item.source, self.stats.last_tick if self.stats.last_tick is not None else -1)
        if why is not None:
            self.rejected.count(why)
            return
        if self.done is None:
            self.done, self.done_at = msg, self.now()
        self._maybe_end()

    def _maybe_end(self) -> None:
        d = self.done
        if d is None or self.finished:
            return
        behind = self.stats.last_tick is None or self.stats.last_tick < d.k - 1
        if behind and self.now() < self.done_at + DONE_GRACE_S:
            return
        if self.stats.last_tick is None or d.k > self.stats.last_tick:
            self._publish(d.k, d.poses, d.leader, None)
            self.stats.final = True
        self.finish(exits.OK)

    def on_world(self, key: str, present: bool) -> None:
        self.world.on_token(key, present)
        if present and self._early:
            early, self._early = self._early, []
            for tag, msg, item in early:
                (self.on_clock if tag == "clock" else self.on_applied)(msg, item)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ output
    def _publish(self, k: int, poses: tuple[tuple[float, float, float], ...], leader: tuple[float, ...],
                 u: tuple[tuple[float, float], ...] | None) -> None:
        t0 = self._cpu()
        s = self.stats
        if s.last_tick is None:
            s.first_tick = k
        else:
            s.dropped += k - s.last_tick - 1
        s.last_tick = k
        publish = self.ros.publish
        for topic, payload in zip(self._tick_topics, self.topics.payloads(round(k * self.dt_ns), poses, leader, u)):
            publish(topic, payload)
        s.published += 1
        s.cpu_s += self._cpu() - t0
        if self.done is not None:
            self.done_at = self.now()  # progress: the grace runs from the last tick out

    # ------------------------------------------------------------------ time
    def deadline(self) -> float | None:
        if self.done is not None:
            return self.done_at + DONE_GRACE_S
        gone = self.world.deadline()
        if gone is not None:
            return gone
        wait = self.cfg.startup_timeout if self.stats.last_tick is None else self.cfg.idle_timeout
        return self.last_seen + wait

    def on_time(self) -> None:
        if self.done is not None:
            self._maybe_end()
            return
        if self.now() < (self.deadline() or math.inf):
            return
        if self.world.gone_at is not None:
            print(f"ros2: the world of run {self.cfg.run!r} is gone without its done; stopping", file=sys.stderr, flush=True)
        else:
            print(f"ros2: no tick of run {self.cfg.run!r} for {self.now() - self.last_seen:.0f} s; stopping", file=sys.stderr, flush=True)
        self.finish(exits.ABORTED)


def node_name(run: str) -> str:
    """The ROS 2 node name of the bridge of ``run`` (letters, digits and _)."""
    return "chatterfree_" + "".join(c if c.isalnum() else "_" for c in run)


class NodeOut:
    """The bridge's ROS 2 node on the link's session: one publisher per topic."""

    def __init__(self, link: Link, cfg: BridgeConfig, topics: list[Topic]) -> None:
        self.link, self.cfg, self.topics = link, cfg, topics
        self.pubs: dict[str, RosPublisher] = {}

    def open(self) -> None:
        """The node's token and one publisher per topic (loading the distro's type hashes takes a second)."""
        from chatterfree.transport.ros2.node import RosNode

        cfg = self.cfg
        self.node = RosNode(self.link.session, name=node_name(cfg.run), domain=cfg.domain, distro=cfg.distro, format=cfg.format)
        self.pubs = {t.name: self.node.publisher(t, block=True) for t in self.topics}
        for t in self.topics:
            self.node.watch_foreign(t)

    def foreign(self) -> dict[str, int]:
        """Samples other sessions put on the bridge's topics, by topic."""
        return dict(sorted(self.node.foreign.items())) if self.pubs else {}

    def publish(self, topic: Topic, payload: bytes) -> None:
        self.pubs[topic.name].put(payload)


def config_of(cfg: RoleConfig) -> BridgeConfig:
    x = cfg.extra
    return BridgeConfig(run=cfg.connection.run, domain=int(x.get("domain", 0)),  # type: ignore[call-overload]
                        namespace=str(x.get("namespace", "robot{i}")), format=str(x.get("format", "rmw_zenoh")),
                        distro=str(x.get("distro", "jazzy")), cmd_vel=bool(x.get("cmd_vel", False)),
                        startup_timeout=max(30.0, cfg.startup_timeout), idle_timeout=max(30.0, cfg.startup_timeout))


def main(cfg: RoleConfig) -> int:
    """``chatterfree ros2``: mirror the run until its done; returns the exit code."""
    bcfg = config_of(cfg)
    bridges: list[Bridge] = []
    outs: list[NodeOut] = []

    def build(rc: RoleConfig, setup: RunSetup, out: Outbox, link: Link) -> Bridge:
        sc = setup.scenario
        topics = RunTopics(sc.n, bcfg.namespace, cmd_vel=bcfg.cmd_vel)
        ros = NodeOut(link, bcfg, topics.topics())
        bridge = Bridge(bcfg, sc, ros)
        bridges.append(bridge)
        outs.append(ros)
        print(f"ros2: mirroring run {bcfg.run!r} ({sc.name}, {sc.n} robots) on ROS 2 domain {bcfg.domain} as {bcfg.format} "
              f"({bcfg.distro}): {', '.join(t.name for t in topics.topics()[:4])}{' ...' if sc.n > 1 else ''}", flush=True)
        return bridge

    try:
        return run_process(cfg, build, linger_s=LINGER_S)
    finally:
        for b in bridges:
            print(b.stats.line(b.rejected.as_dict()), flush=True)
        for o in outs:
            if o.foreign():
                print(f"ros2: samples of other publishers on the bridge's topics: {o.foreign()}", flush=True)
