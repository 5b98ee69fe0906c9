"""The run log: written by the real recorder role, read back with the official mcap readers and
with the one run-log reader (record/runlog.py). No processes except where a writer is killed."""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from chatterfree.consensus.engine import run_inproc
from chatterfree.consensus.scenario import load_scenario, parse_scenario
from chatterfree.consensus.trace import trajectory_sha256
from chatterfree.drawing.outputs import recorder_outputs
from chatterfree.recorder.mcapfile import RunLogWriter, read_run_log
from chatterfree.recorder.recorder import Recorder, RecorderConfig, scenario_meta
from chatterfree.recorder.runlog import load_run, summarize
from chatterfree.runtime.exits import UsageError
from chatterfree.transport import keys, wire
from chatterfree.transport.link import PUT, Item
from support.swarm import run_cli

RUN = "logtest"


def short(name: str = "paper-switching", duration: float = 12.0):
    text = re.sub(r"(?m)^duration = .*$", f"duration = {duration!r}", load_scenario(name).source)
    return parse_scenario(text, f"<{name} {duration} s>")


class Null:
    def send(self, key: str, msg: wire.Message) -> None:
        pass


def item(key: str, msg: wire.Message, source: str) -> Item:
    tag = {"clock": "clock", "applied": "applied", "event": "event", "done": "done", "report": "report"}[msg.KIND]
    return Item(tag, f"{keys.prefix(RUN)}/{key}", wire.encode(msg), source, 0)


def record(sc, out: Path, *, chunk_size: int = 4 << 20, until: int | None = None) -> Recorder:
    """The recorder role fed the world's messages of an in-process run of ``sc`` (all of it, or up to tick ``until``)."""
    trace = run_inproc(sc)
    log = RunLogWriter(out / "run.mcap", scenario_toml=sc.source, scenario_meta=scenario_meta(sc), version="9.9", robots=sc.n,
                       dt=sc.dt, offsets=sc.offsets, edges=sc.edge_list, obstacles=[], chunk_size=chunk_size)
    rec = Recorder(RecorderConfig(run=RUN, out=out, figures=False), sc, Null(), log=log, outputs=recorder_outputs())
    zid = {"world": "a0", "leader": "b0", "record": "c0", **{f"follower/{i}": f"d{i}" for i in range(1, sc.n + 1)}}
    for who, z in zid.items():
        role, _, rid = who.partition("/")
        rec.handle(Item("alive", keys.alive(RUN, role, int(rid or 0), z), PUT, None, 0))
    ticks = sc.ticks if until is None else until
    topo = {e["k"]: e for e in trace.events if e["type"] == "topology"}
    for k in range(ticks):
        if k in topo:
            detail = {a: b for a, b in topo[k].items() if a not in ("k", "type")}
            rec.handle(item("event", wire.event(k, "topology", "info", detail), "a0"))
        rec.handle(item("clock", wire.clock(k, k * sc.dt, trace.edge_up[k], trace.pin_up[k], [True] * sc.n, trace.poses[k],
                                            trace.leader[k], (0.0, 0.0)), "a0"))
        rec.handle(item("applied", wire.applied(k, trace.applied[k], trace.commanded[k]), "a0"))
    if until is None:
        rec.handle(item("report/world/0", wire.report("world", 0, {}, {"wall_s": 1.0}), "a0"))
        rec.handle(item("done", wire.done(ticks, trajectory_sha256(trace.poses), "completed", trace.poses[-1], trace.leader[-1]), "a0"))
        for i in range(1, sc.n + 1):
            rec.handle(item(f"report/follower/{i}", wire.report("follower", i), f"d{i}"))
        rec.handle(item("report/leader/0", wire.report("leader", 0), "b0"))
    return rec


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    sc = short()
    out = tmp_path_factory.mktemp("log")
    rec = record(sc, out)
    assert rec.finished, "the recorder closes the run once done and every report are in"
    return sc, out / "run.mcap", rec.summary


def test_official_reader_counts_channels_and_schemas(logged):
    sc, path, _s = logged
    counts: Counter[str] = Counter()
    encodings = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count > 0
        for schema, channel, msg in reader.iter_messages():
            counts[channel.topic] += 1
            encodings[channel.topic] = (channel.message_encoding, schema.encoding if schema else "", schema.name if schema else "")
            if channel.topic == "clock":
                k = wire.decode(msg.data, wire.Clock).k
                assert msg.log_time == int(round(k * sc.dt * 1e9)) and msg.publish_time > 10**18
    assert counts["clock"] == counts["applied"] == sc.ticks and counts["done"] == 1
    assert counts["event"] == len([e for e in run_inproc(sc).events if e["type"] == "topology"]) > 1
    assert encodings["clock"] == ("msgpack", "jsonschema", f"chatterfree.clock.v{wire.VERSION}")
    assert encodings["report/world/0"][0] == "msgpack"
    for t in ("/scene", "/tf", "/events"):
        assert encodings[t][:2] == ("protobuf", "protobuf")
    for t in ("/metrics/formation_error", "/metrics/controls", "/metrics/links"):
        assert encodings[t][:2] == ("json", "jsonschema")
    assert counts["/metrics/controls"] == sc.ticks and counts["/metrics/formation_error"] == sc.ticks + 1


