"""The live view: one read-only client of a running swarm that feeds Rerun and a Foxglove server.

``chatterfree view --run ID --connect ENDPOINT`` joins a run over Zenoh like any outside
client (a local run, a compose swarm, hosts apart): it fetches the run config, reads
``clock``, ``applied``, ``event`` and ``done``, and shows the run while it goes on, in
Rerun (the replay's blueprint and entity paths, on the sim-time timeline) and/or on a
Foxglove WebSocket server (the run log's viewer channels and schemas). ``chatterfree run
--view/--foxglove`` starts it as one more child process.

It never slows the lockstep: ``clock`` and ``applied`` arrive on ring channels (a viewer that
falls behind loses the oldest samples, the network never waits for it), it draws at most
``max_fps`` frames per second of wall time, and each frame takes the newest tick (latest
wins). Ticks it never drew are counted as dropped. It publishes nothing on the run's keys
and declares no liveliness token, so the world neither waits for it nor misses it.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from chatterfree.consensus.metrics import formation_errors
from chatterfree.drawing.foxglove import FoxgloveFrames, channel_schemas
from chatterfree.drawing.style import SceneGeometry
from chatterfree.runtime import exits
from chatterfree.runtime.exits import UsageError
from chatterfree.runtime.inputs import Inputs
from chatterfree.runtime.process import Connection, RunSetup, connect, fetch_run
from chatterfree.runtime.role import NOWHERE, Role, Sub
from chatterfree.runtime.role import run as run_role
from chatterfree.runtime.stopflag import StopFlag
from chatterfree.transport import keys, wire
from chatterfree.transport.link import Item

__all__ = ["LiveConfig", "LiveStats", "LiveViewer", "LiveFollow", "FoxgloveOut", "main"]

LATCHED = ("/events", "/events/detail")  # rare channels: a client that subscribes late gets the last message
WORLD_LOST_GRACE_S = 1.0


@dataclass(frozen=True)
class LiveConfig:
    """What ``chatterfree view`` is asked to do."""

    connection: Connection
    startup_timeout: float = 30.0
    rerun: bool = True
    save: str | None = None  # write the Rerun stream to this .rrd
    url: str | None = None  # stream to the Rerun viewer at this gRPC URL (else spawn one)
    foxglove_port: int | None = None
    foxglove_host: str = "127.0.0.1"
    max_fps: float = 20.0
    idle_timeout: float = 30.0  # no message of the run for this long ends the view
    trail_s: float = 10.0
    camera: str = "follow"


@dataclass
class LiveStats:
    frames: int = 0  # scene frames drawn
    first_tick: int | None = None
    last_tick: int | None = None
    dropped: int = 0  # ticks between the first and the last drawn that were never drawn
    controls: int = 0  # applied messages drawn
    events: int = 0
    done: bool = False

    def line(self) -> str:
        span = "no tick" if self.first_tick is None else f"ticks {self.first_tick}..{self.last_tick}"
        return (f"viewer: {self.frames} frames ({span}), {self.dropped} ticks dropped (latest wins), "
                f"{self.controls} control frames, {self.events} events, run {'done' if self.done else 'not done'}")


class FoxgloveOut:
    """A Foxglove WebSocket server with the run log's viewer channels and schemas."""

    def __init__(self, host: str, port: int, name: str) -> None:
        import foxglove

        self._foxglove = foxglove
        self.context = foxglove.Context()
        self.channels: dict[str, Any] = {}
        self.last: dict[str, tuple[bytes, int]] = {}
        self._lock = threading.Lock()
        outer = self

        class Listener(foxglove.ServerListener):
            def on_subscribe(self, client: Any, channel: Any) -> None:
                outer._replay_latched(channel.topic)

        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context, server_listener=Listener())
        except Exception as exc:  # port taken, address not local
            raise UsageError(f"--foxglove {port}: cannot start the Foxglove server on {host}:{port}: {' '.join(str(exc).split())}") \
                from None
        for topic, encoding, name_, sch_enc, data in channel_schemas():
            self.channels[topic] = foxglove.Channel(topic, schema=foxglove.Schema(name=name_, encoding=sch_enc, data=data),
                                                    message_encoding=encoding, context=self.context)

    @property
    def port(self) -> int:
        return int(self.server.port)

    def log(self, topic: str, payload: bytes, t_ns: int) -> None:
        if topic in LATCHED:
            with self._lock:
                self.last[topic] = (payload, t_ns)
        self.channels[topic].log(payload, log_time=t_ns)

    def _replay_latched(self, topic: str) -> None:
        with self._lock:
            last = self.last.get(topic)
        if last is not None:
            self.channels[topic].log(last[0], log_time=last[1])

    def close(self) -> None:
        try:
            self.server.stop()
        except Exception:  # already stopped
            pass


