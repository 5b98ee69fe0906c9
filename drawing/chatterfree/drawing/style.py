"""One look for every view of a run: a colour per robot, and the scene's geometry.

The same robot has the same colour in the Rerun replay, the live view, the Foxglove
channels and the time series, so a user can follow robot 3 from the scene to its
plot. The palette is bright enough to read on a dark background (Rerun's and Foxglove's
default theme).
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["RGBA", "robot_color", "robot_colors", "LEADER", "LINK_UP", "LINK_DOWN", "OBSTACLE", "OBSTACLE_EDGE", "GRID",
           "AXIS", "SLOT", "TEXT", "MAX_ERROR", "TOLERANCE", "STATE_UP", "STATE_DOWN", "SceneGeometry", "nice_step"]

RGBA = tuple[int, int, int, int]

# Ten distinct hues, lightened for a dark background (blue, orange, green, red, violet,
# yellow, cyan, pink, lime, sand); robots beyond ten get evenly spread hues.
_PALETTE: tuple[RGBA, ...] = (
    (77, 171, 247, 255), (255, 146, 43, 255), (81, 207, 102, 255), (255, 107, 107, 255), (204, 93, 232, 255),
    (255, 212, 59, 255), (34, 204, 220, 255), (247, 131, 172, 255), (169, 227, 75, 255), (216, 180, 140, 255),
)
LEADER: RGBA = (240, 240, 240, 255)
LINK_UP: RGBA = (205, 205, 215, 210)
LINK_DOWN: RGBA = (235, 80, 80, 220)
OBSTACLE: RGBA = (130, 130, 145, 150)
OBSTACLE_EDGE: RGBA = (190, 190, 205, 255)
GRID: RGBA = (90, 90, 100, 110)
AXIS: RGBA = (150, 150, 165, 200)
SLOT: RGBA = (150, 150, 160, 90)
TEXT: RGBA = (200, 200, 210, 255)
MAX_ERROR: RGBA = (245, 245, 245, 255)
TOLERANCE: RGBA = (160, 160, 160, 200)
STATE_UP: RGBA = (81, 207, 102, 255)
STATE_DOWN: RGBA = (235, 80, 80, 255)


def robot_color(i: int, n: int) -> RGBA:
    """The colour of robot ``i`` (1-based) of ``n``."""
    if n <= len(_PALETTE):
        return _PALETTE[(i - 1) % len(_PALETTE)]
    r, g, b = colorsys.hls_to_rgb(((i - 1) * 0.618033988749895) % 1.0, 0.65, 0.8)
    return (int(round(255 * r)), int(round(255 * g)), int(round(255 * b)), 255)


def robot_colors(n: int) -> list[RGBA]:
    return [robot_color(i, n) for i in range(1, n + 1)]


def nice_step(span: float, lines: int = 8) -> float:
    """A round grid spacing (1, 2 or 5 times a power of ten) giving about ``lines`` lines over ``span``."""
    raw = max(span, 1e-9) / max(lines, 1)
    exp = math.floor(math.log10(raw))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * 10**exp >= raw:
            return m * 10**exp
    return 10.0 ** (exp + 1)


@dataclass(frozen=True)
class SceneGeometry:
    """What the views need to know of a run besides its trajectory.

    ``offsets`` (N, 2) desired offsets from the leader; ``edges`` the union edge list (1-based
    ids, in the order of ``edge_up`` columns); ``pinned`` the robots that are ever linked to the
    leader; ``obstacles`` (M, 3) circles [x, y, r].
    """

    robots: int
    dt: float
    duration: float
    offsets: np.ndarray
    edges: tuple[tuple[int, int], ...]
    pinned: tuple[int, ...]
    obstacles: np.ndarray
    settle_tol: float | None = None

    @classmethod
    def of(cls, robots: int, dt: float, duration: float, offsets: Any, edges: Iterable[Sequence[int]] = (),
           obstacles: Iterable[Sequence[float]] = (), pinned: Iterable[int] | None = None,
           settle_tol: float | None = None) -> SceneGeometry:
        obs = np.asarray([(float(o[0]), float(o[1]), float(o[2])) for o in obstacles], dtype=np.float64).reshape(-1, 3)
        return cls(robots=int(robots), dt=float(dt), duration=float(duration),
                   offsets=np.asarray(offsets, dtype=np.float64).reshape(int(robots), 2),
                   edges=tuple((int(e[0]), int(e[1])) for e in edges),
                   pinned=tuple(range(1, int(robots) + 1)) if pinned is None else tuple(sorted(int(i) for i in pinned)),
                   obstacles=obs, settle_tol=settle_tol)

    @classmethod
    def from_scenario(cls, sc: Any) -> SceneGeometry:
        return cls.of(sc.n, sc.dt, sc.duration, sc.offsets, sc.edge_list,
                      [(o.center[0], o.center[1], o.radius) for o in sc.obstacles],
                      pinned=[i for i in range(1, sc.n + 1) if sc.ever_pinned(i)], settle_tol=sc.analysis.settle_tol)

    @property
    def scale(self) -> float:
        """A characteristic length of the formation [m]: its largest offset from the leader, or the
        largest distance between two offsets; 1 m for a formation of points."""
        off = self.offsets
        spread = float(np.max(np.hypot(off[:, 0] - off[:, 0, None], off[:, 1] - off[:, 1, None]))) if len(off) else 0.0
        reach = float(np.max(np.hypot(off[:, 0], off[:, 1]))) if len(off) else 0.0
        return max(reach, 0.5 * spread) or 1.0

    @property
    def formation_center(self) -> np.ndarray:
        """Mean offset: where the formation's centre sits relative to the leader."""
        return self.offsets.mean(axis=0) if len(self.offsets) else np.zeros(2)

    def slot_order(self) -> list[int]:
        """Robot indices (0-based) in angular order around the formation centre: the outline of
        the desired formation, whatever the robots' numbering."""
        c = self.formation_center
        ang = np.arctan2(self.offsets[:, 1] - c[1], self.offsets[:, 0] - c[0])
        return [int(i) for i in np.argsort(ang, kind="stable")]