def test_wire_channel_schemas_describe_their_messages(logged):
    jsonschema = pytest.importorskip("jsonschema")
    import msgpack

    _sc, path, _s = logged
    with open(path, "rb") as f:
        for schema, _channel, msg in make_reader(f).iter_messages(topics=["clock", "applied", "done"]):
            jsonschema.validate(msgpack.unpackb(msg.data), json.loads(schema.data))


def test_protobuf_and_json_viewer_channels_decode(logged):
    sc, path, _s = logged
    seen: Counter[str] = Counter()
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, _msg, dec in reader.iter_decoded_messages(topics=["/scene", "/tf", "/events"]):
            seen[channel.topic] += 1
            if channel.topic == "/tf" and seen["/tf"] == 1:
                assert [t.child_frame_id for t in dec.transforms][: sc.n] == [f"robot_{i + 1}" for i in range(sc.n)]
            if channel.topic == "/events" and seen["/events"] == 1:
                assert dec.name == "topology"
    assert seen["/scene"] > 0 and seen["/tf"] == seen["/scene"] and seen["/events"] >= 1
    with open(path, "rb") as f:
        first = next(json.loads(m.data) for _s2, _c, m in make_reader(f).iter_messages(topics=["/metrics/formation_error"]))
    assert len(first["per_robot"]) == sc.n and first["max"] == pytest.approx(max(first["per_robot"]))


def test_metadata_and_attachments(logged):
    sc, path, _s = logged
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        atts = {a.name: a for a in reader.iter_attachments()}
    assert meta["scenario"]["name"] == "paper-switching" and meta["chatterfree"]["version"] == "9.9"
    assert meta["chatterfree"]["wire_version"] == str(wire.VERSION)
    assert atts["scenario.toml"].data.decode() == sc.source and atts["scenario.toml"].media_type == "application/toml"
    assert json.loads(atts["wire-schema.json"].data) == wire.json_schema()


def test_the_one_reader_gives_back_the_run(logged):
    sc, path, live = logged
    run = load_run(path)
    ref = run_inproc(sc)
    assert not run.log.recovered and run.trace.ticks == sc.ticks
    for name in ("poses", "commanded", "applied", "leader", "edge_up", "pin_up"):
        np.testing.assert_array_equal(getattr(run.trace, name), getattr(ref, name), err_msg=name)
    again = summarize(path)
    assert again == {k: v for k, v in live.items() if k in again} and again["completed"] and again["log_matches_world"]


def test_link_down_edge_ticks_and_events_from_the_log_equal_the_live_summary(logged):
    """The partition regression: one reader, so what the log says about links is the live summary."""
    sc, path, live = logged
    again = summarize(path)
    assert again["dropped_links"] == live["dropped_links"] and again["topology_changes"] == live["topology_changes"]
    assert len(live["topology_changes"]) == len([e for e in run_inproc(sc).events if e["type"] == "topology"])


def test_truncated_copy_recovers_its_prefix(tmp_path):
    sc = short(duration=3.0)
    rec = record(sc, tmp_path, chunk_size=16 * 1024)
    assert rec.finished
    full = tmp_path / "run.mcap"
    total = read_run_log(full).messages_read
    cut = tmp_path / "cut.mcap"
    # the viewer channels come last: cut into the wire messages, well before them
    wire_end = max(i for i, (topic, _t, _p) in enumerate(read_run_log(full).wire) if topic == "applied")
    cut.write_bytes(full.read_bytes()[: int(full.stat().st_size * 0.6 * wire_end / total)])
    with pytest.raises(Exception):  # noqa: B017 - the official seeking reader refuses a file without a summary
        with open(cut, "rb") as f:
            list(make_reader(f).iter_messages())
    run = load_run(cut)
    assert run.log.recovered and run.log.error and 0 < run.log.messages_read < total
    assert 0 < run.trace.ticks < sc.ticks
    np.testing.assert_array_equal(run.trace.poses, run_inproc(sc).poses[: run.trace.ticks + 1])
    s = summarize(cut)
    assert s["completed"] is False and s["end_reason"] == "no_done_message" and s["stopped_at_tick"] == run.trace.ticks


def test_header_only_file_still_has_its_scenario(tmp_path):
    """A writer killed before any chunk: the scenario records are already on disk."""
    sc = short()
    p = tmp_path / "open.mcap"
    w = RunLogWriter(p, scenario_toml=sc.source, scenario_meta={"a": "b"}, version="9", robots=sc.n, dt=sc.dt,
                     offsets=sc.offsets, edges=sc.edge_list)
    try:
        copy = tmp_path / "copy.mcap"
        shutil.copy(p, copy)
    finally:
        w.close()
    run = load_run(copy)
    assert run.log.recovered and run.log.scenario_toml == sc.source and run.trace.ticks == 0
    with pytest.raises(UsageError, match=r"no tick could be read \(the file is cut short before any message of the world: EndOfFile\)"):
        summarize(copy)  # a run that never started: refused in one line, not a summary of zeros


