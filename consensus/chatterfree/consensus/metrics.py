"""Metrics of a run: formation error, settling time, chattering, peaks, no-slip residual."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from .kinematics import no_slip_residual


class Disc(Protocol):
    """A round obstacle (scenario.Obstacle): centre in the world frame and radius."""

    @property
    def center(self) -> tuple[float, float]: ...

    @property
    def radius(self) -> float: ...


def formation_errors(poses: np.ndarray, leader: np.ndarray, offsets: ArrayLike) -> np.ndarray:
    """(K+1, N) distance of each robot from leader + its offset (world frame); the limit of eq. (28)
    says it goes to 0 (for offsets that sum to zero)."""
    off = np.asarray(offsets, dtype=np.float64)
    d = poses[:, :, :2] - leader[:, None, :2] - off[None, :, :]
    err: np.ndarray = np.hypot(d[..., 0], d[..., 1])
    return err


def settling_time(err: np.ndarray, dt: float, tol: float) -> float | None:
    """First time after which the worst error stays below tol to the end (eq. 5 with a tolerance), or None."""
    worst = err.max(axis=1) if err.ndim == 2 else err
    if worst.size == 0 or not np.isfinite(worst).all():
        return None  # nothing known, or a pose missing: never claim it settled
    above = np.nonzero(worst >= tol)[0]
    if above.size == 0:
        return 0.0
    last = int(above[-1])
    if last == worst.size - 1:
        return None
    return (last + 1) * dt


def steady_window(ticks: int, fraction: float) -> slice:
    """The last `fraction` of the ticks (at least two samples)."""
    start = min(max(0, ticks - max(2, int(round(ticks * fraction)))), max(0, ticks - 2))
    return slice(start, ticks)


def total_variation_per_s(signal: np.ndarray, dt: float) -> np.ndarray:
    """Sum |x_{k+1} - x_k| over the samples, divided by their duration; per column (NaN with
    fewer than two samples: no variation can be measured)."""
    if signal.shape[0] < 2:
        return np.full(signal.shape[1:], np.nan)
    tv: np.ndarray = np.abs(np.diff(signal, axis=0)).sum(axis=0) / ((signal.shape[0] - 1) * dt)
    return tv


def high_frequency_share(signal: np.ndarray, fraction_of_nyquist: float = 0.2) -> np.ndarray:
    """Share of spectral power (mean removed) above fraction x Nyquist, per column (NaN where the
    column is flat or has fewer than two samples: a share of no power is not a number)."""
    if signal.shape[0] < 2:
        return np.full(signal.shape[1:], np.nan)
    with np.errstate(over="ignore", invalid="ignore"):  # a diverged run's inputs give inf or nan, not a warning
        x = signal - signal.mean(axis=0, keepdims=True)
        spec = np.abs(np.fft.rfft(x, axis=0)) ** 2
        freqs = np.fft.rfftfreq(x.shape[0])  # in cycles per sample; Nyquist = 0.5
        total = spec[1:].sum(axis=0)
        high = spec[freqs > 0.5 * fraction_of_nyquist].sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(total > 0, high / np.where(total > 0, total, 1.0), np.nan)
    return share


def finite_or_none(x: float) -> float | None:
    """A JSON-safe number: None where the value is not known (NaN) or not finite."""
    v = float(x)
    return v if math.isfinite(v) else None


def _worst(column: np.ndarray, known: bool) -> float | None:
    """The largest value of a per-robot metric over the robots that have one (NaN: none), or
    None when the window is not ``known`` (a NaN or infinite input) or no robot has one."""
    if not known or column.size == 0 or np.isnan(column).all():
        return None
    return finite_or_none(np.nanmax(column))


def chattering(applied: np.ndarray, dt: float, fraction: float) -> dict[str, Any]:
    """TV/s and high-frequency share of v and omega over the steady-state window, worst robot.

    None where the window cannot give the number: fewer than two ticks (no TV/s), a flat input
    (no high-frequency share of zero power), a run without ticks (no window)."""
    win = applied[steady_window(applied.shape[0], fraction)]
    tv = total_variation_per_s(win, dt)  # (N, 2)
    hf = high_frequency_share(win)
    known = bool(np.isfinite(win).all())  # a diverged input makes the worst robot unknown
    return {
        "tv_per_s": {"v": _worst(tv[:, 0], known), "omega": _worst(tv[:, 1], known)},
        "tv_per_s_per_robot": {"v": [finite_or_none(x) for x in tv[:, 0]], "omega": [finite_or_none(x) for x in tv[:, 1]]},
        "hf_power_share": {"v": _worst(hf[:, 0], known), "omega": _worst(hf[:, 1], known)},
        "steady_window_s": ([float((applied.shape[0] - win.shape[0]) * dt), float(applied.shape[0] * dt)]
                            if applied.shape[0] else None),
    }


def peaks(applied: np.ndarray) -> dict[str, float | None]:
    """Largest |v| and |omega| applied (None for a run without ticks)."""
    if applied.shape[0] == 0:
        return {"max_abs_v": None, "max_abs_omega": None}
    return {"max_abs_v": float(np.abs(applied[:, :, 0]).max()), "max_abs_omega": float(np.abs(applied[:, :, 1]).max())}


def min_pairwise_distance(poses: np.ndarray) -> float | None:
    n = poses.shape[1]
    if n < 2 or not np.isfinite(poses).all():
        return None
    xy = poses[:, :, :2]
    best = np.inf
    for i in range(n):
        d = np.hypot(*(xy[:, i + 1 :, :] - xy[:, i : i + 1, :]).transpose(2, 0, 1))
        if d.size:
            best = min(best, float(d.min()))
    return best


def min_obstacle_clearance(poses: np.ndarray, obstacles: Sequence[Disc]) -> float | None:
    """Smallest distance from any robot centre to any obstacle surface (negative = inside)."""
    if not obstacles or not np.isfinite(poses).all():
        return None
    best = np.inf
    for o in obstacles:
        d = np.hypot(poses[:, :, 0] - o.center[0], poses[:, :, 1] - o.center[1]) - o.radius
        best = min(best, float(d.min()))
    return best


__all__ = [
    "formation_errors",
    "settling_time",
    "steady_window",
    "total_variation_per_s",
    "high_frequency_share",
    "chattering",
    "peaks",
    "min_pairwise_distance",
    "min_obstacle_clearance",
    "no_slip_residual",
]
