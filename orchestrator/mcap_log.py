"""The run log: one MCAP file per run, written live by the recorder and read back afterwards.

Writer: the official ``mcap`` Python writer (``mcap.writer.Writer``), zstd chunks. Foxglove
viewer messages are encoded with ``foxglove.messages`` (foxglove-sdk's protobuf encoders,
which also supply the FileDescriptorSet schemas). The foxglove-sdk MCAP *writer* is not used
because its ``Channel.log`` has no publish_time (we keep publish_time = wall clock and
log_time = sim time).

File layout, in order:
  Header, Metadata ``chatterfree`` (version, robots, offsets, edges, obstacles, dt),
  Metadata ``scenario`` (the given str->str map), Attachment ``scenario.toml``,
  then chunks. All records before the first chunk are flushed to the OS at open, so a run
  killed at any later point still has its scenario. Chunks are closed at most every
  ``flush_interval_s`` seconds of wall time (checked on every write) and the file object is
  flushed, so a SIGKILL loses at most about that much.

Channels:
  wire topics (``state/3``, ``clock``, ...): message encoding ``msgpack``, schema id 0, raw
  bytes as received;
  ``/scene`` foxglove.SceneUpdate, ``/trails`` foxglove.SceneUpdate (every ``trail_every``
  viewer ticks), ``/tf`` foxglove.FrameTransforms, ``/events`` foxglove.Log (protobuf);
  ``/metrics/formation_error``, ``/metrics/controls``, ``/metrics/links``, ``/events/detail``
  (json + jsonschema).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import msgpack
import numpy as np
from mcap.writer import CompressionType, Writer

import foxglove.messages as fm

WORLD_FRAME = "world"
WIRE_ENCODING = "msgpack"
META_CHATTERFREE = "chatterfree"
META_SCENARIO = "scenario"
SCENARIO_ATTACHMENT = "scenario.toml"
EVENTS_DETAIL_TOPIC = "/events/detail"

_LEVELS = {
    "debug": fm.LogLevel.Debug,
    "info": fm.LogLevel.Info,
    "warn": fm.LogLevel.Warning,
    "warning": fm.LogLevel.Warning,
    "error": fm.LogLevel.Error,
    "fatal": fm.LogLevel.Fatal,
}

_ROBOT_COLOR = (0.15, 0.45, 0.95, 1.0)
_LEADER_COLOR = (0.95, 0.35, 0.1, 1.0)
_FORMATION_COLOR = (0.1, 0.7, 0.3, 1.0)
_DESIRED_COLOR = (0.1, 0.7, 0.3, 0.35)
_LINK_COLOR = (0.5, 0.5, 0.5, 0.8)
_PIN_COLOR = (0.95, 0.35, 0.1, 0.5)
_OBSTACLE_COLOR = (0.4, 0.4, 0.4, 0.8)
_TRAIL_COLOR = (0.15, 0.45, 0.95, 0.5)


def _schema_number_array(desc: str) -> dict:
    return {"type": "array", "items": {"type": ["number", "null"]}, "description": desc}


def _schema_bool_array(desc: str) -> dict:
    return {"type": "array", "items": {"type": "integer", "enum": [0, 1]}, "description": desc}


JSON_SCHEMAS: dict[str, tuple[str, dict]] = {
    "/metrics/formation_error": (
        "chatterfree.FormationError",
        {
            "type": "object",
            "properties": {
                "k": {"type": "integer"},
                "t": {"type": "number", "description": "sim time [s]"},
                "per_robot": _schema_number_array("||p_i - p_0 - d_i|| [m], robot ids 1..N"),
                "max": {"type": ["number", "null"], "description": "max over robots [m]"},
            },
            "required": ["t", "per_robot", "max"],
        },
    ),
    "/metrics/controls": (
        "chatterfree.Controls",
        {
            "type": "object",
            "properties": {
                "k": {"type": "integer"},
                "t": {"type": "number", "description": "sim time [s]"},
                "v": _schema_number_array("applied linear speed [m/s], robot ids 1..N"),
                "omega": _schema_number_array("applied turn rate [rad/s], robot ids 1..N"),
            },
            "required": ["v", "omega"],
        },
    ),
    "/metrics/links": (
        "chatterfree.Links",
        {
            "type": "object",
            "properties": {
                "k": {"type": "integer"},
                "t": {"type": "number", "description": "sim time [s]"},
                "edges_up": _schema_bool_array("1 if scenario edge e is up"),
                "pins_up": _schema_bool_array("1 if robot i hears the leader"),
            },
            "required": ["edges_up", "pins_up"],
        },
    ),
    EVENTS_DETAIL_TOPIC: (
        "chatterfree.Event",
        {
            "type": "object",
            "properties": {
                "k": {"type": "integer"},
                "t": {"type": "number"},
                "type": {"type": "string"},
                "level": {"type": "string"},
                "text": {"type": "string"},
                "detail": {"type": "object"},
            },
            "required": ["k", "type"],
        },
    ),
}

_PROTO_TYPES = {
    "/scene": fm.SceneUpdate,
    "/trails": fm.SceneUpdate,
    "/tf": fm.FrameTransforms,
    "/events": fm.Log,
}


def strip_run_prefix(key: str) -> str:
    """``chatterfree/<run>/state/3`` -> ``state/3``; anything else is returned unchanged."""
    if key.startswith("chatterfree/"):
        parts = key.split("/", 2)
        if len(parts) == 3:
            return parts[2]
    return key


def normalize_obstacles(obstacles: Iterable[Any]) -> np.ndarray:
    """Obstacles as an (M, 3) array of circles [x, y, r]; accepts (x, y, r) sequences or dicts
    with x/y (or center) and r (or radius)."""
    rows = []
    if obstacles is None:
        obstacles = ()
    for ob in obstacles:
        if isinstance(ob, dict):
            if "center" in ob:
                x, y = ob["center"][:2]
            else:
                x, y = ob["x"], ob["y"]
            r = ob.get("r", ob.get("radius"))
            rows.append((float(x), float(y), float(r)))
        else:
            x, y, r = ob[:3]
            rows.append((float(x), float(y), float(r)))
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)


def _json_list(a: np.ndarray) -> list:
    lst = a.tolist()
    if np.isnan(a).any():
        lst = [None if (isinstance(x, float) and math.isnan(x)) else x for x in lst]
    return lst


def _color(c: tuple[float, float, float, float]) -> fm.Color:
    return fm.Color(r=c[0], g=c[1], b=c[2], a=c[3])


def _ts(t_ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


def _yaw_pose(x: float, y: float, th: float, z: float = 0.0) -> fm.Pose:
    h = 0.5 * th
    return fm.Pose(
        position=fm.Vector3(x=x, y=y, z=z),
        orientation=fm.Quaternion(x=0.0, y=0.0, z=math.sin(h), w=math.cos(h)),
    )


class RunLogWriter:
    """Writes one run's MCAP log. Use as a context manager; the file is finished (summary and
    footer) on every exit path, including exceptions.

    Parameters beyond the brief: ``dt`` (stored in metadata so readers can rebuild times),
    ``flush_interval_s`` (wall-clock chunk close period), ``viewer_every`` (write viewer channels
    only every n-th tick passed to :meth:`write_tick`), ``trail_every``/``trail_points``
    (``/trails`` sampling), ``scale`` (robot marker size in m), ``chunk_size`` (upper bound;
    chunks normally close on time).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        scenario_toml: str,
        scenario_meta: dict[str, str],
        version: str,
        robots: int,
        offsets,
        edges: Sequence[tuple[int, int]],
        obstacles: Iterable[Any] = (),
        dt: float | None = None,
        flush_interval_s: float = 1.0,
        viewer_every: int = 1,
        trail_every: int = 10,
        trail_points: int = 100,
        scale: float = 0.15,
        chunk_size: int = 4 * 1024 * 1024,
    ) -> None:
        self.path = Path(path)
        self.robots = int(robots)
        self.offsets = np.asarray(offsets, dtype=np.float64).reshape(self.robots, 2)
        self.edges = [(int(i), int(j)) for i, j in edges]
        self.obstacles = normalize_obstacles(obstacles)
        self.flush_interval_s = float(flush_interval_s)
        self.viewer_every = max(1, int(viewer_every))
        self.trail_every = max(1, int(trail_every))
        self.trail_points = max(2, int(trail_points))
        self.scale = float(scale)
        self._closed = True
        self._file = open(self.path, "wb")
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            # mcap 1.6's Writer has no public "close the current chunk" call; this private method
            # is what finish() uses. Checked here so a future mcap fails loudly at open.
            self._finalize_chunk = getattr(self._writer, "_Writer__finalize_chunk")
            self._writer.start(profile="", library=f"chatterfree/{version}")
            wall = time.time_ns()
            meta = {
                "version": str(version),
                "robots": str(self.robots),
                "offsets": json.dumps(self.offsets.tolist()),
                "edges": json.dumps([list(e) for e in self.edges]),
                "obstacles": json.dumps(self.obstacles.tolist()),
            }
            if dt is not None:
                meta["dt"] = repr(float(dt))
            self._writer.add_metadata(META_CHATTERFREE, meta)
            self._writer.add_metadata(META_SCENARIO, {str(k): str(v) for k, v in scenario_meta.items()})
            self._writer.add_attachment(
                create_time=wall,
                log_time=0,
                name=SCENARIO_ATTACHMENT,
                media_type="application/toml",
                data=scenario_toml.encode("utf-8"),
            )
            self._file.flush()
        except BaseException:
            self._file.close()
            raise
        self._closed = False
        self._channels: dict[str, int] = {}
        self._last_flush = time.monotonic()
        self._tick_calls = 0
        self._viewer_calls = 0
        self._trail: list[list[fm.Point3]] = [[] for _ in range(self.robots)]
        self._obstacle_entity = self._make_obstacles()
        self._robot_color = _color(_ROBOT_COLOR)
        self._leader_color = _color(_LEADER_COLOR)
        self._sphere_size = fm.Vector3(x=self.scale, y=self.scale, z=self.scale)
        self._zero_q = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        self._robot_frames = [f"robot_{i + 1}" for i in range(self.robots)]
        self._edge_idx = np.asarray(self.edges, dtype=np.int64).reshape(-1, 2) - 1

    # ------------------------------------------------------------------ plumbing
    def __enter__(self) -> "RunLogWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    def __del__(self) -> None:  # best effort for writers that were never closed
        try:
            self.close()
        except Exception:
            pass

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Finish the file (last chunk, summary, footer). Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def flush(self) -> None:
        """Close the current chunk and hand everything to the OS (survives a SIGKILL)."""
        if self._closed:
            return
        self._finalize_chunk()
        self._file.flush()
        self._last_flush = time.monotonic()

    def _maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        if topic in _PROTO_TYPES:
            sch = _PROTO_TYPES[topic].get_schema()
            sid = self._writer.register_schema(name=sch.name, encoding="protobuf", data=bytes(sch.data))
            cid = self._writer.register_channel(topic=topic, message_encoding="protobuf", schema_id=sid)
        elif topic in JSON_SCHEMAS:
            name, schema = JSON_SCHEMAS[topic]
            sid = self._writer.register_schema(
                name=name, encoding="jsonschema", data=json.dumps(schema).encode()
            )
            cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        else:
            cid = self._writer.register_channel(topic=topic, message_encoding=WIRE_ENCODING, schema_id=0)
        self._channels[topic] = cid
        return cid

    def _add(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        if self._closed:
            raise ValueError("RunLogWriter is closed")
        self._writer.add_message(
            channel_id=self._channel(topic), log_time=log_time_ns, data=data, publish_time=publish_time_ns
        )

    # ------------------------------------------------------------------ public writes
    def write_wire(self, topic: str, payload: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """A wire message as received (raw msgpack); ``topic`` may carry the run prefix."""
        self._add(strip_run_prefix(topic), bytes(payload), int(log_time_ns), int(publish_time_ns))
        self._maybe_flush()

    def write_tick(self, k, t, poses, leader, applied, edge_up, pin_up, formation_error) -> None:
        """Viewer and metric channels for tick k at sim time t [s]."""
        log_ns = int(round(float(t) * 1e9))
        pub_ns = time.time_ns()
        k = int(k)
        t = float(t)
        applied = np.asarray(applied, dtype=np.float64)
        err = np.asarray(formation_error, dtype=np.float64)
        edge_up = np.asarray(edge_up, dtype=bool)
        pin_up = np.asarray(pin_up, dtype=bool)
        finite = err[np.isfinite(err)]
        emax = float(finite.max()) if finite.size else None
        dumps = json.dumps
        self._add(
            "/metrics/formation_error",
            dumps({"k": k, "t": t, "per_robot": _json_list(err), "max": emax}).encode(),
            log_ns,
            pub_ns,
        )
        self._add(
            "/metrics/controls",
            dumps({"k": k, "t": t, "v": _json_list(applied[:, 0]), "omega": _json_list(applied[:, 1])}).encode(),
            log_ns,
            pub_ns,
        )
        self._add(
            "/metrics/links",
            dumps(
                {"k": k, "t": t, "edges_up": edge_up.astype(np.int8).tolist(), "pins_up": pin_up.astype(np.int8).tolist()}
            ).encode(),
            log_ns,
            pub_ns,
        )
        calls = self._tick_calls
        self._tick_calls += 1
        if calls % self.viewer_every == 0:
            self._write_viewer(log_ns, pub_ns, np.asarray(poses, dtype=np.float64), np.asarray(leader, dtype=np.float64), edge_up, pin_up)
        self._maybe_flush()

    def write_event(self, k, t, type: str, level: str, text: str, detail: dict | None = None) -> None:
        """An event: ``foxglove.Log`` on ``/events`` and the exact record on ``/events/detail``."""
        log_ns = int(round(float(t) * 1e9))
        pub_ns = time.time_ns()
        detail = dict(detail or {})
        msg = fm.Log(
            timestamp=_ts(log_ns),
            level=_LEVELS.get(str(level).lower(), fm.LogLevel.Unknown),
            message=f"{text} {json.dumps(detail, default=str)}" if detail else str(text),
            name=str(type),
        )
        self._add("/events", msg.encode(), log_ns, pub_ns)
        rec = {"k": int(k), "t": float(t), "type": str(type), "level": str(level), "text": str(text), "detail": detail}
        self._add(EVENTS_DETAIL_TOPIC, json.dumps(rec, default=str).encode(), log_ns, pub_ns)
        self._maybe_flush()

    # ------------------------------------------------------------------ viewer messages
    def _make_obstacles(self) -> fm.SceneEntity | None:
        if not len(self.obstacles):
            return None
        cyl = [
            fm.CylinderPrimitive(
                pose=_yaw_pose(float(x), float(y), 0.0, z=0.1),
                size=fm.Vector3(x=2 * float(r), y=2 * float(r), z=0.2),
                bottom_scale=1.0,
                top_scale=1.0,
                color=_color(_OBSTACLE_COLOR),
            )
            for x, y, r in self.obstacles
        ]
        return fm.SceneEntity(frame_id=WORLD_FRAME, id="obstacles", cylinders=cyl)

    def _write_viewer(self, log_ns, pub_ns, poses, leader, edge_up, pin_up) -> None:
        ts = _ts(log_ns)
        s = self.scale
        xs = poses[:, 0].tolist()
        ys = poses[:, 1].tolist()
        ths = poses[:, 2].tolist()
        Vector3, Quaternion, Pose, Point3 = fm.Vector3, fm.Quaternion, fm.Pose, fm.Point3
        sin, cos = math.sin, math.cos
        robot_poses = [
            Pose(position=Vector3(x=x, y=y, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=sin(0.5 * th), w=cos(0.5 * th)))
            for x, y, th in zip(xs, ys, ths)
        ]
        color = self._robot_color
        size = self._sphere_size
        arrows = [
            fm.ArrowPrimitive(pose=p, shaft_length=1.5 * s, shaft_diameter=0.25 * s, head_length=0.8 * s, head_diameter=0.6 * s, color=color)
            for p in robot_poses
        ]
        spheres = [fm.SpherePrimitive(pose=p, size=size, color=color) for p in robot_poses]
        pts = [Point3(x=x, y=y, z=0.0) for x, y in zip(xs, ys)]
        lx, ly, lth = float(leader[0]), float(leader[1]), float(leader[2])
        lpose = _yaw_pose(lx, ly, lth)
        desired = [Point3(x=lx + float(ox), y=ly + float(oy), z=0.0) for ox, oy in self.offsets.tolist()]
        link_pts: list = []
        for e in np.flatnonzero(edge_up).tolist():
            a, b = self._edge_idx[e]
            link_pts.append(pts[a])
            link_pts.append(pts[b])
        lp = Point3(x=lx, y=ly, z=0.0)
        pin_pts: list = []
        for i in np.flatnonzero(pin_up).tolist():
            pin_pts.append(lp)
            pin_pts.append(pts[i])
        ents = [
            fm.SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="robots", arrows=arrows, spheres=spheres),
            fm.SceneEntity(
                timestamp=ts,
                frame_id=WORLD_FRAME,
                id="leader",
                arrows=[fm.ArrowPrimitive(pose=lpose, shaft_length=1.5 * s, shaft_diameter=0.25 * s, head_length=0.8 * s, head_diameter=0.6 * s, color=self._leader_color)],
                spheres=[fm.SpherePrimitive(pose=lpose, size=size, color=self._leader_color)],
            ),
            fm.SceneEntity(
                timestamp=ts,
                frame_id=WORLD_FRAME,
                id="formation",
                lines=[
                    fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineLoop, thickness=0.2 * s, points=pts, color=_color(_FORMATION_COLOR)),
                    fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineLoop, thickness=0.1 * s, points=desired, color=_color(_DESIRED_COLOR)),
                ],
            ),
            fm.SceneEntity(
                timestamp=ts,
                frame_id=WORLD_FRAME,
                id="links",
                lines=[
                    fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.08 * s, points=link_pts, color=_color(_LINK_COLOR)),
                    fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.08 * s, points=pin_pts, color=_color(_PIN_COLOR)),
                ],
            ),
        ]
        if self._obstacle_entity is not None:
            ents.append(self._obstacle_entity)
        self._add("/scene", fm.SceneUpdate(entities=ents).encode(), log_ns, pub_ns)

        tfs = [
            fm.FrameTransform(
                timestamp=ts,
                parent_frame_id=WORLD_FRAME,
                child_frame_id=name,
                translation=Vector3(x=x, y=y, z=0.0),
                rotation=Quaternion(x=0.0, y=0.0, z=sin(0.5 * th), w=cos(0.5 * th)),
            )
            for name, x, y, th in zip(self._robot_frames, xs, ys, ths)
        ]
        tfs.append(fm.FrameTransform(timestamp=ts, parent_frame_id=WORLD_FRAME, child_frame_id="leader", translation=Vector3(x=lx, y=ly, z=0.0), rotation=Quaternion(x=0.0, y=0.0, z=sin(0.5 * lth), w=cos(0.5 * lth))))
        self._add("/tf", fm.FrameTransforms(transforms=tfs).encode(), log_ns, pub_ns)

        vc = self._viewer_calls
        self._viewer_calls += 1
        if vc % self.trail_every == 0:
            for i, p in enumerate(pts):
                tr = self._trail[i]
                tr.append(p)
                if len(tr) > self.trail_points:
                    del tr[0]
            trail_color = _color(_TRAIL_COLOR)
            lines = [
                fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.05 * s, points=tr, color=trail_color)
                for tr in self._trail
                if len(tr) >= 2
            ]
            if lines:
                ent = fm.SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="trails", lines=lines)
                self._add("/trails", fm.SceneUpdate(entities=[ent]).encode(), log_ns, pub_ns)


