"""The run log container: one MCAP file per run, written by the recorder, read back by everyone.

Writer: the official ``mcap`` writer with zstd chunks. The file starts with the header,
metadata ``chatterfree`` (version, robots, dt, offsets, edges, obstacles) and ``scenario``,
and the scenario TOML as an attachment, flushed at open, so a run killed at any later point
still names its scenario. Chunks are closed at most every ``flush_interval_s`` of wall time,
so a SIGKILL loses at most about that much.

Wire channels (``clock``, ``applied``, ``event``, ``done``, ``report/...``, ``inject``) hold each
message exactly as it crossed Zenoh: message encoding ``msgpack``, with the JSON Schema of its
kind from the wire table as the channel's schema (schema encoding ``jsonschema``). Viewer
channels (Foxglove protobuf, JSON metrics) are written by :mod:`..view.foxglove`.

Reader: :func:`read_run_log` returns the wire messages as raw bytes in file order; a file
without summary or footer (a crash) is streamed up to its last complete record. Decoding and
validation happen in one place, :mod:`.runlog`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from chatterfree.transport import keys, wire

WIRE_ENCODING = "msgpack"
META_CHATTERFREE = "chatterfree"
META_SCENARIO = "scenario"
SCENARIO_ATTACHMENT = "scenario.toml"
SCHEMA_ATTACHMENT = "wire-schema.json"


class LogWriteError(OSError):
    """The log could not be written (disk full, unwritable directory)."""


def normalize_obstacles(obstacles: Iterable[Any]) -> np.ndarray:
    """Obstacles as an (M, 3) array of circles [x, y, r]."""
    rows = [(float(o[0]), float(o[1]), float(o[2])) for o in (obstacles or ())]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)


class RunLogWriter:
    """Writes one run's MCAP log. The file is finished (summary and footer) by :meth:`close`,
    which every exit path calls; a failed write raises :class:`LogWriteError` once, after
    which the writer is closed as far as the disk allows."""

    def __init__(self, path: str | Path, *, scenario_toml: str, scenario_meta: dict[str, str], version: str,
                 robots: int, dt: float, offsets: Sequence[Sequence[float]], edges: Sequence[tuple[int, int]],
                 obstacles: Iterable[Any] = (), flush_interval_s: float = 1.0, chunk_size: int = 4 << 20,
                 extra_meta: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self.robots = int(robots)
        self.flush_interval_s = float(flush_interval_s)
        self._closed = True
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise LogWriteError(f"{self.path}: cannot create ({exc.strerror})") from None
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            # mcap's Writer has no public "close the current chunk" call; this private method is
            # what finish() uses. Looked up here so that a future mcap fails loudly at open.
            self._finalize_chunk: Callable[[], None] = self._writer._Writer__finalize_chunk  # type: ignore[attr-defined]
            self._writer.start(profile="", library=f"chatterfree/{version}")
            meta = {
                "version": str(version), "robots": str(self.robots), "dt": repr(float(dt)),
                "offsets": json.dumps(np.asarray(offsets, dtype=float).reshape(-1, 2).tolist()),
                "edges": json.dumps([list(e) for e in edges]),
                "obstacles": json.dumps(normalize_obstacles(obstacles).tolist()),
                "wire_version": str(wire.VERSION),
                **(extra_meta or {}),
            }
            self._writer.add_metadata(META_CHATTERFREE, meta)
            self._writer.add_metadata(META_SCENARIO, {str(k): str(v) for k, v in scenario_meta.items()})
            now = time.time_ns()
            self._writer.add_attachment(create_time=now, log_time=0, name=SCENARIO_ATTACHMENT,
                                        media_type="application/toml", data=scenario_toml.encode("utf-8"))
            self._writer.add_attachment(create_time=now, log_time=0, name=SCHEMA_ATTACHMENT,
                                        media_type="application/schema+json", data=json.dumps(wire.json_schema()).encode())
            self._file.flush()
        except OSError as exc:
            self._file.close()
            raise LogWriteError(f"{self.path}: {exc.strerror or exc}") from None
        self._closed = False
        self._channels: dict[str, int] = {}
        self._schemas: dict[tuple[str, str], int] = {}
        self._last_flush = time.monotonic()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Finish the file (last chunk, summary, footer). Idempotent; never raises."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        except (OSError, ValueError):
            pass  # disk full at the end: what was flushed before stays readable
        finally:
            try:
                self._file.close()
            except OSError:
                pass

    def flush(self) -> None:
        """Close the current chunk and hand everything to the OS (survives a SIGKILL)."""
        if self._closed:
            return
        self._guard(self._flush)

    def _flush(self) -> None:
        self._finalize_chunk()
        self._file.flush()
        self._last_flush = time.monotonic()

    def _guard(self, fn: Any, *args: Any) -> Any:
        try:
            return fn(*args)
        except OSError as exc:
            self.close()
            raise LogWriteError(f"{self.path}: {exc.strerror or exc}") from None

    def schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schemas.get((name, encoding))
        if sid is None:
            sid = self._schemas[(name, encoding)] = self._writer.register_schema(name=name, encoding=encoding, data=data)
        return sid

    def channel(self, topic: str, message_encoding: str, schema_id: int = 0) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding=message_encoding,
                                                                        schema_id=schema_id)
        return cid

    def _wire_channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        spec = keys.spec_of(topic)
        kind = spec.kind if spec is not None else ""
        sid = 0
        if kind in wire.SCHEMAS:
            sid = self.schema(f"chatterfree.{kind}.v{wire.VERSION}", "jsonschema",
                              json.dumps(wire.json_schema()["$defs"][kind]).encode())
        return self.channel(topic, WIRE_ENCODING, sid)

    def add(self, channel_id: int, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        if self._closed:
            raise LogWriteError(f"{self.path}: the log is closed")
        self._guard(self._writer.add_message, channel_id, log_time_ns, data, publish_time_ns)
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self._guard(self._flush)

    def write_wire(self, topic: str, payload: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """A wire message as received; ``topic`` is its key below the run prefix."""
        self.add(self._wire_channel(topic), bytes(payload), int(log_time_ns), int(publish_time_ns))


# ====================================================================== reading
@dataclass
class RunLog:
    """What :func:`read_run_log` found in a file.

    wire:       [(topic, log_time_ns, payload)] of every msgpack wire channel, in file order.
    topics:     topic -> (message encoding, schema name) for every channel seen.
    counts:     topic -> number of messages (every channel).
    recovered:  the file had no valid summary or footer and was streamed.
    error:      why streaming stopped early, else None.
    """

    path: Path
    size: int
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    wire: list[tuple[str, int, bytes]]
    topics: dict[str, tuple[str, str]]
    counts: dict[str, int]
    recovered: bool
    error: str | None = None
    json_messages: dict[str, list[tuple[int, Any]]] = field(default_factory=dict)

    @property
    def scenario_toml(self) -> str | None:
        data = self.attachments.get(SCENARIO_ATTACHMENT)
        try:
            return None if data is None else data.decode("utf-8")
        except UnicodeDecodeError:
            return None

    @property
    def scenario_meta(self) -> dict[str, str]:
        return dict(self.metadata.get(META_SCENARIO, {}))

    @property
    def messages_read(self) -> int:
        return sum(self.counts.values())


class _Collector:
    def __init__(self, keep_json: bool) -> None:
        self.schemas: dict[int, Any] = {}
        self.channels: dict[int, Any] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.wire: list[tuple[str, int, bytes]] = []
        self.json: dict[str, list[tuple[int, Any]]] = {}
        self.counts: dict[str, int] = {}
        self.keep_json = keep_json

    def message(self, channel: Any, log_time: int, data: bytes) -> None:
        topic = channel.topic
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if channel.message_encoding == WIRE_ENCODING:
            self.wire.append((topic, log_time, bytes(data)))
        elif self.keep_json and channel.message_encoding == "json":
            try:
                self.json.setdefault(topic, []).append((log_time, json.loads(data)))
            except ValueError:
                pass

    def topics(self) -> dict[str, tuple[str, str]]:
        out = {}
        for ch in self.channels.values():
            sch = self.schemas.get(ch.schema_id)
            out[ch.topic] = (ch.message_encoding, sch.name if sch is not None else "")
        return out


def _read_clean(path: Path, col: _Collector) -> None:
    from mcap.reader import make_reader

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


def _read_stream(path: Path, col: _Collector, limit: int) -> tuple[str | None, bool]:
    """Sequential read; returns (error, footer_seen)."""
    from mcap.exceptions import EndOfFile
    from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    error = None
    footer = False
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, record_size_limit=limit).records:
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
        except Exception as exc:  # a corrupt tail (bad magic, bad zstd frame, ...): keep what we have
            error = f"{type(exc).__name__}: {exc}"
    return error, footer


def read_run_log(path: str | Path, *, keep_json: bool = False) -> RunLog:
    """Read a run log; a file without summary and footer (a crash) is streamed up to its last
    complete record, with ``recovered=True``. No record may exceed the file's own size."""
    path = Path(path)
    size = path.stat().st_size
    error = None
    col = _Collector(keep_json)
    try:
        _read_clean(path, col)
        recovered = False
    except Exception:
        col = _Collector(keep_json)
        error, footer = _read_stream(path, col, max(1, size))
        recovered = not (footer and error is None)
    return RunLog(path=path, size=size, metadata=col.metadata, attachments=col.attachments, wire=col.wire,
                  topics=col.topics(), counts=col.counts, recovered=recovered, error=error, json_messages=col.json)