@dataclass
class LiveViewer:
    """Draws a run from its world's messages; sinks are optional (tests drive it without Zenoh)."""

    setup: RunSetup
    rerun_scene: Any | None = None  # drawing.rerun.LiveScene, logging into the current recording
    send_blueprint: Callable[[Any], None] | None = None
    foxglove: FoxgloveOut | None = None
    stats: LiveStats = field(default_factory=LiveStats)

    def __post_init__(self) -> None:
        sc = self.setup.scenario
        self.geom = SceneGeometry.from_scenario(sc)
        self.ctx = wire.Ctx(robots=sc.n, edges=len(sc.edge_list))
        self.frames = FoxgloveFrames(self.geom) if self.foxglove is not None else None
        self.last_links: tuple[np.ndarray, np.ndarray] = (np.ones(len(sc.edge_list), bool), np.zeros(sc.n, bool))
        self._scene_frames = 0

    def started(self, run_id: str) -> None:
        """Say on the event channels who is watching (latched, so a late Foxglove client sees it)."""
        sc = self.setup.scenario
        note = {"k": 0, "type": "viewer", "level": "info", "run": run_id, "scenario": sc.name, "robots": sc.n}
        self._foxglove_event(note)

    def clock(self, msg: wire.Clock) -> None:
        s = self.stats
        if s.last_tick is not None:
            if msg.k <= s.last_tick:
                return
            s.dropped += msg.k - s.last_tick - 1
        else:
            s.first_tick = msg.k
        s.last_tick = msg.k
        poses = np.asarray(msg.poses, dtype=np.float64)
        leader = np.asarray(msg.leader, dtype=np.float64)
        edge_up = np.asarray(msg.edges_up, dtype=bool)
        pin_up = np.asarray(msg.pins_up, dtype=bool)
        self.last_links = (edge_up, pin_up)
        self._draw(msg.k, poses, leader, edge_up, pin_up)

    def _draw(self, k: int, poses: np.ndarray, leader: np.ndarray, edge_up: np.ndarray, pin_up: np.ndarray) -> None:
        if self.rerun_scene is not None:
            self.rerun_scene.frame(k, poses, leader, edge_up, pin_up)
        if self.foxglove is not None and self.frames is not None:
            t = k * self.geom.dt
            t_ns = int(round(t * 1e9))
            err = formation_errors(poses[None], leader[None], self.geom.offsets)[0]
            for topic, payload in self.frames.metrics(k, t, err, None, edge_up, pin_up):
                self.foxglove.log(topic, payload, t_ns)
            trails = self._scene_frames % 5 == 0
            for topic, payload in self.frames.picture(t_ns, poses, leader, edge_up, pin_up, trails=trails):
                self.foxglove.log(topic, payload, t_ns)
        self._scene_frames += 1
        self.stats.frames += 1

    def applied(self, msg: wire.Applied) -> None:
        u = np.asarray(msg.u, dtype=np.float64)
        if self.rerun_scene is not None:
            bp = self.rerun_scene.controls(msg.k, u)
            if bp is not None and self.send_blueprint is not None:
                self.send_blueprint(bp)
        if self.foxglove is not None:
            t = msg.k * self.geom.dt
            payload = json.dumps({"k": msg.k, "t": t, "v": u[:, 0].tolist(), "omega": u[:, 1].tolist()}).encode()
            self.foxglove.log("/metrics/controls", payload, int(round(t * 1e9)))
        self.stats.controls += 1

    def event(self, msg: wire.Event) -> None:
        ev = {"k": msg.k, "type": msg.type, "level": msg.level, **msg.detail}
        if self.rerun_scene is not None:
            self.rerun_scene.event(ev)
        self._foxglove_event(ev)
        self.stats.events += 1

    def _foxglove_event(self, ev: dict[str, Any]) -> None:
        if self.foxglove is not None and self.frames is not None:
            for topic, t_ns, payload in self.frames.event(ev, self.geom.dt):
                self.foxglove.log(topic, payload, t_ns)

    def done(self, msg: wire.Done) -> None:
        """The final poses of the run, drawn as its last frame."""
        if self.stats.last_tick is None or msg.k > self.stats.last_tick:
            if self.stats.last_tick is not None:
                self.stats.dropped += msg.k - self.stats.last_tick - 1
            else:
                self.stats.first_tick = msg.k
            self.stats.last_tick = msg.k
            self._draw(msg.k, np.asarray(msg.poses, dtype=np.float64), np.asarray(msg.leader, dtype=np.float64), *self.last_links)
        self.stats.done = True