# ====================================================================== reading
@dataclass
class RunLog:
    """What :func:`read_run_log` found in a file.

    wire:       topic (run prefix stripped) -> [(log_time_ns, decoded msgpack dict)], file order.
    events:     records of ``/events/detail`` ({"k","t","type","level","text","detail"}).
    topics:     topic -> (message_encoding, schema name or "") for every channel seen.
    counts:     topic -> number of messages read (all channels, including viewer ones).
    recovered:  True if the file had no valid summary/footer and was read by streaming.
    messages_read: total messages read (all channels).
    error:      why streaming stopped early (e.g. "EndOfFile"), else None.
    """

    path: Path
    scenario_toml: str | None
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    wire: dict[str, list[tuple[int, dict]]]
    events: list[dict]
    topics: dict[str, tuple[str, str]]
    counts: dict[str, int]
    recovered: bool
    messages_read: int
    error: str | None = None
    json_messages: dict[str, list[tuple[int, dict]]] = field(default_factory=dict)

    @property
    def scenario_meta(self) -> dict[str, str]:
        return dict(self.metadata.get(META_SCENARIO, {}))

    @property
    def version(self) -> str | None:
        return self.metadata.get(META_CHATTERFREE, {}).get("version")

    def _meta_json(self, key: str, default):
        raw = self.metadata.get(META_CHATTERFREE, {}).get(key)
        return json.loads(raw) if raw is not None else default

    @property
    def robots(self) -> int | None:
        raw = self.metadata.get(META_CHATTERFREE, {}).get("robots")
        return int(raw) if raw is not None else None

    @property
    def offsets(self) -> np.ndarray | None:
        v = self._meta_json("offsets", None)
        return None if v is None else np.asarray(v, dtype=np.float64).reshape(-1, 2)

    @property
    def edges(self) -> list[tuple[int, int]]:
        return [tuple(e) for e in self._meta_json("edges", [])]

    @property
    def obstacles(self) -> np.ndarray:
        return np.asarray(self._meta_json("obstacles", []), dtype=np.float64).reshape(-1, 3)

    @property
    def dt(self) -> float | None:
        raw = self.metadata.get(META_CHATTERFREE, {}).get("dt")
        return float(raw) if raw is not None else None


