"""A run in Rerun (rerun-sdk 0.41): a 2D scene you can read, and time series that show the run.

Two ways in, one picture. :func:`replay_trace` logs a finished ``Trace`` in a few column
sends; :class:`LiveScene` logs one frame at a time while a run goes on (``view.live``). Both
log the same entity paths with the same styles, and :func:`blueprint` lays out both.

The scene (view origin ``/world/camera``):

* y points up and the axes are equal: the view is drawn in the frame of ``/world/camera``,
  a transform with scale (1, -1) whose translation follows the formation's centre (leader
  plus mean offset), or sits still on the whole run (``camera="fit"``); a metric grid, the
  world axes and a scale bar fixed on screen give the metres;
* robot i has one colour (``view.style``) for its marker, its label, its heading arrow, its
  slot in the desired formation, its trail (the last ``trail_s`` seconds, fading) and its
  time series; the leader is white, with its whole path;
* graph links between the robots, and the leader's links to pinned robots: solid when up,
  dashed red when down; obstacles are filled discs.

The time series: the formation error as log10 of metres (Rerun has no log axis), v and
omega in a window that leaves out the start-up transient, with the peak in the title, and
each link's state as a lane of a state timeline.

Entity paths::

  world/camera                        Transform3D (view frame: follows the formation, y up)
  world/camera/hud/scale_bar          LineStrips2D + label, fixed on screen
  world/grid, world/axes              LineStrips2D, static
  world/obstacles                     Points2D (filled), world/obstacles/outline LineStrips2D
  world/leader/marker, world/leader/heading, world/leader/path
  world/robot_<i>/marker              Points2D, label "<i>"
  world/robot_<i>/heading             Arrows2D
  world/robot_<i>/trail               LineStrips2D (fading bands, redrawn TRAIL_HZ times a second)
  world/robot_<i>/trail/head          LineStrips2D (from the trail's newest point to the marker)
  world/slots                         Points2D: each robot's desired place; world/slots/outline the desired shape
  world/links/up, world/links/down    LineStrips2D
  series/error/robot_<i>, series/error/max, series/error/tolerance   Scalars, log10 [m]
  series/v/robot_<i>, series/omega/robot_<i>                         Scalars
  links/edge_<a>_<b>, links/pin_<i>   StateChange "up" | "down"
  events                              TextLog
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from chatterfree.consensus.metrics import formation_errors
from chatterfree.runtime.exits import UsageError

from . import style
from .style import SceneGeometry

__all__ = ["TIMELINE", "ViewOptions", "ReplayResult", "blueprint", "log_trace", "replay_trace", "LiveScene", "Windows",
           "find_viewer", "spawnable_viewer", "control_windows", "robot_path", "ERROR_FLOOR"]

TIMELINE = "sim_time"
ERROR_FLOOR = 1e-12  # [m] errors below this are drawn at log10 = -12 (an exact zero has no logarithm)
CAMERA = "world/camera"
# what is drawn over what (higher on top): the robots over everything that describes them
DRAW = {"grid": 0.0, "obstacles": 5.0, "path": 8.0, "slots": 10.0, "links": 15.0, "trail": 20.0, "heading": 35.0, "marker": 40.0}
GRID_LINES = 8  # about this many grid lines across the visible scene
TRAIL_SAMPLE_S = 0.15  # [s] of sim time between two points of a trail
TRAIL_HZ = 10.0  # trail redraws per simulated second (a head segment joins it to the marker every frame)


def robot_path(i: int) -> str:
    return f"world/robot_{i}"


@dataclass(frozen=True)
class ViewOptions:
    """How a run is shown.

    trail_s:      seconds of trail behind each robot (fading in ``trail_bands`` bands)
    camera:       "follow" the formation's centre, or "fit" the whole run in a still view
    view_radius:  half the height of the followed view [m]; default 3.5 formation scales
    transient_s:  the first seconds left out of the v and omega windows; default the larger
                  of 1 s and 2 % of the run
    scene_hz:     scene frames per simulated second at most (time series keep every tick)
    """

    trail_s: float = 10.0
    trail_bands: int = 4
    camera: Literal["follow", "fit"] = "follow"
    view_radius: float | None = None
    transient_s: float | None = None
    scene_hz: float = 50.0

    def transient(self, geom: SceneGeometry) -> float:
        return self.transient_s if self.transient_s is not None else max(1.0, 0.02 * geom.duration)

    def radius(self, geom: SceneGeometry) -> float:
        return self.view_radius if self.view_radius is not None else 3.5 * geom.scale

    def scene_every(self, dt: float) -> int:
        """Scene frames every this many ticks."""
        return max(1, int(round(1.0 / (self.scene_hz * dt))))


@dataclass(frozen=True)
class Window:
    """The y range of a control plot, and the peak it leaves out."""

    lo: float
    hi: float
    peak: float
    peak_robot: int
    peak_t: float


@dataclass(frozen=True)
class Windows:
    v: Window | None = None
    omega: Window | None = None


@dataclass
class ReplayResult:
    ticks: int  # number of ticks K replayed (states 0..K)
    recovered: bool  # True if the log was truncated and only its complete prefix was replayed
    save: str | None
    messages_read: int | None = None


# ---------------------------------------------------------------------------------- geometry
def _circle(x: float, y: float, r: float, m: int = 48) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * np.pi, m + 1)
    return np.c_[x + r * np.cos(a), y + r * np.sin(a)]


def _dashes(p: np.ndarray, q: np.ndarray, dash: float) -> list[np.ndarray]:
    """The segment p-q as dashes of length ``dash`` with equal gaps."""
    length = float(np.hypot(*(q - p)))
    if length <= 1e-9:
        return []
    count = max(1, int(length / (2.0 * dash)))
    step = (q - p) / length
    out = []
    for j in range(count + 1):
        a = 2.0 * dash * j
        if a >= length:
            break
        b = min(a + dash, length)
        out.append(np.stack([p + a * step, p + b * step]))
    return out


def _links(geom: SceneGeometry, xy: np.ndarray, lead: np.ndarray, edge_up: np.ndarray, pin_up: np.ndarray,
           dash: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(up strips, down dash strips) of one frame: graph edges, and leader links of pinned robots."""
    up: list[np.ndarray] = []
    down: list[np.ndarray] = []
    for e, (a, b) in enumerate(geom.edges):
        p, q = xy[a - 1], xy[b - 1]
        if e < len(edge_up) and edge_up[e]:
            up.append(np.stack([p, q]))
        else:
            down += _dashes(p, q, dash)
    for i in geom.pinned:
        if pin_up[i - 1]:
            up.append(np.stack([lead, xy[i - 1]]))
        else:
            down += _dashes(lead, xy[i - 1], dash)
    return up, down


