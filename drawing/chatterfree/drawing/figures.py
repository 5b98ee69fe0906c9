"""The paper's figures from a Trace (matplotlib, Agg backend, no display needed).

formation.png -- trajectories of robots and leader, formation polygon at ~6 instants, obstacles;
inputs.png    -- applied v and omega of every robot over time;
error.png     -- formation error (max and per robot, log scale), tolerance, settling time, bound.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from chatterfree.consensus.metrics import formation_errors  # noqa: E402

DPI = 150


def normalize_obstacles(obstacles: Iterable[Any]) -> np.ndarray:
    """Obstacles as an (M, 3) array of circles [x, y, r]."""
    return np.asarray([(float(o[0]), float(o[1]), float(o[2])) for o in (obstacles or ())], dtype=np.float64).reshape(-1, 3)


def _colors(n: int):
    cmap = plt.get_cmap("tab10" if n <= 10 else "viridis")
    return [cmap(i if n <= 10 else i / max(1, n - 1)) for i in range(n)]


def plot_formation(trace, offsets, edges=(), *, obstacles=(), instants: int = 6, path: Path) -> Path:
    poses = np.asarray(trace.poses, dtype=np.float64)
    leader = np.asarray(trace.leader, dtype=np.float64)
    n = trace.robots
    cols = _colors(n)
    fig, ax = plt.subplots(figsize=(7, 6))
    for x, y, r in normalize_obstacles(obstacles):
        ax.add_patch(Circle((x, y), r, facecolor="0.75", edgecolor="0.4", zorder=1))
    ax.plot(leader[:, 0], leader[:, 1], "k--", lw=1.2, label="leader", zorder=2)
    for i in range(n):
        ax.plot(poses[:, i, 0], poses[:, i, 1], color=cols[i], lw=1.0, label=f"robot {i + 1}" if n <= 10 else None, zorder=2)
    ks = np.unique(np.linspace(0, trace.ticks, instants).round().astype(int))
    for j, k in enumerate(ks):
        xy = poses[k, :, :2]
        poly = np.vstack([xy, xy[:1]])
        alpha = 0.35 + 0.65 * j / max(1, len(ks) - 1)
        ax.plot(poly[:, 0], poly[:, 1], "-", color="tab:gray", lw=1.0, alpha=alpha, zorder=3)
        ax.scatter(xy[:, 0], xy[:, 1], c=cols, s=18, zorder=4)
        ax.quiver(
            xy[:, 0], xy[:, 1], np.cos(poses[k, :, 2]), np.sin(poses[k, :, 2]),
            color=cols, angles="xy", scale_units="inches", scale=4, width=0.004, zorder=4,
        )
        ax.plot(leader[k, 0], leader[k, 1], "k^", ms=6, zorder=4)
        ax.annotate(f"t={k * trace.dt:.1f} s", (xy[:, 0].max(), xy[:, 1].max()), fontsize=7, color="0.3")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("Trajectories and formation")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_inputs(trace, *, path: Path) -> Path:
    applied = np.asarray(trace.applied, dtype=np.float64)
    n = trace.robots
    t = np.arange(trace.ticks) * trace.dt
    cols = _colors(n)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    for i in range(n):
        lab = f"robot {i + 1}" if n <= 10 else None
        a1.step(t, applied[:, i, 0], where="post", color=cols[i], lw=0.9, label=lab)
        a2.step(t, applied[:, i, 1], where="post", color=cols[i], lw=0.9, label=lab)
    a1.set_ylabel("v [m/s]")
    a2.set_ylabel(r"$\omega$ [rad/s]")
    a2.set_xlabel("time [s]")
    a1.set_title("Applied control inputs")
    for a in (a1, a2):
        a.grid(True, alpha=0.3)
    if n <= 10:
        a1.legend(fontsize=7, ncol=min(n, 5), loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_error(trace, offsets, *, settling_time=None, bound_time=None, tol=0.05, path: Path) -> Path:
    err = formation_errors(np.asarray(trace.poses, dtype=np.float64), np.asarray(trace.leader, dtype=np.float64), offsets)
    n = trace.robots
    t = trace.times
    cols = _colors(n)
    floor = 1e-6
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for i in range(n):
        ax.semilogy(t, np.maximum(err[:, i], floor), color=cols[i], lw=0.8, alpha=0.7, label=f"robot {i + 1}" if n <= 10 else None)
    ax.semilogy(t, np.maximum(np.nanmax(err, axis=1), floor), "k", lw=1.8, label="max")
    ax.axhline(tol, color="tab:red", ls=":", lw=1.2, label=f"tolerance {tol:g} m")
    if settling_time is not None:
        ax.axvline(settling_time, color="tab:green", ls="--", lw=1.2, label=f"settling {settling_time:.2f} s")
    if bound_time is not None:
        ax.axvline(bound_time, color="tab:purple", ls="-.", lw=1.2, label=f"bound {bound_time:.2f} s")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("formation error [m]")
    ax.set_title("Formation error")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def write_figures(
    trace,
    offsets,
    edges: Sequence[tuple[int, int]],
    out_dir,
    *,
    obstacles: Iterable[Any] = (),
    settling_time: float | None = None,
    bound_time: float | None = None,
    tol: float = 0.05,
) -> list[Path]:
    """Write formation.png, inputs.png and error.png to ``out_dir``; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    offsets = np.asarray(offsets, dtype=np.float64).reshape(trace.robots, 2)
    return [
        plot_formation(trace, offsets, edges, obstacles=obstacles, path=out / "formation.png"),
        plot_inputs(trace, path=out / "inputs.png"),
        plot_error(trace, offsets, settling_time=settling_time, bound_time=bound_time, tol=tol, path=out / "error.png"),
    ]


def plot_safety(trace, *, obstacles=(), path: Path) -> Path:
    """safety.png: the smallest distance between any two robots, and from any robot to any
    obstacle surface, over time (the summary's min_robot_distance / min_obstacle_clearance)."""
    poses = np.asarray(trace.poses, dtype=np.float64)
    t = np.arange(poses.shape[0]) * trace.dt
    n = poses.shape[1]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    if n >= 2:
        xy = poses[:, :, :2]
        d = np.hypot(*(xy[:, :, None, :] - xy[:, None, :, :]).transpose(3, 0, 1, 2))
        iu = np.triu_indices(n, 1)
        ax.plot(t, d[:, iu[0], iu[1]].min(axis=1), label="min distance between robots")
    obs = normalize_obstacles(obstacles)
    if len(obs):
        clear = np.min([np.hypot(poses[:, :, 0] - x, poses[:, :, 1] - y) - r for x, y, r in obs], axis=0).min(axis=1)
        ax.plot(t, clear, label="min clearance to an obstacle")
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("distance [m]")
    ax.set_title("Safety")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def write_run_figures(sc: Any, trace: Any, summary: dict, out: Path) -> list[Path]:
    """formation.png, inputs.png, error.png and safety.png of a run into ``out``."""
    bound = (summary.get("settling_bound") or {}).get("consensus")
    obstacles = [(o.center[0], o.center[1], o.radius) for o in sc.obstacles]
    safety = plot_safety(trace, obstacles=obstacles, path=out / "safety.png")
    return [safety] + write_figures(trace, sc.offsets, sc.edge_list, out, obstacles=obstacles,
                                    settling_time=summary.get("settling_time"), bound_time=bound, tol=sc.analysis.settle_tol)
