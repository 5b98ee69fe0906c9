"""The Rerun scene of a run, defined once: entity paths, styles, what a frame shows, the layout.

The replay (:func:`chatterfree.drawing.rerun.log_trace`, whole columns) and the live view
(:class:`chatterfree.drawing.rerun.LiveScene`, one frame at a time) log the paths named here,
with the styles :func:`log_static` sets, the frame geometry of :func:`frame_links`,
:func:`places`, :func:`outline`, :func:`headings` and :func:`trail_bands`, and the layout of
:func:`blueprint`.

The scene (view origin ``/world/camera``):

* y points up and the axes are equal: the view is drawn in the frame of ``/world/camera``,
  a transform with scale (1, -1) whose translation follows the formation's centre (leader
  plus mean offset), or sits still on the whole run (``camera="fit"``); a metric grid, the
  world axes and a scale bar fixed on screen give the metres;
* robot i has one colour (``drawing.style``) for its marker, its label, its heading arrow, its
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
from dataclasses import dataclass
from typing import Literal

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from . import style
from .style import SceneGeometry

TIMELINE = "sim_time"
ERROR_FLOOR = 1e-12  # [m] errors below this are drawn at log10 = -12 (an exact zero has no logarithm)
# what is drawn over what (higher on top): the robots over everything that describes them
DRAW = {"grid": 0.0, "obstacles": 5.0, "path": 8.0, "slots": 10.0, "links": 15.0, "trail": 20.0, "heading": 35.0, "marker": 40.0}
GRID_LINES = 8  # about this many grid lines across the visible scene
TRAIL_SAMPLE_S = 0.15  # [s] of sim time between two points of a trail
TRAIL_HZ = 10.0  # trail redraws per simulated second (a head segment joins it to the marker every frame)

# ------------------------------------------------------------------------------ entity paths
CAMERA = "world/camera"
SCALE_BAR = f"{CAMERA}/hud/scale_bar"
HUD_AXES = f"{CAMERA}/hud/axes"
GRID = "world/grid"
AXES = "world/axes"
AXIS_TICKS = "world/axes/ticks"
OBSTACLES = "world/obstacles"
OBSTACLE_OUTLINE = "world/obstacles/outline"
LEADER_MARKER = "world/leader/marker"
LEADER_HEADING = "world/leader/heading"
LEADER_PATH = "world/leader/path"
SLOTS = "world/slots"
SLOT_OUTLINE = "world/slots/outline"
LINKS_UP = "world/links/up"
LINKS_DOWN = "world/links/down"
ERROR_MAX = "series/error/max"
ERROR_TOLERANCE = "series/error/tolerance"
EVENTS = "events"


def robot_path(i: int, part: str = "") -> str:
    """``world/robot_<i>``, or one of its parts: ``marker``, ``heading``, ``trail``, ``trail/head``."""
    return f"world/robot_{i}/{part}" if part else f"world/robot_{i}"


def series(kind: Literal["error", "v", "omega"], i: int) -> str:
    """The time series of robot i: its formation error (log10 m), v or omega."""
    return f"series/{kind}/robot_{i}"


def lane(edge: tuple[int, int] | None = None, pin: int | None = None) -> str:
    """The state lane of graph edge (a, b), or of robot ``pin``'s link to the leader."""
    return f"links/edge_{edge[0]}_{edge[1]}" if edge is not None else f"links/pin_{pin}"


def link_lanes(geom: SceneGeometry) -> list[str]:
    """The state lanes: one per graph edge (in the order of ``edge_up``), then one per pinned robot."""
    return [lane(edge=e) for e in geom.edges] + [lane(pin=i) for i in geom.pinned]


# ------------------------------------------------------------------------------ options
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


# ------------------------------------------------------------------------------ geometry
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