def _places(geom: SceneGeometry, lead: np.ndarray) -> np.ndarray:
    """Each robot's desired place (N, 2): the leader plus its offset."""
    return lead[None, :] + geom.offsets


def _outline(geom: SceneGeometry, lead: np.ndarray) -> np.ndarray:
    """The desired formation's outline: the places in angular order, closed."""
    places = _places(geom, lead)
    order = geom.slot_order()
    return places[order + order[:1]] if geom.robots >= 3 else places


def _trail_bands(ts: np.ndarray, xy: np.ndarray, t_now: float, trail_s: float, bands: int) -> list[np.ndarray]:
    """The path of one robot over (t_now - trail_s, t_now] as ``bands`` strips, oldest first.
    Each band starts where the one before it ends, and has at least two points (a repeated
    point where the trail is shorter), so the strips join up and keep their colours."""
    start = t_now - trail_s
    edges = start + trail_s * np.arange(bands + 1) / bands
    keep = ts > start - 1e-9
    ts, xy = ts[keep], xy[keep]
    out: list[np.ndarray] = []
    for b in range(bands):
        pts = xy[(ts >= edges[b] - 1e-9) & (ts <= edges[b + 1] + 1e-9)]
        if out and len(pts):
            pts = np.concatenate([out[-1][-1:], pts])
        if len(pts) == 0:
            first = out[-1][-1:] if out else (xy[:1] if len(xy) else np.zeros((1, 2)))
            pts = np.repeat(first, 2, axis=0)
        elif len(pts) == 1:
            pts = np.repeat(pts, 2, axis=0)
        out.append(pts)
    return out


def _band_colors(color: style.RGBA, bands: int) -> list[style.RGBA]:
    r, g, b, _a = color
    return [(r, g, b, int(round(255 * (0.12 + 0.78 * (j + 1) / bands)))) for j in range(bands)]


