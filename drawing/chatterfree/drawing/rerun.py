"""A run in Rerun (rerun-sdk 0.47): the replay of a finished trace, the live scene, and the sinks.

Two ways in, one picture. :func:`replay_trace` logs a finished ``Trace`` in a few column
sends (:func:`log_trace`); :class:`LiveScene` logs one frame at a time while a run goes on
(the live viewer of ``chatterfree view``). Both draw the scene defined once in
:mod:`.rerunscene`: its entity paths, styles, frame geometry and layout (:func:`blueprint`).
:func:`open_sink` writes an ``.rrd``, streams to a viewer, or spawns one.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from chatterfree.consensus.metrics import formation_errors
from chatterfree.runtime.exits import UsageError

from . import rerunscene as scene
from .rerunscene import (
    ERROR_FLOOR,
    TIMELINE,
    TRAIL_HZ,
    TRAIL_SAMPLE_S,
    ViewOptions,
    Windows,
    blueprint,
    control_windows,
    robot_path,
)
from .style import SceneGeometry

__all__ = ["TIMELINE", "ViewOptions", "ReplayResult", "blueprint", "log_trace", "replay_trace", "LiveScene", "Windows",
           "find_viewer", "spawnable_viewer", "open_sink", "control_windows", "robot_path", "ERROR_FLOOR"]


@dataclass
class ReplayResult:
    ticks: int  # number of ticks K replayed (states 0..K)
    recovered: bool  # True if the log was truncated and only its complete prefix was replayed
    save: str | None
    messages_read: int | None = None


# ----------------------------------------------------------------------------------- replay
def _fit(points: np.ndarray, geom: SceneGeometry, margin: float) -> tuple[np.ndarray, float, float]:
    """Centre and half extents of a still view around ``points`` (and the obstacles)."""
    pts = points[np.isfinite(points).all(axis=1)]
    if len(geom.obstacles):
        o = geom.obstacles
        pts = np.concatenate([pts, o[:, :2] - o[:, 2:3], o[:, :2] + o[:, 2:3]])
    if len(pts) == 0:
        return np.zeros(2), 1.0, 1.0
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    return 0.5 * (lo + hi), float(0.5 * (hi - lo)[0]), float(0.5 * (hi - lo)[1])


def _camera_columns(center: np.ndarray) -> Any:
    rows = len(center)
    return rr.Transform3D.columns(translation=np.c_[center, np.zeros(rows)], scale=np.tile([1.0, -1.0, 1.0], (rows, 1)))


def log_trace(trace: Any, geom: SceneGeometry, opts: ViewOptions = ViewOptions()) -> rrb.Blueprint:
    """Log a whole Trace into the current recording; returns the blueprint that fits it."""
    n, dt = trace.robots, trace.dt
    poses = np.asarray(trace.poses, dtype=np.float64)
    leader = np.asarray(trace.leader, dtype=np.float64)
    K = trace.ticks
    times = trace.times
    s = geom.scale
    every = opts.scene_every(dt)
    frames = np.unique(np.r_[np.arange(0, K + 1, every), K])
    ft = times[frames]
    fidx = [rr.TimeColumn(TIMELINE, duration=ft)]
    xy = poses[:, :, :2]
    lead = leader[:, :2]
    center = lead + geom.formation_center[None, :]

    everything = np.concatenate([xy.reshape(-1, 2), lead])
    if opts.camera == "fit":
        c, hx, hy = _fit(everything, geom, 1.0 * s)
        cam = np.repeat(c[None, :], len(frames), axis=0)
        bounds = (hx, hy)
        region = (c[0] - hx, c[1] - hy, c[0] + hx, c[1] + hy)
    else:
        r = opts.radius(geom)
        cam = center[frames]
        bounds = (r, r)
        region = (float(cam[:, 0].min() - 2 * r), float(cam[:, 1].min() - 2 * r), float(cam[:, 0].max() + 2 * r),
                  float(cam[:, 1].max() + 2 * r))
    scene.log_static(geom, opts, region, lead, bounds)
    rr.send_columns(scene.CAMERA, indexes=fidx, columns=_camera_columns(cam))

    # robots and leader
    arrow = scene.arrow_length(geom)
    for i in range(1, n + 1):
        p = xy[frames, i - 1]
        rr.send_columns(robot_path(i, "marker"), indexes=fidx, columns=rr.Points2D.columns(positions=p))
        rr.send_columns(robot_path(i, "heading"), indexes=fidx,
                        columns=rr.Arrows2D.columns(origins=p, vectors=scene.headings(poses[frames, i - 1, 2], arrow)))
    rr.send_columns(scene.LEADER_MARKER, indexes=fidx, columns=rr.Points2D.columns(positions=lead[frames]))
    rr.send_columns(scene.LEADER_HEADING, indexes=fidx,
                    columns=rr.Arrows2D.columns(origins=lead[frames], vectors=scene.headings(leader[frames, 2], 0.8 * arrow)))

    # desired places, links
    outlines: list[np.ndarray] = []
    up_strips: list[np.ndarray] = []
    down_strips: list[np.ndarray] = []
    up_n, down_n = [], []
    edge_up = np.asarray(trace.edge_up, dtype=bool).reshape(K, -1)
    pin_up = np.asarray(trace.pin_up, dtype=bool).reshape(K, n)
    for k in frames.tolist():
        outlines.append(scene.outline(geom, lead[k]))
        ku = min(k, K - 1)
        if K > 0:
            up, down = scene.frame_links(geom, xy[k], lead[k], edge_up[ku], pin_up[ku])
        else:
            up, down = [], []
        up_strips += up
        down_strips += down
        up_n.append(len(up))
        down_n.append(len(down))
    places = lead[frames][:, None, :] + geom.offsets[None, :, :]
    rr.send_columns(scene.SLOTS, indexes=fidx, columns=rr.Points2D.columns(positions=places.reshape(-1, 2)).partition(
        np.full(len(frames), n)))
    rr.send_columns(scene.SLOT_OUTLINE, indexes=fidx,
                    columns=rr.LineStrips2D.columns(strips=outlines).partition(np.ones(len(frames), dtype=np.int64)))
    _send_strips(scene.LINKS_UP, fidx, up_strips, up_n)
    _send_strips(scene.LINKS_DOWN, fidx, down_strips, down_n)

    # trails: a point every TRAIL_SAMPLE_S, redrawn TRAIL_HZ times a second; a head segment joins
    # the newest drawn point to the marker at every scene frame
    sample = np.unique(np.r_[np.arange(0, K + 1, max(1, int(round(TRAIL_SAMPLE_S / dt)))), K])
    st = times[sample]
    redraw = frames[np.unique(np.r_[np.arange(0, len(frames), max(1, int(round(opts.scene_hz / TRAIL_HZ)))), len(frames) - 1])]
    tidx_trail = [rr.TimeColumn(TIMELINE, duration=times[redraw])]
    last_redraw = redraw[np.searchsorted(redraw, frames, side="right") - 1]  # for each scene frame, the trail drawn last
    for i in range(1, n + 1):
        pts = xy[sample, i - 1]
        strips = []
        for k in redraw.tolist():
            t = float(times[k])
            j1 = int(np.searchsorted(st, t, side="right"))
            j0 = int(np.searchsorted(st, t - opts.trail_s - 1e-9, side="left"))
            ts_w = np.r_[st[j0:j1], t]
            xy_w = np.concatenate([pts[j0:j1], xy[k : k + 1, i - 1]])
            strips += scene.trail_bands(ts_w, xy_w, t, opts.trail_s, opts.trail_bands)
        rr.send_columns(robot_path(i, "trail"), indexes=tidx_trail,
                        columns=rr.LineStrips2D.columns(strips=strips).partition(np.full(len(redraw), opts.trail_bands)))
        heads = [np.stack([xy[a, i - 1], xy[b, i - 1]]) for a, b in zip(last_redraw.tolist(), frames.tolist())]
        rr.send_columns(robot_path(i, "trail/head"), indexes=fidx,
                        columns=rr.LineStrips2D.columns(strips=heads).partition(np.ones(len(frames), dtype=np.int64)))

    # time series
    tidx = [rr.TimeColumn(TIMELINE, duration=times)]
    err = formation_errors(poses, leader, geom.offsets)
    log_err = np.log10(np.maximum(err, ERROR_FLOOR))
    for i in range(1, n + 1):
        rr.send_columns(scene.series("error", i), indexes=tidx, columns=rr.Scalars.columns(scalars=log_err[:, i - 1]))
    rr.send_columns(scene.ERROR_MAX, indexes=tidx,
                    columns=rr.Scalars.columns(scalars=np.log10(np.maximum(np.nanmax(err, axis=1), ERROR_FLOOR))))
    windows = Windows()
    if K > 0:
        uidx = [rr.TimeColumn(TIMELINE, duration=times[:K])]
        applied = np.asarray(trace.applied, dtype=np.float64)
        for i in range(1, n + 1):
            rr.send_columns(scene.series("v", i), indexes=uidx, columns=rr.Scalars.columns(scalars=applied[:, i - 1, 0]))
            rr.send_columns(scene.series("omega", i), indexes=uidx, columns=rr.Scalars.columns(scalars=applied[:, i - 1, 1]))
        windows = control_windows(applied, times[:K], opts.transient(geom))
        for e, (a, b) in enumerate(geom.edges[: edge_up.shape[1]]):
            _send_states(scene.lane(edge=(a, b)), times[:K], edge_up[:, e])
        for i in geom.pinned:
            _send_states(scene.lane(pin=i), times[:K], pin_up[:, i - 1])
    for ev in trace.events or []:
        log_event(ev, dt)
    return blueprint(geom, opts, windows, bounds)


def _send_strips(path: str, index: list[Any], strips: list[np.ndarray], counts: list[int]) -> None:
    if strips:
        rr.send_columns(path, indexes=index, columns=rr.LineStrips2D.columns(strips=strips).partition(np.asarray(counts)))


def _send_states(path: str, times: np.ndarray, up: np.ndarray) -> None:
    """One StateChange where the state changes (and at the start)."""
    if len(up) == 0:
        return
    change = np.r_[0, np.flatnonzero(up[1:] != up[:-1]) + 1]
    rr.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=times[change])],
                    columns=rr.StateChange.columns(state=["up" if x else "down" for x in up[change].tolist()]))


_LEVELS = {"info": rr.TextLogLevel.INFO, "warn": rr.TextLogLevel.WARN, "error": rr.TextLogLevel.ERROR}


def log_event(ev: dict[str, Any], dt: float) -> None:
    k = int(ev.get("k", 0))
    rr.set_time(TIMELINE, duration=float(k) * dt)
    detail = {key: v for key, v in ev.items() if key not in ("k", "type", "level")}
    text = f"{ev.get('type', '')}: " + ", ".join(f"{a}={b}" for a, b in detail.items()) if detail else str(ev.get("type", ""))
    rr.log(scene.EVENTS, rr.TextLog(text, level=_LEVELS.get(str(ev.get("level", "info")), rr.TextLogLevel.INFO)))


def find_viewer() -> str:
    """The Rerun viewer binary: the one installed next to this Python (the venv's), else on PATH."""
    import shutil
    import sys
    from pathlib import Path

    here = Path(sys.executable).with_name("rerun")
    if here.is_file():
        return str(here)
    found = shutil.which("rerun")
    if found:
        return found
    raise UsageError(f"no Rerun viewer found (neither {here} nor `rerun` on PATH): install the package into this venv "
                     "(make install) and use its rerun, or pass --save OUT.rrd to write a file instead")


def spawnable_viewer() -> str:
    """The viewer binary, if this machine can open its window; else a UsageError naming the fix."""
    import os
    import sys

    path = find_viewer()
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise UsageError("no display for the Rerun viewer (neither DISPLAY nor WAYLAND_DISPLAY is set): stream to a viewer "
                         "elsewhere with --view-url rerun+http://HOST:9876/proxy, or write a file with --save OUT.rrd")
    return path


def open_sink(application_id: str, *, save: str | None = None, url: str | None = None, recording_id: str | None = None,
              bp: rrb.Blueprint | None = None) -> rr.RecordingStream:
    """A recording that writes ``save``, streams to a viewer at ``url``, or spawns a viewer."""
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    rr.set_global_data_recording(rec)
    try:
        if save:
            rec.save(str(save), default_blueprint=bp)
        elif url:
            rec.connect_grpc(url, default_blueprint=bp)
        else:
            import os

            viewer_dir = os.path.dirname(spawnable_viewer())
            if viewer_dir not in os.environ.get("PATH", "").split(os.pathsep):
                os.environ["PATH"] = viewer_dir + os.pathsep + os.environ.get("PATH", "")
            rec.spawn(default_blueprint=bp)
    except (RuntimeError, OSError, ValueError) as exc:
        raise UsageError(f"cannot open the Rerun {'file' if save else 'viewer'}: {' '.join(str(exc).split())}") from None
    return rec


def replay_trace(trace: Any, geom: SceneGeometry, opts: ViewOptions = ViewOptions(), *, save: str | None = None,
                 url: str | None = None, application_id: str = "chatterfree", recording_id: str | None = None) -> ReplayResult:
    """Replay a Trace: ``save`` writes an .rrd headless, ``url`` streams to a running viewer, else a
    viewer is spawned (a missing viewer binary is a UsageError naming the fix)."""
    if not save and not url:
        spawnable_viewer()
    rec = open_sink(application_id, save=save, url=url, recording_id=recording_id)
    bp = log_trace(trace, geom, opts)
    rec.send_blueprint(bp, make_active=True, make_default=True)
    rec.flush(timeout_sec=30.0)
    rec.disconnect()
    return ReplayResult(ticks=trace.ticks, recovered=False, save=str(save) if save else None)


@dataclass
class LiveScene:
    """Logs a run frame by frame into the current recording, with the same paths and styles as a replay."""

    geom: SceneGeometry
    opts: ViewOptions = field(default_factory=ViewOptions)
    frames: int = 0
    _trails: list[deque[tuple[float, float, float]]] = field(default_factory=list)
    _trail_end: list[tuple[float, float]] = field(default_factory=list)
    _last_trail: float | None = None
    _leader_path: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=4000))
    _states: dict[str, bool] = field(default_factory=dict)
    _region: tuple[float, float, float, float] | None = None
    _applied: list[np.ndarray] = field(default_factory=list)
    _applied_t: list[float] = field(default_factory=list)
    _windows_sent: bool = False

    def start(self) -> rrb.Blueprint:
        self._trails = [deque() for _ in range(self.geom.robots)]
        self._trail_end = [(0.0, 0.0)] * self.geom.robots
        r = self.opts.radius(self.geom)
        scene.log_static(self.geom, self.opts, (-1.0, -1.0, 1.0, 1.0), None, (r, r))
        return blueprint(self.geom, self.opts)

    def _grow_grid(self, c: np.ndarray) -> None:
        r = self.opts.radius(self.geom)
        reg = self._region
        if reg is not None and reg[0] <= c[0] - r and reg[1] <= c[1] - r and reg[2] >= c[0] + r and reg[3] >= c[1] + r:
            return
        span = 4.0 * r
        new = (c[0] - span, c[1] - span, c[0] + span, c[1] + span)
        if reg is not None:
            new = (min(reg[0], new[0]), min(reg[1], new[1]), max(reg[2], new[2]), max(reg[3], new[3]))
        self._region = new
        scene.log_grid(new, 2.0 * r)

    def frame(self, k: int, poses: np.ndarray, leader: np.ndarray, edge_up: np.ndarray, pin_up: np.ndarray) -> None:
        """The scene and the formation error at tick k (poses (N, 3), leader [x0, y0, th0, ...])."""
        g = self.geom
        t = k * g.dt
        rr.set_time(TIMELINE, duration=t)
        xy = np.asarray(poses, dtype=np.float64)[:, :2]
        th = np.asarray(poses, dtype=np.float64)[:, 2]
        lead = np.asarray(leader[:2], dtype=np.float64)
        center = lead + g.formation_center
        self._grow_grid(center)
        rr.log(scene.CAMERA, rr.Transform3D(translation=[center[0], center[1], 0.0], scale=[1.0, -1.0, 1.0]))
        arrow = scene.arrow_length(g)
        redraw = self._last_trail is None or t - self._last_trail >= 1.0 / TRAIL_HZ - 1e-9
        if redraw:
            self._last_trail = t
        for i in range(1, g.robots + 1):
            p = xy[i - 1]
            rr.log(robot_path(i, "marker"), rr.Points2D.from_fields(positions=[p]))
            rr.log(robot_path(i, "heading"), rr.Arrows2D.from_fields(origins=[p], vectors=[scene.headings(th[i - 1], arrow)]))
            trail = self._trails[i - 1]
            if not trail or t - trail[-1][0] >= TRAIL_SAMPLE_S - 1e-9:
                trail.append((t, float(p[0]), float(p[1])))
            while trail and trail[0][0] < t - self.opts.trail_s:
                trail.popleft()
            if redraw:
                arr = np.asarray(list(trail) + [(t, float(p[0]), float(p[1]))], dtype=np.float64)
                rr.log(robot_path(i, "trail"), rr.LineStrips2D.from_fields(strips=scene.trail_bands(arr[:, 0], arr[:, 1:], t, self.opts.trail_s,
                                                                                       self.opts.trail_bands)))
                self._trail_end[i - 1] = (float(p[0]), float(p[1]))
            rr.log(robot_path(i, "trail/head"), rr.LineStrips2D.from_fields(strips=[np.array([self._trail_end[i - 1], p])]))
        th0 = float(leader[2])
        rr.log(scene.LEADER_MARKER, rr.Points2D.from_fields(positions=[lead]))
        rr.log(scene.LEADER_HEADING, rr.Arrows2D.from_fields(origins=[lead], vectors=[scene.headings(th0, 0.8 * arrow)]))
        self._leader_path.append((float(lead[0]), float(lead[1])))
        if len(self._leader_path) >= 2:
            rr.log(scene.LEADER_PATH, rr.LineStrips2D.from_fields(strips=[np.asarray(self._leader_path)]))
        rr.log(scene.SLOTS, rr.Points2D.from_fields(positions=scene.places(g, lead)))
        rr.log(scene.SLOT_OUTLINE, rr.LineStrips2D.from_fields(strips=[scene.outline(g, lead)]))
        up, down = scene.frame_links(g, xy, lead, np.asarray(edge_up, dtype=bool), np.asarray(pin_up, dtype=bool))
        rr.log(scene.LINKS_UP, rr.LineStrips2D.from_fields(strips=up))
        rr.log(scene.LINKS_DOWN, rr.LineStrips2D.from_fields(strips=down))
        err = formation_errors(np.asarray(poses, dtype=np.float64)[None], np.asarray(leader, dtype=np.float64)[None], g.offsets)[0]
        for i in range(1, g.robots + 1):
            rr.log(scene.series("error", i), rr.Scalars(math.log10(max(float(err[i - 1]), ERROR_FLOOR))))
        rr.log(scene.ERROR_MAX, rr.Scalars(math.log10(max(float(np.nanmax(err)), ERROR_FLOOR))))
        if g.settle_tol:
            rr.log(scene.ERROR_TOLERANCE, rr.Scalars(math.log10(g.settle_tol)))
        self._state_changes(t, edge_up, pin_up)
        self.frames += 1

    def _state_changes(self, t: float, edge_up: Sequence[bool] | np.ndarray, pin_up: Sequence[bool] | np.ndarray) -> None:
        lanes = [(scene.lane(edge=(a, b)), bool(edge_up[e])) for e, (a, b) in enumerate(self.geom.edges) if e < len(edge_up)]
        lanes += [(scene.lane(pin=i), bool(pin_up[i - 1])) for i in self.geom.pinned]
        for path, up in lanes:
            if self._states.get(path) != up:
                self._states[path] = up
                rr.log(path, rr.StateChange(state="up" if up else "down"))

    def controls(self, k: int, u: np.ndarray) -> rrb.Blueprint | None:
        """The applied (v, omega) of tick k. Returns a blueprint with the control windows once the
        transient is over (to be sent once), else None."""
        rr.set_time(TIMELINE, duration=k * self.geom.dt)
        u = np.asarray(u, dtype=np.float64)
        for i in range(1, self.geom.robots + 1):
            rr.log(scene.series("v", i), rr.Scalars(float(u[i - 1, 0])))
            rr.log(scene.series("omega", i), rr.Scalars(float(u[i - 1, 1])))
        self._applied.append(u)
        self._applied_t.append(k * self.geom.dt)
        tr = self.opts.transient(self.geom)
        if self._windows_sent or k * self.geom.dt < 2.0 * tr:
            return None
        self._windows_sent = True
        return blueprint(self.geom, self.opts, control_windows(np.stack(self._applied), np.asarray(self._applied_t), tr))

    def event(self, ev: dict[str, Any]) -> None:
        log_event(ev, self.geom.dt)