def frame_links(geom: SceneGeometry, xy: np.ndarray, lead: np.ndarray, edge_up: np.ndarray,
                pin_up: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(up strips, down dash strips) of one frame: graph edges, and leader links of pinned robots."""
    dash = 0.12 * geom.scale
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


def places(geom: SceneGeometry, lead: np.ndarray) -> np.ndarray:
    """Each robot's desired place (N, 2): the leader plus its offset."""
    return lead[None, :] + geom.offsets


def outline(geom: SceneGeometry, lead: np.ndarray) -> np.ndarray:
    """The desired formation's outline: the places in angular order, closed."""
    at = places(geom, lead)
    order = geom.slot_order()
    return at[order + order[:1]] if geom.robots >= 3 else at


def trail_bands(ts: np.ndarray, xy: np.ndarray, t_now: float, trail_s: float, bands: int) -> list[np.ndarray]:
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


def headings(theta: np.ndarray | float, length: float) -> np.ndarray:
    """Heading arrows of ``length`` for the angles ``theta`` (any shape): shape + (2,)."""
    th = np.asarray(theta, dtype=np.float64)
    return length * np.stack([np.cos(th), np.sin(th)], axis=-1)


def arrow_length(geom: SceneGeometry) -> float:
    """A robot's heading arrow [m]; the leader's is 0.8 of it."""
    return 0.5 * geom.scale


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


# ------------------------------------------------------------------------------ layout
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


# ------------------------------------------------------------------------------ styles and the static parts
def log_static(geom: SceneGeometry, opts: ViewOptions, region: tuple[float, float, float, float],
                leader_path: np.ndarray | None, bounds: tuple[float, float]) -> None:
    """Styles and everything that does not move: grid, axes, obstacles, the HUD scale bar.
    ``bounds``: half width and half height of the scene view [m]."""
    n, s = geom.robots, geom.scale
    colors = style.robot_colors(n)
    radius = 0.12 * s
    for i in range(1, n + 1):
        c = colors[i - 1]
        rr.log(robot_path(i, "marker"), rr.Points2D.from_fields(colors=[c], radii=radius, labels=[str(i)], show_labels=True,
                                                                  draw_order=DRAW["marker"]), static=True)
        rr.log(robot_path(i, "heading"), rr.Arrows2D.from_fields(colors=[c], radii=0.035 * s, draw_order=DRAW["heading"]), static=True)
        bands = _band_colors(c, opts.trail_bands)
        rr.log(robot_path(i, "trail"), rr.LineStrips2D.from_fields(colors=bands, radii=0.025 * s, draw_order=DRAW["trail"]), static=True)
        rr.log(robot_path(i, "trail/head"), rr.LineStrips2D.from_fields(colors=bands[-1:], radii=0.025 * s, draw_order=DRAW["trail"]),
               static=True)
    rr.log(LEADER_MARKER, rr.Points2D.from_fields(colors=[style.LEADER], radii=0.1 * s, labels=["leader"], show_labels=True,
                                                             draw_order=DRAW["marker"] + 1), static=True)
    rr.log(LEADER_HEADING, rr.Arrows2D.from_fields(colors=[style.LEADER], radii=0.03 * s, draw_order=DRAW["heading"]), static=True)
    rr.log(LEADER_PATH, rr.LineStrips2D.from_fields(colors=[(240, 240, 240, 70)], radii=0.015 * s, draw_order=DRAW["path"]),
           static=True)
    if leader_path is not None and len(leader_path) >= 2:
        stride = max(1, len(leader_path) // 3000)
        rr.log(LEADER_PATH, rr.LineStrips2D([leader_path[::stride]]), static=True)
    rr.log(SLOTS, rr.Points2D.from_fields(colors=[(*c[:3], 70) for c in colors], radii=0.16 * s, draw_order=DRAW["slots"]),
           static=True)
    rr.log(SLOT_OUTLINE, rr.LineStrips2D.from_fields(colors=[style.SLOT], radii=0.012 * s, draw_order=DRAW["slots"]), static=True)
    rr.log(LINKS_UP, rr.LineStrips2D.from_fields(colors=[style.LINK_UP], radii=0.022 * s, draw_order=DRAW["links"]), static=True)
    rr.log(LINKS_DOWN, rr.LineStrips2D.from_fields(colors=[style.LINK_DOWN], radii=0.022 * s, draw_order=DRAW["links"]),
           static=True)
    if len(geom.obstacles):
        obs = geom.obstacles
        rr.log(OBSTACLES, rr.Points2D(obs[:, :2], radii=obs[:, 2], colors=[style.OBSTACLE], draw_order=DRAW["obstacles"]),
               static=True)
        rr.log(OBSTACLE_OUTLINE, rr.LineStrips2D([_circle(x, y, r) for x, y, r in obs.tolist()],
                                                          colors=[style.OBSTACLE_EDGE], radii=0.01 * s,
                                                          draw_order=DRAW["obstacles"]), static=True)
    hx, hy = bounds
    log_grid(region, 2.0 * max(hx, hy))
    # a scale bar of one grid step and the axis directions, fixed on screen (the HUD's frame is the view's, y down)
    step = style.nice_step(2.0 * max(hx, hy), GRID_LINES)
    x0, y0 = -0.95 * hx, 0.93 * hy
    rr.log(SCALE_BAR, rr.LineStrips2D([[[x0, y0], [x0 + step, y0]]], colors=[style.TEXT], radii=rr.Radius.ui_points(2.0),
                                                      labels=[f"{step:g} m"], show_labels=True), static=True)
    arrow = 0.5 * step
    oy = y0 - 0.25 * step
    rr.log(HUD_AXES, rr.Arrows2D(origins=[[x0, oy], [x0, oy]], vectors=[[arrow, 0.0], [0.0, -arrow]], colors=[style.AXIS],
                                             radii=rr.Radius.ui_points(1.5), labels=["x", "y"], show_labels=True), static=True)

    # the time series
    for i in range(1, n + 1):
        c = colors[i - 1]
        rr.log(series("error", i), rr.SeriesLines(colors=[c], names=[f"robot {i}"], widths=[1.5]), static=True)
        rr.log(series("v", i), rr.SeriesLines(colors=[c], names=[f"robot {i}"], widths=[1.5]), static=True)
        rr.log(series("omega", i), rr.SeriesLines(colors=[c], names=[f"robot {i}"], widths=[1.5]), static=True)
    rr.log(ERROR_MAX, rr.SeriesLines(colors=[style.MAX_ERROR], names=["max"], widths=[2.5]), static=True)
    if geom.settle_tol:
        rr.log(ERROR_TOLERANCE, rr.SeriesLines(colors=[style.TOLERANCE], names=[f"tolerance {geom.settle_tol:g} m"],
                                                        widths=[1.0]), static=True)
        if leader_path is not None:  # a replay knows the run's end; a live view draws it frame by frame
            rr.send_columns(ERROR_TOLERANCE, indexes=[rr.TimeColumn(TIMELINE, duration=[0.0, geom.duration])],
                            columns=rr.Scalars.columns(scalars=np.full(2, math.log10(geom.settle_tol))))
    config = rr.StateConfiguration(values=["up", "down"], colors=[style.STATE_UP, style.STATE_DOWN])
    for lane in link_lanes(geom):
        rr.log(lane, config, static=True)


def log_grid(region: tuple[float, float, float, float], visible_span: float) -> None:
    """A metric grid over ``region`` (x0, y0, x1, y1) with about eight lines across the visible span,
    and the world axes through the origin."""
    x0, y0, x1, y1 = region
    step = style.nice_step(visible_span, GRID_LINES)
    xs = np.arange(math.floor(x0 / step), math.ceil(x1 / step) + 1) * step
    ys = np.arange(math.floor(y0 / step), math.ceil(y1 / step) + 1) * step
    lo_x, hi_x, lo_y, hi_y = float(xs[0]), float(xs[-1]), float(ys[0]), float(ys[-1])
    lines = [np.array([[x, lo_y], [x, hi_y]]) for x in xs.tolist()] + [np.array([[lo_x, y], [hi_x, y]]) for y in ys.tolist()]
    rr.log(GRID, rr.LineStrips2D(lines, colors=[style.GRID], radii=rr.Radius.ui_points(0.7), draw_order=DRAW["grid"]), static=True)
    axes = [np.array([[lo_x, 0.0], [hi_x, 0.0]]), np.array([[0.0, lo_y], [0.0, hi_y]])]
    rr.log(AXES, rr.LineStrips2D(axes, colors=[style.AXIS], radii=rr.Radius.ui_points(1.2), draw_order=DRAW["grid"] + 0.5),
           static=True)
    ticks = [(x, 0.0, f"{x:g} m") for x in xs.tolist() if x != 0.0] + [(0.0, y, f"{y:g} m") for y in ys.tolist() if y != 0.0]
    rr.log(AXIS_TICKS, rr.Points2D([(x, y) for x, y, _ in ticks], radii=rr.Radius.ui_points(1.5), colors=[style.AXIS],
                                           labels=[t for _, _, t in ticks], show_labels=True, draw_order=DRAW["grid"] + 0.5), static=True)