class _Collector:
    def __init__(self) -> None:
        self.schemas: dict[int, Any] = {}
        self.channels: dict[int, Any] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.wire: dict[str, list[tuple[int, dict]]] = {}
        self.json: dict[str, list[tuple[int, dict]]] = {}
        self.counts: dict[str, int] = {}
        self.n = 0

    def message(self, channel, log_time: int, data: bytes) -> None:
        topic = channel.topic
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self.n += 1
        if channel.message_encoding == WIRE_ENCODING:
            self.wire.setdefault(topic, []).append((log_time, msgpack.unpackb(data, raw=False, strict_map_key=False)))
        elif channel.message_encoding == "json":
            self.json.setdefault(topic, []).append((log_time, json.loads(data)))

    def topics(self) -> dict[str, tuple[str, str]]:
        out = {}
        for ch in self.channels.values():
            sch = self.schemas.get(ch.schema_id)
            out[ch.topic] = (ch.message_encoding, sch.name if sch is not None else "")
        return out


def _read_clean(path: Path) -> _Collector:
    from mcap.reader import make_reader

    col = _Collector()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            raise ValueError("no summary")
        col.schemas = dict(summary.schemas)
        col.channels = dict(summary.channels)
        for m in reader.iter_metadata():
            col.metadata[m.name] = dict(m.metadata)
        for a in reader.iter_attachments():
            col.attachments[a.name] = bytes(a.data)
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            col.message(channel, message.log_time, message.data)
    return col


