"""The views of real runs: the Rerun replay read back, the run log in Foxglove and Rerun, the live view.

Every run here is a real co-simulation (OS processes, Zenoh); recordings are read back with
Rerun's own chunk reader and checked with ``rerun rrd verify``; the run log with the official
mcap readers; the Foxglove server with a plain WebSocket client. No timing is asserted:
every wait has a deadline, and what a live view draws is compared with what it says it drew.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import re
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import psutil
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from chatterfree.consensus.metrics import formation_errors
from chatterfree.drawing import style
from chatterfree.drawing.foxglove import channel_schemas
from chatterfree.drawing.layout import series_paths
from chatterfree.recorder.runlog import load_run
from chatterfree.transport.session import free_tcp_endpoint
from support.procs import chatterfree_cmd
from support.rrd import RERUN, entity_paths, read_rrd, verify
from support.swarm import run_cli

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore:RRD file has no footer")]

ROOT = Path(__file__).resolve().parents[2]
N = 4
SCENE = {"/world/camera", "/world/leader/marker", "/world/leader/heading", "/world/leader/path", "/world/slots", "/world/links/up",
         "/world/grid", "/world/axes", "/world/camera/hud/scale_bar",
         *(f"/world/robot_{i}/{part}" for i in range(1, N + 1) for part in ("marker", "heading", "trail"))}
SERIES = {"/series/error/max", *(f"/series/{s}/robot_{i}" for s in ("error", "v", "omega") for i in range(1, N + 1)),
          "/links/edge_1_2", "/links/pin_1"}


@pytest.fixture(scope="module")
def paper(builtin_run):
    """The full `paper` scenario's co-simulation of the session: (run dir, loaded run)."""
    code, _summary, out = builtin_run("paper")
    assert code == 0
    return out, load_run(out / "run.mcap")


def _free_port() -> int:
    return int(free_tcp_endpoint().rsplit(":", 1)[1])


# ------------------------------------------------------------------------------ the replay
def test_replay_of_paper_reads_the_right_way_up(paper, tmp_path):
    out, run = paper
    rrd = tmp_path / "paper.rrd"
    r = run_cli(["replay", str(out / "run.mcap"), "--save", str(rrd)], timeout=600)
    assert r.returncode == 0, r.stderr
    verify(rrd)
    assert SCENE | SERIES <= entity_paths(rrd)
    rec = read_rrd(rrd)
    trace = run.trace
    t_end = trace.ticks * trace.dt
    assert t_end == pytest.approx(60.0)

    # y up: the scene is drawn in the camera's frame; a 2D view's screen y grows downwards
    cam = rec["/world/camera"]
    c = np.asarray(cam.at("Transform3D:translation", 60.0)[0])
    scale = np.asarray(cam.at("Transform3D:scale", 60.0)[0])
    assert scale.tolist() == [1.0, -1.0, 1.0]  # equal axes, y mirrored back to up

    def screen(p):
        return (np.asarray(p[0]) - c[:2]) / scale[:2]

    robot1 = rec["/world/robot_1/marker"].at("Points2D:positions", 60.0)
    lead = rec["/world/leader/marker"].at("Points2D:positions", 60.0)
    assert robot1[0] == pytest.approx(trace.poses[-1, 0, :2].tolist(), abs=1e-4)
    assert lead[0] == pytest.approx(trace.leader[-1, :2].tolist(), abs=1e-4)
    assert screen(robot1)[1] < screen(lead)[1] - 1.5  # robot 1 (offset (0, +2)) is drawn above the leader

    # one colour per robot, shared by its marker, heading, trail and its three time series
    colours = []
    for i in range(1, N + 1):
        marker = rec[f"/world/robot_{i}/marker"].static["Points2D:colors"][0]
        assert rec[f"/world/robot_{i}/heading"].static["Arrows2D:colors"][0] == marker
        assert {c_ & 0xFFFFFF00 for c_ in rec[f"/world/robot_{i}/trail"].static["LineStrips2D:colors"]} == {marker & 0xFFFFFF00}
        for s in ("error", "v", "omega"):
            assert rec[f"/series/{s}/robot_{i}"].static["SeriesLines:colors"][0] == marker, (s, i)
        colours.append(marker)
    assert len(set(colours)) == N

    # the leader's whole path
    path = np.asarray(rec["/world/leader/path"].static["LineStrips2D:strips"][0])
    assert len(path) > 100
    assert path[0] == pytest.approx(trace.leader[0, :2].tolist(), abs=1e-4)
    assert np.hypot(path[:, 0], path[:, 1]).max() == pytest.approx(12.0, rel=0.02)  # the 12 m circle

    # the formation error as log10 of metres, for a log-scale reading
    err = formation_errors(trace.poses, trace.leader, run.scenario.offsets)
    for t in (0.0, 5.0, 60.0):
        k = int(round(t / trace.dt))
        got = rec["/series/error/robot_1"].at("Scalars:scalars", t)
        assert got[0] == pytest.approx(math.log10(err[k, 0]), abs=1e-9)
    assert rec["/series/error/max"].at("Scalars:scalars", 60.0)[0] < math.log10(1e-6)  # 3e-8 m is readable on this scale

    # the blueprint names the log scale and leaves the start-up transient out of v's window
    views = _views(rrd)
    assert "log10" in views["/series/error"]["name"]
    v_range = views["/series/v"]["range"]
    assert v_range is not None and v_range[1] < 50.0 < abs(trace.applied[:, :, 0]).max()
    assert "peak" in views["/series/v"]["name"]