def _window_of(after: np.ndarray, every: np.ndarray, times: np.ndarray) -> Window | None:
    """The y range of ``after`` (values past the transient) padded, and the peak of ``every`` (F, N)."""
    vals = after[np.isfinite(after)]
    if vals.size == 0:
        return None
    lo, hi = float(vals.min()), float(vals.max())
    span = max(hi - lo, 0.1 * max(abs(lo), abs(hi)), 0.05)
    mid = 0.5 * (lo + hi)
    lo, hi = min(lo, mid - 0.5 * span), max(hi, mid + 0.5 * span)
    pad = 0.08 * (hi - lo)
    mag = np.where(np.isfinite(every), np.abs(every), -1.0)
    f, i = np.unravel_index(int(np.argmax(mag)), mag.shape)
    return Window(lo - pad, hi + pad, float(every[f, i]), int(i) + 1, float(times[f]))


def control_windows(applied: np.ndarray, times: np.ndarray, transient_s: float) -> Windows:
    """y ranges of the v and omega plots over t >= ``transient_s``, and each one's peak over all of
    ``applied`` (F, N, 2) at ``times`` (F,)."""
    applied = np.asarray(applied, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    if applied.size == 0:
        return Windows()
    after = times >= transient_s - 1e-9
    if not after.any():
        after[:] = True
    return Windows(_window_of(applied[after, :, 0], applied[:, :, 0], times),
                   _window_of(applied[after, :, 1], applied[:, :, 1], times))


# --------------------------------------------------------------------------------- blueprint
def _window_title(name: str, unit: str, w: Window | None, transient_s: float) -> str:
    if w is None:
        return f"{name} [{unit}]"
    return (f"{name} [{unit}], window t ≥ {transient_s:g} s; peak |{name}| = {abs(w.peak):.3g} {unit} "
            f"(robot {w.peak_robot}, t = {w.peak_t:.2f} s)")


def blueprint(geom: SceneGeometry, opts: ViewOptions = ViewOptions(), windows: Windows = Windows(),
              bounds: tuple[float, float] | None = None) -> rrb.Blueprint:
    """The one layout of replay and live view: the scene on the left, the series on the right.

    ``bounds`` are the half width and half height of the scene view [m] (default: the followed
    view's radius); ``windows`` the y ranges of the control plots (None: automatic).
    """
    hx, hy = bounds if bounds is not None else (opts.radius(geom), opts.radius(geom))
    tr = opts.transient(geom)
    legend = rrb.PlotLegend(corner=rrb.Corner2D.RightTop, visible=geom.robots <= 8)
    hidden = rrb.PlotLegend(visible=False)

    def axis(w: Window | None) -> rrb.ScalarAxis | None:
        return None if w is None else rrb.ScalarAxis(range=(w.lo, w.hi), zoom_lock=False)

    scene = rrb.Spatial2DView(
        origin=f"/{CAMERA}", contents=["/world/**"], name="formation: x right, y up [m]",
        background=(18, 18, 22), visual_bounds=rrb.VisualBounds2D(x_range=(-hx, hx), y_range=(-hy, hy)))
    series = rrb.Vertical(
        rrb.TimeSeriesView(origin="/series/error", name="formation error, log10 of metres", plot_legend=legend),
        rrb.TimeSeriesView(origin="/series/v", name=_window_title("v", "m/s", windows.v, tr), axis_y=axis(windows.v),
                           plot_legend=hidden),
        rrb.TimeSeriesView(origin="/series/omega", name=_window_title("ω", "rad/s", windows.omega, tr),
                           axis_y=axis(windows.omega), plot_legend=hidden),
        rrb.Tabs(rrb.StateTimelineView(origin="/links", name="links (up / down)"), rrb.TextLogView(origin="/events", name="events")),
        row_shares=[3, 2, 2, 2],
    )
    return rrb.Blueprint(rrb.Horizontal(scene, series, column_shares=[3, 2]), rrb.TimePanel(state="collapsed"),
                         collapse_panels=True)


# ----------------------------------------------------------------------------- static parts
def _log_static(geom: SceneGeometry, opts: ViewOptions, region: tuple[float, float, float, float],
                leader_path: np.ndarray | None, bounds: tuple[float, float]) -> None:
    """Styles and everything that does not move: grid, axes, obstacles, the HUD scale bar.
    ``bounds``: half width and half height of the scene view [m]."""
    n, s = geom.robots, geom.scale
    colors = style.robot_colors(n)
    marker = 0.12 * s
    for i in range(1, n + 1):
        c = colors[i - 1]
        base = robot_path(i)
        rr.log(f"{base}/marker", rr.Points2D.from_fields(colors=[c], radii=marker, labels=[str(i)], show_labels=True,
                                                                  draw_order=DRAW["marker"]), static=True)
        rr.log(f"{base}/heading", rr.Arrows2D.from_fields(colors=[c], radii=0.035 * s, draw_order=DRAW["heading"]), static=True)
        bands = _band_colors(c, opts.trail_bands)
        rr.log(f"{base}/trail", rr.LineStrips2D.from_fields(colors=bands, radii=0.025 * s, draw_order=DRAW["trail"]), static=True)
        rr.log(f"{base}/trail/head", rr.LineStrips2D.from_fields(colors=bands[-1:], radii=0.025 * s, draw_order=DRAW["trail"]),
               static=True)
    rr.log("world/leader/marker", rr.Points2D.from_fields(colors=[style.LEADER], radii=0.1 * s, labels=["leader"], show_labels=True,
                                                             draw_order=DRAW["marker"] + 1), static=True)
    rr.log("world/leader/heading", rr.Arrows2D.from_fields(colors=[style.LEADER], radii=0.03 * s, draw_order=DRAW["heading"]), static=True)
    rr.log("world/leader/path", rr.LineStrips2D.from_fields(colors=[(240, 240, 240, 70)], radii=0.015 * s, draw_order=DRAW["path"]),
           static=True)
    if leader_path is not None and len(leader_path) >= 2:
        stride = max(1, len(leader_path) // 3000)
        rr.log("world/leader/path", rr.LineStrips2D([leader_path[::stride]]), static=True)
    rr.log("world/slots", rr.Points2D.from_fields(colors=[(*c[:3], 70) for c in colors], radii=0.16 * s, draw_order=DRAW["slots"]),
           static=True)
    rr.log("world/slots/outline", rr.LineStrips2D.from_fields(colors=[style.SLOT], radii=0.012 * s, draw_order=DRAW["slots"]), static=True)
    rr.log("world/links/up", rr.LineStrips2D.from_fields(colors=[style.LINK_UP], radii=0.022 * s, draw_order=DRAW["links"]), static=True)
    rr.log("world/links/down", rr.LineStrips2D.from_fields(colors=[style.LINK_DOWN], radii=0.022 * s, draw_order=DRAW["links"]),
           static=True)
    if len(geom.obstacles):
        obs = geom.obstacles
        rr.log("world/obstacles", rr.Points2D(obs[:, :2], radii=obs[:, 2], colors=[style.OBSTACLE], draw_order=DRAW["obstacles"]),
               static=True)
        rr.log("world/obstacles/outline", rr.LineStrips2D([_circle(x, y, r) for x, y, r in obs.tolist()],
                                                          colors=[style.OBSTACLE_EDGE], radii=0.01 * s,
                                                          draw_order=DRAW["obstacles"]), static=True)
    hx, hy = bounds
    _log_grid(region, 2.0 * max(hx, hy))
    # a scale bar of one grid step and the axis directions, fixed on screen (the HUD's frame is the view's, y down)
    step = style.nice_step(2.0 * max(hx, hy), GRID_LINES)
    x0, y0 = -0.95 * hx, 0.93 * hy
    rr.log(f"{CAMERA}/hud/scale_bar", rr.LineStrips2D([[[x0, y0], [x0 + step, y0]]], colors=[style.TEXT], radii=rr.Radius.ui_points(2.0),
                                                      labels=[f"{step:g} m"], show_labels=True), static=True)
    arrow = 0.5 * step
    oy = y0 - 0.25 * step
    rr.log(f"{CAMERA}/hud/axes", rr.Arrows2D(origins=[[x0, oy], [x0, oy]], vectors=[[arrow, 0.0], [0.0, -arrow]], colors=[style.AXIS],
                                             radii=rr.Radius.ui_points(1.5), labels=["x", "y"], show_labels=True), static=True)

    # the time series
    for i in range(1, n + 1):
        c = colors[i - 1]
        rr.log(f"series/error/robot_{i}", rr.SeriesLines(colors=[c], names=[f"robot {i}"], widths=[1.5]), static=True)
        rr.log(f"series/v/robot_{i}", rr.SeriesLines(colors=[c], names=[f"robot {i}"], widths=[1.5]), static=True)
        rr.log(f"series/omega/robot_{i}", rr.SeriesLines(colors=[c], names=[f"robot {i}"], widths=[1.5]), static=True)
    rr.log("series/error/max", rr.SeriesLines(colors=[style.MAX_ERROR], names=["max"], widths=[2.5]), static=True)
    if geom.settle_tol:
        rr.log("series/error/tolerance", rr.SeriesLines(colors=[style.TOLERANCE], names=[f"tolerance {geom.settle_tol:g} m"],
                                                        widths=[1.0]), static=True)
        if leader_path is not None:  # a replay knows the run's end; a live view draws it frame by frame
            rr.send_columns("series/error/tolerance", indexes=[rr.TimeColumn(TIMELINE, duration=[0.0, geom.duration])],
                            columns=rr.Scalars.columns(scalars=np.full(2, math.log10(geom.settle_tol))))
    config = rr.StateConfiguration(values=["up", "down"], colors=[style.STATE_UP, style.STATE_DOWN])
    for a, b in geom.edges:
        rr.log(f"links/edge_{a}_{b}", config, static=True)
    for i in geom.pinned:
        rr.log(f"links/pin_{i}", config, static=True)


def _log_grid(region: tuple[float, float, float, float], visible_span: float) -> None:
    """A metric grid over ``region`` (x0, y0, x1, y1) with about eight lines across the visible span,
    and the world axes through the origin."""
    x0, y0, x1, y1 = region
    step = style.nice_step(visible_span, GRID_LINES)
    xs = np.arange(math.floor(x0 / step), math.ceil(x1 / step) + 1) * step
    ys = np.arange(math.floor(y0 / step), math.ceil(y1 / step) + 1) * step
    lo_x, hi_x, lo_y, hi_y = float(xs[0]), float(xs[-1]), float(ys[0]), float(ys[-1])
    lines = [np.array([[x, lo_y], [x, hi_y]]) for x in xs.tolist()] + [np.array([[lo_x, y], [hi_x, y]]) for y in ys.tolist()]
    rr.log("world/grid", rr.LineStrips2D(lines, colors=[style.GRID], radii=rr.Radius.ui_points(0.7), draw_order=DRAW["grid"]), static=True)
    axes = [np.array([[lo_x, 0.0], [hi_x, 0.0]]), np.array([[0.0, lo_y], [0.0, hi_y]])]
    rr.log("world/axes", rr.LineStrips2D(axes, colors=[style.AXIS], radii=rr.Radius.ui_points(1.2), draw_order=DRAW["grid"] + 0.5),
           static=True)
    ticks = [(x, 0.0, f"{x:g} m") for x in xs.tolist() if x != 0.0] + [(0.0, y, f"{y:g} m") for y in ys.tolist() if y != 0.0]
    rr.log("world/axes/ticks", rr.Points2D([(x, y) for x, y, _ in ticks], radii=rr.Radius.ui_points(1.5), colors=[style.AXIS],
                                           labels=[t for _, _, t in ticks], show_labels=True, draw_order=DRAW["grid"] + 0.5), static=True)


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


# ----------------------------------------------------------------------------------- replay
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
    _log_static(geom, opts, region, lead, bounds)
    rr.send_columns(CAMERA, indexes=fidx, columns=_camera_columns(cam))

    # robots and leader
    arrow = 0.5 * s
    for i in range(1, n + 1):
        p = xy[frames, i - 1]
        th = poses[frames, i - 1, 2]
        base = robot_path(i)
        rr.send_columns(f"{base}/marker", indexes=fidx, columns=rr.Points2D.columns(positions=p))
        rr.send_columns(f"{base}/heading", indexes=fidx,
                        columns=rr.Arrows2D.columns(origins=p, vectors=arrow * np.c_[np.cos(th), np.sin(th)]))
    th0 = leader[frames, 2]
    rr.send_columns("world/leader/marker", indexes=fidx, columns=rr.Points2D.columns(positions=lead[frames]))
    rr.send_columns("world/leader/heading", indexes=fidx,
                    columns=rr.Arrows2D.columns(origins=lead[frames], vectors=0.8 * arrow * np.c_[np.cos(th0), np.sin(th0)]))

    # desired places, links
    outlines: list[np.ndarray] = []
    up_strips: list[np.ndarray] = []
    down_strips: list[np.ndarray] = []
    up_n, down_n = [], []
    edge_up = np.asarray(trace.edge_up, dtype=bool).reshape(K, -1)
    pin_up = np.asarray(trace.pin_up, dtype=bool).reshape(K, n)
    for k in frames.tolist():
        outlines.append(_outline(geom, lead[k]))
        ku = min(k, K - 1)
        if K > 0:
            up, down = _links(geom, xy[k], lead[k], edge_up[ku], pin_up[ku], 0.12 * s)
        else:
            up, down = [], []
        up_strips += up
        down_strips += down
        up_n.append(len(up))
        down_n.append(len(down))
    places = lead[frames][:, None, :] + geom.offsets[None, :, :]
    rr.send_columns("world/slots", indexes=fidx, columns=rr.Points2D.columns(positions=places.reshape(-1, 2)).partition(
        np.full(len(frames), n)))
    rr.send_columns("world/slots/outline", indexes=fidx,
                    columns=rr.LineStrips2D.columns(strips=outlines).partition(np.ones(len(frames), dtype=np.int64)))
    _send_strips("world/links/up", fidx, up_strips, up_n)
    _send_strips("world/links/down", fidx, down_strips, down_n)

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
            strips += _trail_bands(ts_w, xy_w, t, opts.trail_s, opts.trail_bands)
        rr.send_columns(f"{robot_path(i)}/trail", indexes=tidx_trail,
                        columns=rr.LineStrips2D.columns(strips=strips).partition(np.full(len(redraw), opts.trail_bands)))
        heads = [np.stack([xy[a, i - 1], xy[b, i - 1]]) for a, b in zip(last_redraw.tolist(), frames.tolist())]
        rr.send_columns(f"{robot_path(i)}/trail/head", indexes=fidx,
                        columns=rr.LineStrips2D.columns(strips=heads).partition(np.ones(len(frames), dtype=np.int64)))

    # time series
    tidx = [rr.TimeColumn(TIMELINE, duration=times)]
    err = formation_errors(poses, leader, geom.offsets)
    log_err = np.log10(np.maximum(err, ERROR_FLOOR))
    for i in range(1, n + 1):
        rr.send_columns(f"series/error/robot_{i}", indexes=tidx, columns=rr.Scalars.columns(scalars=log_err[:, i - 1]))
    rr.send_columns("series/error/max", indexes=tidx,
                    columns=rr.Scalars.columns(scalars=np.log10(np.maximum(np.nanmax(err, axis=1), ERROR_FLOOR))))
    windows = Windows()
    if K > 0:
        uidx = [rr.TimeColumn(TIMELINE, duration=times[:K])]
        applied = np.asarray(trace.applied, dtype=np.float64)
        for i in range(1, n + 1):
            rr.send_columns(f"series/v/robot_{i}", indexes=uidx, columns=rr.Scalars.columns(scalars=applied[:, i - 1, 0]))
            rr.send_columns(f"series/omega/robot_{i}", indexes=uidx, columns=rr.Scalars.columns(scalars=applied[:, i - 1, 1]))
        windows = control_windows(applied, times[:K], opts.transient(geom))
        for e, (a, b) in enumerate(geom.edges[: edge_up.shape[1]]):
            _send_states(f"links/edge_{a}_{b}", times[:K], edge_up[:, e])
        for i in geom.pinned:
            _send_states(f"links/pin_{i}", times[:K], pin_up[:, i - 1])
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
    rr.log("events", rr.TextLog(text, level=_LEVELS.get(str(ev.get("level", "info")), rr.TextLogLevel.INFO)))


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


# -------------------------------------------------------------------------------------- live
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
        _log_static(self.geom, self.opts, (-1.0, -1.0, 1.0, 1.0), None, (r, r))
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
        _log_grid(new, 2.0 * r)

    def frame(self, k: int, poses: np.ndarray, leader: np.ndarray, edge_up: np.ndarray, pin_up: np.ndarray) -> None:
        """The scene and the formation error at tick k (poses (N, 3), leader [x0, y0, th0, ...])."""
        g, s = self.geom, self.geom.scale
        t = k * g.dt
        rr.set_time(TIMELINE, duration=t)
        xy = np.asarray(poses, dtype=np.float64)[:, :2]
        th = np.asarray(poses, dtype=np.float64)[:, 2]
        lead = np.asarray(leader[:2], dtype=np.float64)
        center = lead + g.formation_center
        self._grow_grid(center)
        rr.log(CAMERA, rr.Transform3D(translation=[center[0], center[1], 0.0], scale=[1.0, -1.0, 1.0]))
        arrow = 0.5 * s
        redraw = self._last_trail is None or t - self._last_trail >= 1.0 / TRAIL_HZ - 1e-9
        if redraw:
            self._last_trail = t
        for i in range(1, g.robots + 1):
            base = robot_path(i)
            p = xy[i - 1]
            rr.log(f"{base}/marker", rr.Points2D.from_fields(positions=[p]))
            rr.log(f"{base}/heading", rr.Arrows2D.from_fields(origins=[p], vectors=[arrow * np.array([math.cos(th[i - 1]),
                                                                                                      math.sin(th[i - 1])])]))
            trail = self._trails[i - 1]
            if not trail or t - trail[-1][0] >= TRAIL_SAMPLE_S - 1e-9:
                trail.append((t, float(p[0]), float(p[1])))
            while trail and trail[0][0] < t - self.opts.trail_s:
                trail.popleft()
            if redraw:
                arr = np.asarray(list(trail) + [(t, float(p[0]), float(p[1]))], dtype=np.float64)
                rr.log(f"{base}/trail", rr.LineStrips2D.from_fields(strips=_trail_bands(arr[:, 0], arr[:, 1:], t, self.opts.trail_s,
                                                                                       self.opts.trail_bands)))
                self._trail_end[i - 1] = (float(p[0]), float(p[1]))
            rr.log(f"{base}/trail/head", rr.LineStrips2D.from_fields(strips=[np.array([self._trail_end[i - 1], p])]))
        th0 = float(leader[2])
        rr.log("world/leader/marker", rr.Points2D.from_fields(positions=[lead]))
        rr.log("world/leader/heading", rr.Arrows2D.from_fields(origins=[lead], vectors=[0.8 * arrow * np.array([math.cos(th0),
                                                                                                                  math.sin(th0)])]))
        self._leader_path.append((float(lead[0]), float(lead[1])))
        if len(self._leader_path) >= 2:
            rr.log("world/leader/path", rr.LineStrips2D.from_fields(strips=[np.asarray(self._leader_path)]))
        rr.log("world/slots", rr.Points2D.from_fields(positions=_places(g, lead)))
        rr.log("world/slots/outline", rr.LineStrips2D.from_fields(strips=[_outline(g, lead)]))
        up, down = _links(g, xy, lead, np.asarray(edge_up, dtype=bool), np.asarray(pin_up, dtype=bool), 0.12 * s)
        rr.log("world/links/up", rr.LineStrips2D.from_fields(strips=up))
        rr.log("world/links/down", rr.LineStrips2D.from_fields(strips=down))
        err = formation_errors(np.asarray(poses, dtype=np.float64)[None], np.asarray(leader, dtype=np.float64)[None], g.offsets)[0]
        for i in range(1, g.robots + 1):
            rr.log(f"series/error/robot_{i}", rr.Scalars(math.log10(max(float(err[i - 1]), ERROR_FLOOR))))
        rr.log("series/error/max", rr.Scalars(math.log10(max(float(np.nanmax(err)), ERROR_FLOOR))))
        if g.settle_tol:
            rr.log("series/error/tolerance", rr.Scalars(math.log10(g.settle_tol)))
        self._state_changes(t, edge_up, pin_up)
        self.frames += 1

    def _state_changes(self, t: float, edge_up: Sequence[bool] | np.ndarray, pin_up: Sequence[bool] | np.ndarray) -> None:
        lanes = [(f"links/edge_{a}_{b}", bool(edge_up[e])) for e, (a, b) in enumerate(self.geom.edges) if e < len(edge_up)]
        lanes += [(f"links/pin_{i}", bool(pin_up[i - 1])) for i in self.geom.pinned]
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
            rr.log(f"series/v/robot_{i}", rr.Scalars(float(u[i - 1, 0])))
            rr.log(f"series/omega/robot_{i}", rr.Scalars(float(u[i - 1, 1])))
        self._applied.append(u)
        self._applied_t.append(k * self.geom.dt)
        tr = self.opts.transient(self.geom)
        if self._windows_sent or k * self.geom.dt < 2.0 * tr:
            return None
        self._windows_sent = True
        return blueprint(self.geom, self.opts, control_windows(np.stack(self._applied), np.asarray(self._applied_t), tr))

    def event(self, ev: dict[str, Any]) -> None:
        log_event(ev, self.geom.dt)