def _read_stream(path: Path) -> tuple[_Collector, str | None, bool]:
    """Sequential read; returns (collector, error, footer_seen)."""
    from mcap.exceptions import EndOfFile
    from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    col = _Collector()
    error = None
    footer = False
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, record_size_limit=1 << 30).records:
                if isinstance(rec, Message):
                    ch = col.channels.get(rec.channel_id)
                    if ch is not None:
                        col.message(ch, rec.log_time, rec.data)
                elif isinstance(rec, Channel):
                    col.channels[rec.id] = rec
                elif isinstance(rec, Schema):
                    col.schemas[rec.id] = rec
                elif isinstance(rec, Metadata):
                    col.metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Attachment):
                    col.attachments[rec.name] = bytes(rec.data)
                elif isinstance(rec, Footer):
                    footer = True
        except EndOfFile:
            error = "EndOfFile"
        except Exception as exc:  # corrupt tail (bad magic, bad zstd frame, ...): keep what we have
            error = f"{type(exc).__name__}: {exc}"
    return col, error, footer


def read_run_log(path: str | Path) -> RunLog:
    """Read a run log; a file without summary/footer (crash) is streamed up to its last
    complete record, with ``recovered=True``."""
    path = Path(path)
    error = None
    try:
        col = _read_clean(path)
        recovered = False
    except Exception:
        col, error, footer = _read_stream(path)
        recovered = not (footer and error is None)
    toml_bytes = col.attachments.get(SCENARIO_ATTACHMENT)
    events = [rec for _t, rec in col.json.get(EVENTS_DETAIL_TOPIC, [])]
    return RunLog(
        path=path,
        scenario_toml=toml_bytes.decode("utf-8") if toml_bytes is not None else None,
        metadata=col.metadata,
        attachments=col.attachments,
        wire=col.wire,
        events=events,
        topics=col.topics(),
        counts=col.counts,
        recovered=recovered,
        messages_read=col.n,
        error=error,
        json_messages=col.json,
    )