class LiveFollow(Role):
    """The live view's watch of a run, on the one role loop: ``clock`` and ``applied`` keep only
    their newest sample until the next frame (at most ``max_fps`` a second of wall time),
    events are drawn as they come, and the run's ``done`` is its last frame. It ends there, a
    moment after the world's token goes without one, or after ``idle_timeout`` without any
    message; it publishes nothing."""

    role = "viewer"
    LOOK_S = 0.1

    def __init__(self, viewer: LiveViewer, cfg: LiveConfig, run: str, now: Callable[[], float] = time.monotonic) -> None:
        super().__init__(NOWHERE, viewer.ctx, now)
        self.viewer, self.cfg, self.run_id = viewer, cfg, run
        self.period = 1.0 / cfg.max_fps if cfg.max_fps > 0 else 0.0
        self.pending: dict[str, Item] = {}  # the newest undrawn clock and applied (the ticks in between are counted as dropped by their k)
        self.next_frame = self.last_seen = now()
        self.ending_at: float | None = None
        self.waiting_on = "clock"
        self.on_raw("clock", self.keep)
        self.on_raw("applied", self.keep)
        self.on("event", wire.Event, self.on_event)
        self.on("done", wire.Done, self.on_done)
        self.on_tokens("world", self.on_world)

    @staticmethod
    def inputs(run: str) -> list[Sub]:
        """Declared before the run config is fetched, so that nothing of the run is missed."""
        return [Sub(keys.clock(run), "clock", "ring", capacity=8), Sub(keys.applied(run), "applied", "ring", capacity=8),
                Sub(keys.event(run), "event", "watch"), Sub(keys.done(run), "done", "watch"),
                Sub(keys.alive_prefix(run, "world", 0), "world", "tokens")]

    def subscriptions(self) -> list[Sub]:
        return self.inputs(self.run_id)

    def handle(self, item: Item) -> None:
        self.last_seen = self.now()
        super().handle(item)

    def keep(self, item: Item) -> None:
        self.pending[item.tag] = item

    def on_event(self, msg: wire.Event, item: Item) -> None:
        self.viewer.event(msg)

    def on_done(self, msg: wire.Done, item: Item) -> None:
        if not self.viewer.stats.done:
            self.draw()
            self.viewer.done(msg)
            self.finish(exits.OK)

    def on_world(self, key: str, present: bool) -> None:
        if not present and self.ending_at is None:
            self.ending_at = self.now() + WORLD_LOST_GRACE_S

    def flush(self) -> None:
        if self.pending and self.now() >= self.next_frame:
            self.draw()
            self.next_frame = self.now() + self.period

    def draw(self) -> None:
        clock, applied = self.pending.pop("clock", None), self.pending.pop("applied", None)
        if clock is not None and (c := _decode(clock, wire.Clock, self.ctx)) is not None:
            self.viewer.clock(c)
        if applied is not None and (a := _decode(applied, wire.Applied, self.ctx)) is not None:
            self.viewer.applied(a)

    def deadline(self) -> float | None:
        due = min(self.last_seen + self.cfg.idle_timeout, self.next_frame if self.pending else math.inf)
        return due if self.ending_at is None else min(due, self.ending_at)

    def on_time(self) -> None:
        now = self.now()
        if self.ending_at is not None and now >= self.ending_at:
            self.finish(exits.OK)
        elif now >= self.last_seen + self.cfg.idle_timeout:
            print(f"viewer: no message of run {self.run_id!r} for {self.cfg.idle_timeout:g} s; stopping", flush=True)
            self.finish(exits.OK)


