"""The views' pure parts: colours, grid steps, trails, dashes, control windows, the live counter, the layout file."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from chatterfree.consensus.scenario import load_scenario
from chatterfree.drawing import rerun as rview
from chatterfree.drawing import rerunscene as scene
from chatterfree.drawing import style
from chatterfree.drawing.foxglove import FoxgloveFrames
from chatterfree.drawing.layout import layout_json, series_paths
from chatterfree.orchestrator.view.live import LiveViewer
from chatterfree.runtime.process import RunSetup
from chatterfree.transport import wire

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("n", [1, 4, 10, 11, 64])
def test_every_robot_has_its_own_colour(n):
    colors = style.robot_colors(n)
    assert len(set(colors)) == n
    # bright enough for a dark background: no channel-sum near black
    assert min(sum(c[:3]) for c in colors) > 250


@pytest.mark.parametrize("span, step", [(12.0, 2.0), (30.0, 5.0), (1.0, 0.2), (160.0, 20.0)])
def test_grid_step_is_round(span, step):
    assert style.nice_step(span, 8) == pytest.approx(step)


def test_slot_order_outlines_the_diamond():
    geom = style.SceneGeometry.from_scenario(load_scenario("paper"))
    order = geom.slot_order()
    assert sorted(order) == [0, 1, 2, 3]
    off = geom.offsets[order]
    ang = np.unwrap(np.arctan2(off[:, 1], off[:, 0]))
    assert np.all(np.diff(ang) > 0)  # around the centre, never across it
    assert geom.scale == pytest.approx(2.0)


def test_trail_bands_cover_the_last_seconds_only():
    ts = np.arange(0.0, 30.0, 0.1)
    xy = np.c_[ts, np.zeros_like(ts)]
    bands = scene.trail_bands(ts, xy, 30.0, 10.0, 4)
    assert len(bands) == 4
    pts = np.concatenate(bands)
    assert pts[:, 0].min() >= 20.0 - 1e-9 and pts[:, 0].max() <= 30.0
    assert all(len(b) >= 2 for b in bands)
    early = scene.trail_bands(ts[:3], xy[:3], 0.2, 10.0, 4)  # shorter than the window: still four strips
    assert len(early) == 4 and all(len(b) >= 2 for b in early)


def test_dashes_leave_gaps():
    p, q = np.array([0.0, 0.0]), np.array([1.0, 0.0])
    dashes = scene._dashes(p, q, 0.1)
    drawn = sum(float(np.hypot(*(b - a))) for a, b in dashes)
    assert len(dashes) == 5 and drawn == pytest.approx(0.5)


def test_control_window_leaves_out_the_transient_and_names_the_peak():
    dt, K, n = 0.01, 2000, 3
    t = np.arange(K) * dt
    u = np.zeros((K, n, 2))
    u[:, :, 0] = 4.0 + 0.1 * np.sin(t)[:, None]
    u[:, :, 1] = 0.3
    u[3, 1, 0] = -250.0  # the start-up spike of robot 2 at t = 0.03 s
    w = rview.control_windows(u, t, 1.0)
    assert w.v is not None and w.omega is not None
    assert w.v.lo > 3.0 and w.v.hi < 5.0
    assert (w.v.peak, w.v.peak_robot, w.v.peak_t) == (-250.0, 2, pytest.approx(0.03))
    assert w.omega.lo < 0.3 < w.omega.hi


def _clock(k: int, n: int, e: int, x0: float = 0.0) -> wire.Clock:
    return wire.clock(k, k * 0.01, [True] * e, [True] + [False] * (n - 1), [True] * n,
                      [(x0 + i, 0.0, 0.0) for i in range(n)], [x0, 0.0, 0.0, 1.0, 0.0], (1.0, 0.0))


def test_live_viewer_counts_the_ticks_it_drops():
    sc = load_scenario("paper")
    setup = RunSetup(sc, wire.run_config(sc.source, sc.origin, record=True, settings={}))
    v = LiveViewer(setup)
    e = len(sc.edge_list)
    for k in (5, 6, 10, 10, 9, 30):  # a repeat and an older tick are not frames
        v.clock(_clock(k, sc.n, e))
    v.done(wire.done(40, "0" * 64, "completed", [(float(i), 0.0, 0.0) for i in range(sc.n)], (0.0, 0.0, 0.0, 1.0, 0.0)))
    s = v.stats
    assert (s.frames, s.first_tick, s.last_tick, s.done) == (5, 5, 40, True)
    assert s.frames + s.dropped == s.last_tick - s.first_tick + 1


def _decode_proto(msg):
    """A foxglove-sdk message read back with the official MCAP protobuf decoder."""
    from types import SimpleNamespace

    from mcap_protobuf.decoder import DecoderFactory

    sch = type(msg).get_schema()
    decoder = DecoderFactory().decoder_for("protobuf", SimpleNamespace(id=1, name=sch.name, encoding="protobuf", data=bytes(sch.data)))
    return decoder(msg.encode())


def test_point_cloud_puts_each_robot_where_it_is_in_its_colour():
    geom = style.SceneGeometry.from_scenario(load_scenario("paper"))
    frames = FoxgloveFrames(geom)
    poses = np.array([[1.0, 2.0, 0.0], [-3.0, 0.5, math.pi / 2], [0.0, -4.0, 1.0], [5.0, 5.0, -1.0]])
    leader = np.array([0.0, 0.0, 0.3, 4.0, 0.3])
    cloud = _decode_proto(frames.cloud(0, poses, leader))
    rows = [struct.unpack_from("<fffBBBB", cloud.data, o) for o in range(0, len(cloud.data), cloud.point_stride)]
    per = len(rows) // (geom.robots + 1)
    assert per * (geom.robots + 1) == len(rows)
    for i in range(geom.robots):
        blob = rows[i * per:(i + 1) * per]
        assert blob[0][:2] == pytest.approx(tuple(poses[i, :2]), abs=1e-5)  # the centre point first
        assert {r[3:] for r in blob} == {style.robot_color(i + 1, geom.robots)}


def test_layout_file_is_what_the_builder_makes():
    committed = (ROOT / "docs" / "foxglove-layout.json").read_text()
    assert committed == layout_json(), "regenerate with: make foxglove-layout"
    paths = series_paths(json.loads(committed))
    assert "/metrics/formation_error.log10_max" in paths and "/metrics/controls.v" in paths


def test_replay_and_live_scene_log_the_same_entities_with_the_same_styles(tmp_path):
    """One scene definition: a replay of a run and the same run logged frame by frame by the live
    scene write the same entity paths, with the same static styles (both .rrd read back with
    Rerun's own reader)."""
    from chatterfree.consensus.engine import run_inproc
    from support.rrd import read_rrd

    sc = load_scenario("paper").with_changes({"duration": 1.0})
    trace = run_inproc(sc)
    geom = style.SceneGeometry.from_scenario(sc)
    replayed = tmp_path / "replay.rrd"
    rview.replay_trace(trace, geom, save=str(replayed), recording_id="replay")
    live_rrd = tmp_path / "live.rrd"
    rec = rview.open_sink("chatterfree", save=str(live_rrd), recording_id="live")
    live = rview.LiveScene(geom)
    rec.send_blueprint(live.start())
    for ev in trace.events:
        live.event(ev)
    for k in range(trace.ticks + 1):
        ku = min(k, trace.ticks - 1)
        live.frame(k, trace.poses[k], trace.leader[k], trace.edge_up[ku], trace.pin_up[ku])
        if k < trace.ticks:
            live.controls(k, trace.applied[k])
    rec.flush(timeout_sec=30.0)
    rec.disconnect()
    a, b = read_rrd(replayed), read_rrd(live_rrd)
    world = {p for p in a if p.startswith(("/world", "/series", "/links", "/events"))}
    assert "/events" in world and world == {p for p in b if p.startswith(("/world", "/series", "/links", "/events"))}
    for path in world:
        assert a[path].static == b[path].static or path in ("/world/grid", "/world/axes", "/world/axes/ticks",
                                                            "/world/leader/path"), path  # the grid grows live; the path is drawn as it goes
    assert a["/world/robot_1/marker"].at("Points2D:positions", 1.0) == b["/world/robot_1/marker"].at("Points2D:positions", 1.0)