# ====================================================================== wire -> Trace
def _topic_id(topic: str) -> int | None:
    try:
        return int(topic.rsplit("/", 1)[1])
    except (IndexError, ValueError):
        return None


def trace_from_run_log(run_log: RunLog, robots: int | None = None, edges_count: int | None = None):
    """Rebuild a :class:`Trace` from the wire messages of a run log.

    Assumed wire fields (the lead may adjust): ``state/<i>`` {k, id, pose:[x,y,th]} for
    k = 0..K; ``control/<i>`` {k, id, u:[v,w]} for k = 0..K-1; ``leader`` {k, pose, vel:[v0,w0]};
    ``clock`` {k, edge_up?:[E bools], pin_up?:[N bools]} (missing -> up); events of the ``event``
    wire topic (or ``/events/detail``) whose ``detail`` holds ``id`` and ``applied`` [v,w]
    override the applied control of that robot at tick k. A missing control is NaN in
    ``commanded`` and 0 in ``applied``. K is the last tick with all N states; a truncated log
    therefore yields the complete prefix. dt comes from metadata, else from state log times.
    """
    from chatterfree.consensus.trace import Trace

    n = int(robots if robots is not None else (run_log.robots or 0))
    e_count = int(edges_count if edges_count is not None else len(run_log.edges))
    if n <= 0:
        raise ValueError("number of robots unknown")
    wire = run_log.wire

    states: dict[int, dict[int, list]] = {}
    dt_guess = None
    for topic, msgs in wire.items():
        if not topic.startswith("state/"):
            continue
        rid = _topic_id(topic)
        if rid is None or not 1 <= rid <= n:
            continue
        for log_ns, m in msgs:
            k = int(m["k"])
            states.setdefault(k, {})[rid - 1] = m["pose"]
            if dt_guess is None and k > 0:
                dt_guess = log_ns / 1e9 / k
    complete = sorted(k for k, d in states.items() if len(d) == n)
    if not complete:
        raise ValueError("no tick with the state of every robot")
    # longest prefix 0..K of complete ticks
    K = -1
    for k in complete:
        if k != K + 1:
            break
        K = k
    if K < 0:
        raise ValueError("tick 0 is incomplete")
    dt = run_log.dt or dt_guess
    if dt is None:
        clock = wire.get("clock", [])
        for _ns, m in clock:
            if int(m.get("k", 0)) > 0 and "t" in m:
                dt = float(m["t"]) / int(m["k"])
                break
    if dt is None:
        raise ValueError("cannot determine dt")

    poses = np.full((K + 1, n, 3), np.nan)
    for k in range(K + 1):
        for i, p in states[k].items():
            poses[k, i] = p[:3]
    commanded = np.full((K, n, 2), np.nan)
    for topic, msgs in wire.items():
        if not topic.startswith("control/"):
            continue
        rid = _topic_id(topic)
        if rid is None or not 1 <= rid <= n:
            continue
        for _ns, m in msgs:
            k = int(m["k"])
            if 0 <= k < K:
                commanded[k, rid - 1] = m["u"][:2]
    leader = np.full((K + 1, 5), np.nan)
    for _ns, m in wire.get("leader", []):
        k = int(m["k"])
        if 0 <= k <= K:
            pose = list(m.get("pose", [np.nan] * 3))[:3]
            vel = list(m.get("vel", m.get("u0", [np.nan, np.nan])))[:2]
            leader[k] = pose + vel
    edge_up = np.ones((K, e_count), dtype=bool)
    pin_up = np.ones((K, n), dtype=bool)
    for _ns, m in wire.get("clock", []):
        k = int(m.get("k", -1))
        if 0 <= k < K:
            if m.get("edge_up") is not None and e_count:
                edge_up[k] = np.asarray(m["edge_up"], dtype=bool)[:e_count]
            if m.get("pin_up") is not None:
                pin_up[k] = np.asarray(m["pin_up"], dtype=bool)[:n]
    applied = np.where(np.isnan(commanded), 0.0, commanded)
    events: list[dict] = []
    raw_events = [m for _ns, m in wire.get("event", [])] or list(run_log.events)
    for m in raw_events:
        ev = {"k": int(m.get("k", -1)), "type": str(m.get("type", ""))}
        for key in ("level", "detail", "text"):
            if key in m:
                ev[key] = m[key]
        events.append(ev)
        det = m.get("detail") or {}
        if isinstance(det, dict) and "applied" in det and "id" in det:
            k, rid = ev["k"], int(det["id"])
            if 0 <= k < K and 1 <= rid <= n:
                applied[k, rid - 1] = det["applied"][:2]
    return Trace(
        dt=float(dt),
        poses=poses,
        commanded=commanded,
        applied=applied,
        leader=leader,
        edge_up=edge_up,
        pin_up=pin_up,
        events=events,
    )


def formation_error(poses: np.ndarray, leader: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """e_i(k) = ||pos_i - leader_xy - p_i||; poses (..., N, 3), leader (..., 5) -> (..., N)."""
    offsets = np.asarray(offsets, dtype=np.float64)
    d = poses[..., :2] - leader[..., None, :2] - offsets
    return np.linalg.norm(d, axis=-1)