def _decode(item: Item, cls: type[wire.M], ctx: wire.Ctx) -> wire.M | None:
    try:
        return wire.decode(item.payload, cls, ctx)
    except wire.WireError:
        return None


def main(cfg: LiveConfig) -> int:
    """``chatterfree view``: returns the exit code."""
    from chatterfree.drawing import rerun as rview

    if cfg.rerun and not cfg.save and not cfg.url:
        rview.spawnable_viewer()  # a missing viewer binary is bad input, before anything connects
    stop = StopFlag()
    link = connect(cfg.connection, cfg.startup_timeout)
    fox: FoxgloveOut | None = None
    rec = None
    viewer: LiveViewer | None = None
    try:
        run = link.run_id
        inputs = Inputs(link).declare(LiveFollow.inputs(run))
        setup = fetch_run(link, cfg.startup_timeout, stop=lambda: bool(stop))
        # subscribed: from here on it sees the newest tick and the run's done, so a world that awaits
        # it may start (opening the Rerun sink can take seconds on a loaded machine)
        link.declare_token(keys.alive(run, "viewer", 0, link.zid))
        scene = None
        if cfg.rerun:
            opts = rview.ViewOptions(trail_s=cfg.trail_s, camera="fit" if cfg.camera == "fit" else "follow")
            scene = rview.LiveScene(SceneGeometry.from_scenario(setup.scenario), opts)
            rec = rview.open_sink("chatterfree", save=cfg.save, url=cfg.url, recording_id=run)
            bp = scene.start()
            rec.send_blueprint(bp, make_active=True, make_default=True)
        if cfg.foxglove_port is not None:
            fox = FoxgloveOut(cfg.foxglove_host, cfg.foxglove_port, f"chatterfree {run}")
            print(f"viewer: Foxglove WebSocket server on ws://{cfg.foxglove_host}:{fox.port}", flush=True)
        viewer = LiveViewer(setup, rerun_scene=scene, foxglove=fox,
                            send_blueprint=None if rec is None else lambda bp: rec.send_blueprint(bp, make_active=True, make_default=True))
        viewer.started(run)
        print(f"viewer: following run {run!r} ({setup.scenario.name}, {setup.scenario.n} robots)", flush=True)
        return run_role(LiveFollow(viewer, cfg, run), inputs.recv, inputs.drain, link.take_all, lambda: bool(stop))
    except KeyboardInterrupt:
        return exits.INTERRUPTED
    finally:
        if viewer is not None:
            print(viewer.stats.line(), flush=True)
        if rec is not None:
            try:
                rec.flush(timeout_sec=10.0)
                rec.disconnect()
            except Exception as exc:  # a viewer that went away: the run itself is unaffected
                print(f"viewer: could not flush the Rerun stream: {exc}", file=sys.stderr, flush=True)
        if fox is not None:
            fox.close()
        link.close()