CHILD = textwrap.dedent(
    """
    import sys, time
    from chatterfree.recorder.mcapfile import RunLogWriter
    from chatterfree.transport import wire
    path = sys.argv[1]
    w = RunLogWriter(path, scenario_toml="x = 1\\n", scenario_meta={}, version="t", robots=1, dt=0.01,
                     offsets=[[0.0, 0.0]], edges=[], flush_interval_s=1.0)
    t0 = time.monotonic()
    k = 0
    print("ready", flush=True)
    while True:
        w.write_wire("event", wire.encode(wire.event(k, "tick", "info", {"wall": time.monotonic() - t0})), k * 10_000_000, time.time_ns())
        k += 1
        time.sleep(0.002)
    """
)


def test_sigkill_loses_at_most_about_one_second(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        t_start = time.monotonic()
        time.sleep(3.0)
        wall_at_kill = time.monotonic() - t_start
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    log = read_run_log(path)
    assert log.recovered
    events = [wire.decode(p, wire.Event) for topic, _t, p in log.wire if topic == "event"]
    # everything up to at least ~1 s before the kill survived (1 s flush + scheduling slack)
    assert events[-1].detail["wall"] >= wall_at_kill - 1.5, (events[-1].detail, wall_at_kill, len(events))
    assert [e.k for e in events] == list(range(len(events)))


def test_closed_on_exception(tmp_path):
    p = tmp_path / "exc.mcap"
    with pytest.raises(RuntimeError):
        with RunLogWriter(p, scenario_toml="x = 1\n", scenario_meta={}, version="1", robots=1, dt=0.1, offsets=[[0, 0]], edges=[]) as w:
            w.write_wire("event", wire.encode(wire.event(0, "x", "info")), 0, 1)
            raise RuntimeError("boom")
    assert w.closed
    log = read_run_log(p)
    assert not log.recovered and log.messages_read == 1


# ----------------------------------------------------------------------------- hostile logs
def _log_with(path: Path, toml: str, messages: list[tuple[str, bytes]]) -> Path:
    with RunLogWriter(path, scenario_toml=toml, scenario_meta={}, version="x", robots=1, dt=0.01, offsets=[[0, 0]], edges=[]) as w:
        for topic, payload in messages:
            w.write_wire(topic, payload, 0, 0)
    return path


@pytest.mark.parametrize("payload", [b"\xc1junk", b"\x93\x01\x02\x03", b'\x82\xa1v\x02\xa4kind\xa5clock',
                                     b"\x85\xa1v\x02\xa4kind\xa7applied\xa1k\xcf\xff\xff\xff\xff\xff\xff\xff\xff\xa1u\x90\xa3cmd\x90"])
def test_malformed_messages_in_a_log_are_rejected_by_reason(tmp_path, payload):
    sc = short()
    p = _log_with(tmp_path / "bad.mcap", sc.source, [("clock", payload), ("applied", payload), ("done", payload)])
    run = load_run(p)
    assert run.trace.ticks == 0 and sum(run.rejected.values()) == 3
    r = run_cli(["summarize", str(p)], timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stdout == "", r.stderr
    assert re.fullmatch(rf"chatterfree summarize: error: {re.escape(str(p))}: no tick could be read \(no valid clock or applied "
                        r"message among the 3 messages of the world; refused: [a-z_]+ \d(, [a-z_]+ \d)*\)\n", r.stderr), r.stderr


def test_a_log_that_declares_more_than_the_limits_is_refused_in_one_line(tmp_path):
    huge = re.sub(r"(?m)^duration = .*$", "duration = 100000.0", load_scenario("paper").source)
    p = _log_with(tmp_path / "huge.mcap", huge, [])
    with pytest.raises(UsageError, match="duration"):
        load_run(p)
    r = run_cli(["summarize", str(p)], timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_a_small_log_never_allocates_its_scenarios_trace(tmp_path):
    """A log of a 1000-robot, 4000-tick scenario holding one clock allocates a trace of one tick."""
    lines = ["name = 'wide'", "dt = 0.01", "duration = 40.0", "[graph]", "edges = []", "[law]", "kind = 'linear'",
             "u1 = { alpha = 1.0, beta = 1.0 }", "u2 = { alpha = 1.0, beta = 1.0 }", "[leader]", "kind = 'circle'",
             "radius = 12.0", "omega = 0.3"]
    for i in range(1000):
        lines += ["[[robots]]", f"pose = [{i}.0, 0.0, 0.0]", "offset = [0.0, 0.0]", "pin = 1.0"]
    toml = "\n".join(lines) + "\n"
    p = _log_with(tmp_path / "wide.mcap", toml, [])
    run = load_run(p)
    assert run.scenario.n == 1000 and run.scenario.ticks == 4000
    assert run.builder.poses.shape[0] <= 2


@pytest.mark.parametrize("data", [b"", b"not an mcap at all", b"\x89MCAP0\r\n" + b"\x00" * 100])
def test_files_that_are_not_logs(tmp_path, data):
    p = tmp_path / "x.mcap"
    p.write_bytes(data)
    r = run_cli(["summarize", str(p)], timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
