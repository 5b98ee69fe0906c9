"""Foxglove views of a run: the channels that make a run's MCAP readable in Foxglove and in Rerun.

Pure builders of a run's per-tick state (foxglove-sdk's protobuf encoders, no I/O of their
own): :class:`FoxgloveFrames` turns one tick into ``(topic, payload)`` pairs. The recorder
writes them into run.mcap once the run is over (:func:`write_viewer_channels`), so the
lockstep never waits for them; the live viewer (``view.live``) logs the same pairs to a
Foxglove WebSocket server, so a layout works on both.

Channels (log time = sim time t = k * dt, in ns from the start of the run):

  /scene      foxglove.SceneUpdate      robots (coloured as in every view), their labels, the
                                        leader, desired places, links (down ones dashed red),
                                        obstacles (filled cylinders)
  /trails     foxglove.SceneUpdate      each robot's recent path
  /tf         foxglove.FrameTransforms  world -> robot_<i>, leader, formation (the camera frame)
  /robots     foxglove.PointCloud       robots and leader as coloured points (Rerun draws these)
  /events     foxglove.Log              topology changes, faults, intrusions
  /metrics/formation_error, /metrics/controls, /metrics/links, /events/detail    JSON + JSON Schema
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Iterator, Sequence
from typing import Any

import foxglove.messages as fm
import numpy as np

from . import style
from .style import SceneGeometry

__all__ = ["WORLD_FRAME", "FORMATION_FRAME", "JSON_SCHEMAS", "PROTO_TYPES", "FoxgloveFrames", "write_viewer_channels",
           "event_text", "channel_schemas"]

WORLD_FRAME = "world"
FORMATION_FRAME = "formation"
EVENTS_DETAIL_TOPIC = "/events/detail"

_LEVELS = {"info": fm.LogLevel.Info, "warn": fm.LogLevel.Warning, "error": fm.LogLevel.Error}


def _numbers(desc: str) -> dict[str, Any]:
    return {"type": "array", "items": {"type": ["number", "null"]}, "description": desc}


_TIME = {"k": {"type": "integer", "minimum": 0, "description": "tick"}, "t": {"type": "number", "description": "sim time [s]"}}
JSON_SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    "/metrics/formation_error": ("chatterfree.FormationError", {
        "type": "object",
        "properties": {**_TIME,
                       "per_robot": _numbers("||p_i - p_0 - d_i|| [m], robot ids 1..N"),
                       "max": {"type": ["number", "null"], "description": "max over robots [m]"},
                       "log10_per_robot": _numbers("log10 of per_robot [log10 m] (for a log-scale plot)"),
                       "log10_max": {"type": ["number", "null"], "description": "log10 of max [log10 m]"}},
        "required": ["k", "t", "per_robot", "max", "log10_per_robot", "log10_max"]}),
    "/metrics/controls": ("chatterfree.Controls", {
        "type": "object",
        "properties": {**_TIME,
                       "v": _numbers("applied linear speed [m/s], robot ids 1..N"),
                       "omega": _numbers("applied turn rate [rad/s], robot ids 1..N")},
        "required": ["k", "t", "v", "omega"]}),
    "/metrics/links": ("chatterfree.Links", {
        "type": "object",
        "properties": {**_TIME,
                       "edges_up": {"type": "array", "items": {"type": "integer", "enum": [0, 1]},
                                    "description": "1 if scenario edge e is up during tick k"},
                       "pins_up": {"type": "array", "items": {"type": "integer", "enum": [0, 1]},
                                   "description": "1 if robot i hears the leader during tick k"}},
        "required": ["k", "t", "edges_up", "pins_up"]}),
    EVENTS_DETAIL_TOPIC: ("chatterfree.Event", {
        "type": "object",
        "properties": {**_TIME, "type": {"type": "string"}, "level": {"type": "string"}, "text": {"type": "string"},
                       "detail": {"type": "object"}},
        "required": ["k", "type"]}),
}
PROTO_TYPES: dict[str, Any] = {"/scene": fm.SceneUpdate, "/trails": fm.SceneUpdate, "/tf": fm.FrameTransforms,
                               "/robots": fm.PointCloud, "/events": fm.Log}
ERROR_FLOOR = 1e-12  # [m] log10 of an error below this is reported as -12


def channel_schemas() -> list[tuple[str, str, str, str, bytes]]:
    """(topic, message encoding, schema name, schema encoding, schema data) of every viewer channel."""
    out = []
    for topic, cls in PROTO_TYPES.items():
        sch = cls.get_schema()
        out.append((topic, "protobuf", sch.name, "protobuf", bytes(sch.data)))
    for topic, (name, schema) in JSON_SCHEMAS.items():
        out.append((topic, "json", name, "jsonschema", json.dumps(schema).encode()))
    return out


def _color(c: Sequence[int], alpha: float | None = None) -> fm.Color:
    return fm.Color(r=c[0] / 255.0, g=c[1] / 255.0, b=c[2] / 255.0, a=c[3] / 255.0 if alpha is None else alpha)


def _ts(t_ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


def _yaw(th: float) -> fm.Quaternion:
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * th), w=math.cos(0.5 * th))


def _pose(x: float, y: float, th: float = 0.0, z: float = 0.0) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=_yaw(th))


def _nullable(a: np.ndarray) -> list[Any]:
    return [None if not math.isfinite(x) else x for x in a.tolist()]


def _log10(a: np.ndarray) -> list[Any]:
    return [None if not math.isfinite(x) else math.log10(max(x, ERROR_FLOOR)) for x in a.tolist()]


def _dash_points(p: tuple[float, float], q: tuple[float, float], dash: float) -> list[fm.Point3]:
    """The segment p-q as a LineList of dashes."""
    dx, dy = q[0] - p[0], q[1] - p[1]
    length = math.hypot(dx, dy)
    out: list[fm.Point3] = []
    if length <= 1e-9:
        return out
    ux, uy = dx / length, dy / length
    a = 0.0
    while a < length:
        b = min(a + dash, length)
        out += [fm.Point3(x=p[0] + a * ux, y=p[1] + a * uy, z=0.0), fm.Point3(x=p[0] + b * ux, y=p[1] + b * uy, z=0.0)]
        a += 2.0 * dash
    return out


_POINT = struct.Struct("<fffBBBB")
_F32_MAX = 3.4028234663852886e38


def _f32(v: float) -> float:
    """``v`` for a float32 field: beyond its range (a diverged run) it is +-inf, not an error."""
    return v if -_F32_MAX <= v <= _F32_MAX or v != v else math.copysign(math.inf, v)
_CLOUD_FIELDS = [fm.PackedElementField(name=n, offset=o, type=t) for n, o, t in (
    ("x", 0, fm.PackedElementFieldNumericType.Float32), ("y", 4, fm.PackedElementFieldNumericType.Float32),
    ("z", 8, fm.PackedElementFieldNumericType.Float32), ("red", 12, fm.PackedElementFieldNumericType.Uint8),
    ("green", 13, fm.PackedElementFieldNumericType.Uint8), ("blue", 14, fm.PackedElementFieldNumericType.Uint8),
    ("alpha", 15, fm.PackedElementFieldNumericType.Uint8))]


class FoxgloveFrames:
    """The Foxglove messages of a run with the geometry ``geom``, tick by tick."""

    def __init__(self, geom: SceneGeometry, *, trail_points: int = 100) -> None:
        self.geom = geom
        n = geom.robots
        s = geom.scale
        self.colors = [_color(c) for c in style.robot_colors(n)]
        self.raw_colors = style.robot_colors(n)
        self.frames = [f"robot_{i + 1}" for i in range(n)]
        self.arrow = {"shaft_length": 0.35 * s, "shaft_diameter": 0.05 * s, "head_length": 0.15 * s, "head_diameter": 0.12 * s}
        self.size = fm.Vector3(x=0.24 * s, y=0.24 * s, z=0.24 * s)
        self.trail_points = trail_points
        disc = [(0.0, 0.0)] + [(0.1 * s * math.cos(a), 0.1 * s * math.sin(a))
                               for a in np.linspace(0.0, 2 * math.pi, 8, endpoint=False).tolist()]
        self._glyph = disc + [(d * s, 0.0) for d in (0.22, 0.32, 0.42, 0.52)]
        self.trail: list[list[fm.Point3]] = [[] for _ in range(n)]
        self.obstacles = None
        if len(geom.obstacles):
            self.obstacles = fm.SceneEntity(frame_id=WORLD_FRAME, id="obstacles", cylinders=[
                fm.CylinderPrimitive(pose=_pose(float(x), float(y), z=0.1), size=fm.Vector3(x=2 * r, y=2 * r, z=0.2),
                                     bottom_scale=1.0, top_scale=1.0, color=_color(style.OBSTACLE))
                for x, y, r in geom.obstacles.tolist()])

    # ------------------------------------------------------------------ messages
    def scene(self, t_ns: int, poses: np.ndarray, leader: np.ndarray, edge_up: np.ndarray, pin_up: np.ndarray) -> fm.SceneUpdate:
        g, s = self.geom, self.geom.scale
        ts = _ts(t_ns)
        xy = [(float(x), float(y)) for x, y in poses[:, :2].tolist()]
        rposes = [_pose(x, y, th) for x, y, th in poses.tolist()]
        lx, ly, lth = (float(v) for v in leader[:3])
        lpose = _pose(lx, ly, lth)
        lead = _color(style.LEADER)
        text = [fm.TextPrimitive(pose=_pose(x + 0.2 * s, y + 0.2 * s, z=0.2), billboard=True, font_size=14.0, scale_invariant=True,
                                 color=c, text=str(i + 1)) for i, ((x, y), c) in enumerate(zip(xy, self.colors))]
        text.append(fm.TextPrimitive(pose=_pose(lx + 0.2 * s, ly - 0.2 * s, z=0.2), billboard=True, font_size=12.0, scale_invariant=True,
                                     color=lead, text="leader"))
        places = [(lx + ox, ly + oy) for ox, oy in g.offsets.tolist()]
        order = g.slot_order()
        outline = [fm.Point3(x=places[i][0], y=places[i][1], z=0.0) for i in order]
        up: list[fm.Point3] = []
        down: list[fm.Point3] = []
        dash = 0.12 * s
        for e, (a, b) in enumerate(g.edges):
            p, q = xy[a - 1], xy[b - 1]
            if e < len(edge_up) and edge_up[e]:
                up += [fm.Point3(x=p[0], y=p[1], z=0.0), fm.Point3(x=q[0], y=q[1], z=0.0)]
            else:
                down += _dash_points(p, q, dash)
        for i in g.pinned:
            q = xy[i - 1]
            if pin_up[i - 1]:
                up += [fm.Point3(x=lx, y=ly, z=0.0), fm.Point3(x=q[0], y=q[1], z=0.0)]
            else:
                down += _dash_points((lx, ly), q, dash)
        line = fm.LinePrimitiveLineType
        ents = [
            fm.SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="robots",
                           arrows=[fm.ArrowPrimitive(pose=p, color=c, **self.arrow) for p, c in zip(rposes, self.colors)],
                           spheres=[fm.SpherePrimitive(pose=p, size=self.size, color=c) for p, c in zip(rposes, self.colors)]),
            fm.SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="labels", texts=text),
            fm.SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="leader",
                           arrows=[fm.ArrowPrimitive(pose=lpose, color=lead, **self.arrow)],
                           spheres=[fm.SpherePrimitive(pose=lpose, size=self.size, color=lead)]),
            fm.SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="formation", lines=[
                fm.LinePrimitive(type=line.LineLoop if len(outline) >= 3 else line.LineStrip, thickness=0.02 * s, points=outline,
                                 color=_color(style.SLOT))],
                spheres=[fm.SpherePrimitive(pose=_pose(x, y, z=-0.05), size=fm.Vector3(x=0.3 * s, y=0.3 * s, z=0.01),
                                            color=_color(c, 0.35)) for (x, y), c in zip(places, self.raw_colors)]),
            fm.SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="links", lines=[
                fm.LinePrimitive(type=line.LineList, thickness=0.04 * s, points=up, color=_color(style.LINK_UP)),
                fm.LinePrimitive(type=line.LineList, thickness=0.04 * s, points=down, color=_color(style.LINK_DOWN))]),
        ]
        if self.obstacles is not None:
            ents.append(self.obstacles)
        return fm.SceneUpdate(entities=ents)

    def transforms(self, t_ns: int, poses: np.ndarray, leader: np.ndarray) -> fm.FrameTransforms:
        ts = _ts(t_ns)
        out = []
        for name, (x, y, th) in zip(self.frames + ["leader"], poses.tolist() + [leader[:3].tolist()]):
            out.append(fm.FrameTransform(timestamp=ts, parent_frame_id=WORLD_FRAME, child_frame_id=name,
                                         translation=fm.Vector3(x=x, y=y, z=0.0), rotation=_yaw(th)))
        cx, cy = (float(v) for v in np.asarray(leader[:2]) + self.geom.formation_center)
        out.append(fm.FrameTransform(timestamp=ts, parent_frame_id=WORLD_FRAME, child_frame_id=FORMATION_FRAME,
                                     translation=fm.Vector3(x=cx, y=cy, z=0.0), rotation=_yaw(0.0)))
        return fm.FrameTransforms(transforms=out)

    def cloud(self, t_ns: int, poses: np.ndarray, leader: np.ndarray) -> fm.PointCloud:
        """Robots and leader as coloured points: for each, a disc of points and a row of points
        along its heading, so that a viewer that draws only points (Rerun's MCAP loader) still
        shows where each one is and where it is going."""
        data = bytearray()
        rows = [(x, y, th, c) for (x, y, th), c in zip(poses[:, :3].tolist(), self.raw_colors)]
        rows.append((float(leader[0]), float(leader[1]), float(leader[2]), style.LEADER))
        for x, y, th, c in rows:
            ct, st = math.cos(th), math.sin(th)
            for dx, dy in self._glyph:
                data += _POINT.pack(_f32(x + ct * dx - st * dy), _f32(y + st * dx + ct * dy), 0.0, *c)
        return fm.PointCloud(timestamp=_ts(t_ns), frame_id=WORLD_FRAME, pose=_pose(0.0, 0.0), point_stride=_POINT.size,
                             fields=_CLOUD_FIELDS, data=bytes(data))

    def trails(self, t_ns: int, poses: np.ndarray) -> fm.SceneUpdate | None:
        for tr, (x, y) in zip(self.trail, poses[:, :2].tolist()):
            tr.append(fm.Point3(x=x, y=y, z=0.0))
            if len(tr) > self.trail_points:
                del tr[0]
        lines = [fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.025 * self.geom.scale, points=tr,
                                  color=_color(c, 0.6))
                 for tr, c in zip(self.trail, self.raw_colors) if len(tr) >= 2]
        if not lines:
            return None
        return fm.SceneUpdate(entities=[fm.SceneEntity(timestamp=_ts(t_ns), frame_id=WORLD_FRAME, id="trails", lines=lines)])

    # ------------------------------------------------------------------ per tick
    def metrics(self, k: int, t: float, err: np.ndarray, u: np.ndarray | None, edge_up: np.ndarray | None,
                pin_up: np.ndarray | None) -> Iterator[tuple[str, bytes]]:
        finite = err[np.isfinite(err)]
        emax = float(finite.max()) if finite.size else None
        yield "/metrics/formation_error", json.dumps({
            "k": k, "t": t, "per_robot": _nullable(err), "max": emax, "log10_per_robot": _log10(err),
            "log10_max": None if emax is None else math.log10(max(emax, ERROR_FLOOR))}).encode()
        if u is not None:
            yield "/metrics/controls", json.dumps({"k": k, "t": t, "v": _nullable(u[:, 0]), "omega": _nullable(u[:, 1])}).encode()
        if edge_up is not None and pin_up is not None:
            yield "/metrics/links", json.dumps({"k": k, "t": t, "edges_up": np.asarray(edge_up).astype(int).tolist(),
                                                "pins_up": np.asarray(pin_up).astype(int).tolist()}).encode()

    def picture(self, t_ns: int, poses: np.ndarray, leader: np.ndarray, edge_up: np.ndarray, pin_up: np.ndarray, *,
                trails: bool) -> Iterator[tuple[str, bytes]]:
        """The scene channels of one frame."""
        yield "/scene", self.scene(t_ns, poses, leader, edge_up, pin_up).encode()
        yield "/tf", self.transforms(t_ns, poses, leader).encode()
        yield "/robots", self.cloud(t_ns, poses, leader).encode()
        if trails:
            tr = self.trails(t_ns, poses)
            if tr is not None:
                yield "/trails", tr.encode()

    def event(self, ev: dict[str, Any], dt: float) -> Iterator[tuple[str, int, bytes]]:
        k = int(ev["k"])
        t_ns = int(round(k * dt * 1e9))
        text = event_text(ev)
        level = str(ev.get("level", "info"))
        yield "/events", t_ns, fm.Log(timestamp=_ts(t_ns), level=_LEVELS.get(level, fm.LogLevel.Unknown), message=text,
                                      name=str(ev["type"])).encode()
        detail = {a: b for a, b in ev.items() if a not in ("k", "type", "level")}
        yield EVENTS_DETAIL_TOPIC, t_ns, json.dumps({"k": k, "t": k * dt, "type": ev["type"], "level": level, "text": text,
                                                     "detail": detail}, default=str).encode()


def event_text(ev: dict[str, Any]) -> str:
    detail = {k: v for k, v in ev.items() if k not in ("k", "type", "level")}
    return f"{ev['type']}: " + ", ".join(f"{a}={b}" for a, b in detail.items())


def write_viewer_channels(writer: Any, trace: Any, offsets: Sequence[Sequence[float]], edges: Sequence[tuple[int, int]],
                          obstacles: np.ndarray, errors: np.ndarray, *, every: int = 1, trail_every: int = 10) -> None:
    """Write the viewer and metric channels of a whole run into an open RunLogWriter.

    ``errors`` is the (K+1, N) formation error; the scene channels are written every ``every``
    ticks, the trails every ``trail_every`` scenes, the metrics every tick. Log and publish
    time are both the sim time of the tick.
    """
    n, K = trace.robots, trace.ticks
    pin_up = np.asarray(trace.pin_up, dtype=bool).reshape(K, n)
    geom = SceneGeometry.of(n, trace.dt, K * trace.dt, offsets, edges, np.asarray(obstacles).reshape(-1, 3).tolist(),
                            pinned=[i + 1 for i in np.flatnonzero(pin_up.any(axis=0)).tolist()])
    ids = {topic: writer.channel(topic, enc, writer.schema(name, sch_enc, data))
           for topic, enc, name, sch_enc, data in channel_schemas()}
    frames = FoxgloveFrames(geom)
    for k in range(K + 1):
        t = k * trace.dt
        t_ns = int(round(t * 1e9))
        last = k == K
        u = None if last else trace.applied[k]
        eu = None if last else trace.edge_up[k]
        pu = None if last else trace.pin_up[k]
        for topic, payload in frames.metrics(k, t, errors[k], u, eu, pu):
            writer.add(ids[topic], payload, t_ns, t_ns)
        if k % every == 0 or last:
            ku = min(k, K - 1)
            links_e = trace.edge_up[ku] if K else np.zeros(len(geom.edges), bool)
            links_p = trace.pin_up[ku] if K else np.zeros(n, bool)
            for topic, payload in frames.picture(t_ns, trace.poses[k], trace.leader[k], links_e, links_p,
                                                 trails=(k // every) % trail_every == 0 or last):
                writer.add(ids[topic], payload, t_ns, t_ns)
    for ev in trace.events:
        for topic, t_ns, payload in frames.event(ev, trace.dt):
            writer.add(ids[topic], payload, t_ns, t_ns)