def _views(rrd: Path) -> dict[str, dict[str, object]]:
    """origin -> {name, range (ScalarAxis, if any)} of the views in the file's blueprint."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(rrd))
    found: dict[str, dict[str, object]] = {}
    ranges: dict[str, list[float]] = {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        rb = chunk.to_record_batch()
        cols = {c: rb.column(c).to_pylist()[-1] for c in rb.schema.names if ":" in c}
        if "ViewBlueprint:space_origin" in cols:
            found[chunk.entity_path] = {"origin": cols["ViewBlueprint:space_origin"][0], "name": cols["ViewBlueprint:display_name"][0]}
        if "ScalarAxis:range" in cols:
            ranges[chunk.entity_path.rsplit("/", 1)[0]] = cols["ScalarAxis:range"][0]
    return {str(v["origin"]): {"name": v["name"], "range": ranges.get(path)} for path, v in found.items()}


# ------------------------------------------------------------------------- the run log elsewhere
def _messages(mcap: Path, topics: set[str]) -> dict[str, list[object]]:
    out: dict[str, list[object]] = {t: [] for t in topics}
    with open(mcap, "rb") as f:
        for _schema, channel, _msg, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=[t for t in topics if t.startswith("/") and not t.startswith("/metrics") and not t.startswith("/events/")]):
            if len(out[channel.topic]) < 50:
                out[channel.topic].append(decoded)
    with open(mcap, "rb") as f:
        for _schema, channel, msg in make_reader(f).iter_messages(topics=[t for t in topics if t.startswith(("/metrics", "/events/"))]):
            if len(out[channel.topic]) < 50:
                out[channel.topic].append(json.loads(msg.data))
    return out


def _resolve(msg: object, field: str) -> object:
    for part in field.split("."):
        m = re.fullmatch(r"(\w+)(?:\[(\d+)\])?", part)
        assert m, part
        msg = msg[m.group(1)] if isinstance(msg, dict) else getattr(msg, m.group(1))
        if m.group(2) is not None:
            msg = msg[int(m.group(2))]
    return msg


def test_foxglove_layout_paths_exist_in_a_real_run_log(paper):
    out, run = paper
    doc = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    with open(out / "run.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    channels = {ch.topic: (ch.message_encoding, summary.schemas[ch.schema_id].name) for ch in summary.channels.values()}
    panels = _panels(doc)
    scene = next(p for p in panels if p["panelType"] == "ThreeDee")
    topics3d = set(scene["config"]["topics"])
    assert {"/scene", "/robots"} <= topics3d
    for t in topics3d:
        assert t in channels and channels[t][0] == "protobuf", t
    paths = series_paths(doc)
    assert paths
    plot_topics = {p.split(".", 1)[0] for p in paths}
    log_panel = next(p for p in panels if p["panelType"] == "RosOut" or "topicToRender" in p.get("config", {}))
    msgs = _messages(out / "run.mcap", plot_topics | {"/tf", log_panel["config"]["topicToRender"]})
    for p in paths:
        topic, field = p.split(".", 1)
        assert channels[topic][0] == "json", p
        assert msgs[topic], f"no message on {topic}"
        val = _resolve(msgs[topic][-1], field)
        vals = val if isinstance(val, list) else [val]
        assert len(vals) >= 1 and all(isinstance(x, int | float) for x in vals), (p, val)
    frames = {tr.child_frame_id for m in msgs["/tf"] for tr in m.transforms}
    assert scene["config"]["followTf"] in frames
    assert msgs[log_panel["config"]["topicToRender"]], "the log panel's topic is empty"


def _panels(doc: object) -> list[dict]:
    out: list[dict] = []
    if isinstance(doc, dict):
        if doc.get("type") == "panel":
            out.append(doc)
        for v in doc.values():
            out += _panels(v)
    elif isinstance(doc, list):
        for v in doc:
            out += _panels(v)
    return out


def test_run_log_shows_robots_in_rerun_and_names_its_schemas(paper, tmp_path):
    out, run = paper
    mcap = out / "run.mcap"
    with open(mcap, "rb") as f:
        summary = make_reader(f).get_summary()
    wire_channels = [ch for ch in summary.channels.values() if ch.message_encoding == "msgpack"]
    assert len(wire_channels) >= 5
    for ch in wire_channels:  # every wire channel carries the JSON Schema of its kind
        sch = summary.schemas[ch.schema_id]
        assert sch.encoding == "jsonschema" and sch.name.startswith("chatterfree."), ch.topic
        assert json.loads(sch.data)["type"] == "object"
    # Rerun's own MCAP loader draws the robots: foxglove.PointCloud -> Points3D, in each robot's colour
    rrd = tmp_path / "mcap.rrd"
    conv = subprocess.run([RERUN, "mcap", "convert", str(mcap), "-o", str(rrd)], capture_output=True, text=True, timeout=300)
    assert conv.returncode == 0, conv.stderr[-2000:]
    verify(rrd)
    robots = read_rrd(rrd, timeline="message_log_time")["/robots"]
    pts = robots.rows["Points3D:positions"]
    cols = robots.rows["Points3D:colors"]
    assert len(pts) == len(cols) > 1000
    t_last, last = max(pts, key=lambda r: r[0])
    colours_last = max(cols, key=lambda r: r[0])[1]
    per = len(last) // (N + 1)
    for i in range(N):
        assert last[i * per][:2] == pytest.approx(run.trace.poses[-1, i, :2].tolist(), abs=1e-3)
        r_, g_, b_, a_ = style.robot_color(i + 1, N)
        assert colours_last[i * per] == (r_ << 24) | (g_ << 16) | (b_ << 8) | a_


# ----------------------------------------------------------------------------------- errors
def test_missing_viewer_binary_is_one_line_and_exit_2(paper, tmp_path):
    out, _run = paper
    env = {**os.environ, "PATH": "/usr/bin:/bin"}
    hide = ("import sys; sys.executable = '/nonexistent/bin/python'; from chatterfree.orchestrator.cli import main; "
            "sys.exit(main(sys.argv[1:]))")
    for args in (["replay", str(out / "run.mcap")], ["run", "paper", "--view", "--out", str(tmp_path / "never")]):
        r = subprocess.run([sys.executable, "-c", hide, *args], capture_output=True, text=True, timeout=120, env=env)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
        assert "rerun" in lines[0] and "--save" in lines[0]
    assert not (tmp_path / "never").exists()  # refused before anything ran
    # the binary is there but no window can open (no display): the same kind of refusal
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = subprocess.run(chatterfree_cmd() + ["replay", str(out / "run.mcap")], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "display" in r.stderr and "--view-url" in r.stderr and "--save" in r.stderr


# ------------------------------------------------------------------------------- live views
@pytest.fixture
def procs():
    """Processes a test starts (and their children), killed by pid at teardown."""
    started: list[subprocess.Popen] = []
    yield started
    for p in started:
        try:
            kids = psutil.Process(p.pid).children(recursive=True)
        except psutil.NoSuchProcess:
            kids = []
        for proc in [*kids, p]:
            try:
                proc.send_signal(signal.SIGKILL)
            except (psutil.NoSuchProcess, ProcessLookupError):
                pass
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            pass


STATS = re.compile(r"viewer: (\d+) frames \(ticks (\d+)\.\.(\d+)\), (\d+) ticks dropped")


def _stats(text: str) -> tuple[int, int, int, int]:
    m = STATS.search(text)
    assert m, text[-2000:]
    frames, first, last, dropped = (int(x) for x in m.groups())
    assert frames >= 1 and frames + dropped == last - first + 1
    return frames, first, last, dropped


def test_run_view_streams_to_a_rerun_grpc_sink(short_scenario, cosim, tmp_path, procs):
    port = _free_port()
    sink = tmp_path / "sink.rrd"
    log = open(tmp_path / "sink.log", "wb")
    procs.append(subprocess.Popen([RERUN, "--port", str(port), "--save", str(sink)], stdout=log, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL))
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    _wait_port(port, 60.0)
    run = cosim(short_scenario(duration=8.0), deadline=30.0, extra=("--view-url", url))
    assert run.wait(300) == 0, run.stderr
    frames, first, last, _dropped = _stats((run.out / "logs" / "viewer.log").read_text())
    assert last == run.summary()["ticks"]  # the final poses of done are the last frame
    procs_of_run = [p for p in run.summary()["processes"] if p["role"] == "viewer"]
    assert procs_of_run and procs_of_run[0]["exit_code"] == 0
    # the sink holds exactly the frames the viewer says it drew (it may still be writing them)
    end = time.monotonic() + 60.0
    while True:
        rec = read_rrd(sink) if sink.exists() else {}
        rows = len(rec.get("/world/robot_1/marker", SimpleNamespace(rows={})).rows.get("Points2D:positions", []))
        if rows >= frames or time.monotonic() > end:
            break
        time.sleep(0.5)
    assert rows == frames
    assert SCENE <= set(rec)
    assert len(rec["/world/camera"].rows["Transform3D:translation"]) == frames
    assert {"/series/error/robot_1", "/series/v/robot_1", "/links/edge_1_2"} <= set(rec)


def _wait_port(port: int, timeout: float) -> None:
    import socket

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"nothing listens on port {port}")


def test_run_foxglove_speaks_the_protocol_while_a_second_viewer_saves(short_scenario, cosim, tmp_path, procs):
    """``run --foxglove PORT``: server info, one advertisement per run-log channel, a message on each;
    meanwhile ``chatterfree view`` joins the same run like any outside client and saves an .rrd."""
    port = _free_port()
    run = cosim(short_scenario(duration=60.0), name="fox", deadline=30.0, extra=("--foxglove", str(port)))
    rrd = tmp_path / "live.rrd"
    vlog = open(tmp_path / "view.log", "wb")
    procs.append(subprocess.Popen(chatterfree_cmd() + ["view", "--run", run.run_id, "--connect", run.endpoint, "--save", str(rrd),
                                                       "--startup-timeout", "60"],
                                  stdout=vlog, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL))
    _wait_port(port, 90.0)
    info, channels, got = asyncio.run(_foxglove_client(port, deadline_s=180.0))
    assert info["op"] == "serverInfo" and "chatterfree" in info["name"]
    expected = {topic: name for topic, _enc, name, _se, _d in channel_schemas()}
    assert {c["topic"]: c["schemaName"] for c in channels} == expected
    assert {c["topic"]: c["encoding"] for c in channels}["/scene"] == "protobuf"
    missing = set(expected) - {t for t, n in got.items() if n > 0}
    assert not missing, f"no message on {sorted(missing)}"
    assert run.wait(300) == 0, run.stderr
    _stats((run.out / "logs" / "viewer.log").read_text())
    viewer = procs[-1]
    assert viewer.wait(120) == 0
    frames, _first, last, _dropped = _stats((tmp_path / "view.log").read_text())
    assert last == run.summary()["ticks"]
    verify(rrd)
    rec = read_rrd(rrd)
    assert len(rec["/world/robot_1/marker"].rows["Points2D:positions"]) == frames
    assert SCENE <= set(rec)


async def _foxglove_client(port: int, deadline_s: float) -> tuple[dict, list[dict], dict[str, int]]:
    """Subscribe to every advertised channel; count the messages of each until all have one (or the deadline)."""
    import websockets

    end = time.monotonic() + deadline_s
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                  max_size=None, open_timeout=30) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        info = None
        channels: dict[int, dict] = {}
        got: dict[str, int] = {}
        subs: dict[int, str] = {}
        while time.monotonic() < end:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=max(0.1, end - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "serverInfo":
                    info = msg
                elif msg.get("op") == "advertise":
                    new = [c for c in msg["channels"] if c["id"] not in channels]
                    for c in new:
                        channels[c["id"]] = c
                        got.setdefault(c["topic"], 0)
                    sub = [{"id": 100 + c["id"], "channelId": c["id"]} for c in new]
                    subs.update({100 + c["id"]: c["topic"] for c in new})
                    if sub:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": sub}))
            elif frame and frame[0] == 0x01:  # message data: opcode, subscription id, log time, payload
                sub_id, _t = struct.unpack_from("<IQ", frame, 1)
                topic = subs.get(sub_id)
                if topic is not None:
                    got[topic] += 1
            if channels and info is not None and all(n > 0 for n in got.values()) and len(got) >= len(channel_schemas()):
                break
        assert info is not None, "no serverInfo"
        return info, list(channels.values()), got


def test_a_late_foxglove_client_gets_the_last_event():
    """Rare channels are latched: a client subscribing after the last event still receives it."""
    import websockets

    from chatterfree.orchestrator.view.live import FoxgloveOut

    fox = FoxgloveOut("127.0.0.1", 0, "chatterfree latch")
    try:
        fox.log("/events/detail", json.dumps({"k": 3, "t": 0.03, "type": "link_down"}).encode(), 30_000_000)

        async def first_message() -> bytes | None:
            async with websockets.connect(f"ws://127.0.0.1:{fox.port}", subprotocols=["foxglove.sdk.v1"], open_timeout=30) as ws:
                end = time.monotonic() + 60.0
                while time.monotonic() < end:
                    try:
                        frame = await asyncio.wait_for(ws.recv(), timeout=1.0)
                    except TimeoutError:
                        continue
                    if isinstance(frame, str):
                        msg = json.loads(frame)
                        if msg.get("op") == "advertise":
                            ch = next(c for c in msg["channels"] if c["topic"] == "/events/detail")
                            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": ch["id"]}]}))
                    elif frame[0] == 0x01:
                        return bytes(frame[13:])
            return None

        payload = asyncio.run(first_message())
    finally:
        fox.close()
    assert payload is not None and json.loads(payload)["type"] == "link_down"
