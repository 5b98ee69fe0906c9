"""An artificial-potential-field leader (paper section 5: "uses an artificial potential field").

Attractive potential toward the goal, repulsive near each circular obstacle inside an
influence distance rho0 of its surface (Khatib's form):

    F = k_att (g - p) / max(1, |g - p|)  +  sum_o k_rep (1/d - 1/rho0) / d^2 * n_o   (d < rho0)

with d the distance to the obstacle surface and n_o the unit vector away from it. The
leader is a unicycle: it turns toward F with omega = clip(k_h * wrap(angle(F) - theta))
and drives with v = v_max * tanh(|g - p|) * max(0, cos(heading error)), so (v0, omega0)
stay bounded and the path is consistent with eq. (1). It stops within goal_tol of the goal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .kinematics import step_unicycles


@dataclass(frozen=True)
class ApfParams:
    start: tuple[float, float, float]
    goal: tuple[float, float]
    obstacles: tuple[tuple[tuple[float, float], float], ...]
    v_max: float = 1.0
    omega_max: float = 1.0
    k_att: float = 1.0
    k_rep: float = 2.0
    influence: float = 2.0
    goal_tol: float = 0.05
    heading_gain: float = 2.0


def apf_force(p: tuple[float, float], prm: ApfParams) -> tuple[float, float]:
    gx, gy = prm.goal[0] - p[0], prm.goal[1] - p[1]
    dist = math.hypot(gx, gy)
    scale = prm.k_att / max(1.0, dist)
    fx, fy = scale * gx, scale * gy
    for (cx, cy), rad in prm.obstacles:
        dx, dy = p[0] - cx, p[1] - cy
        dc = math.hypot(dx, dy)
        d = max(dc - rad, 1e-3)
        if d < prm.influence and dc > 0:
            mag = prm.k_rep * (1.0 / d - 1.0 / prm.influence) / (d * d)
            fx += mag * dx / dc
            fy += mag * dy / dc
    return fx, fy


def apf_command(pose, prm: ApfParams) -> tuple[float, float]:
    x, y, th = pose
    dist = math.hypot(prm.goal[0] - x, prm.goal[1] - y)
    if dist < prm.goal_tol:
        return 0.0, 0.0
    fx, fy = apf_force((x, y), prm)
    err = (math.atan2(fy, fx) - th + math.pi) % (2 * math.pi) - math.pi
    omega = max(-prm.omega_max, min(prm.omega_max, prm.heading_gain * err))
    v = prm.v_max * math.tanh(dist) * max(0.0, math.cos(err))
    return v, omega


def apf_trajectory(prm: ApfParams, dt: float, ticks: int) -> np.ndarray:
    out = np.empty((ticks + 1, 5))
    pose = np.array([prm.start], dtype=np.float64)
    arrived = False
    for k in range(ticks + 1):
        p = tuple(float(c) for c in pose[0])
        v, w = (0.0, 0.0) if arrived else apf_command(p, prm)
        if v == 0.0 and w == 0.0 and math.hypot(prm.goal[0] - p[0], prm.goal[1] - p[1]) < prm.goal_tol:
            arrived = True
        out[k, :3] = pose[0]
        out[k, 3] = v
        out[k, 4] = w
        if k < ticks:
            pose = step_unicycles(pose, np.array([[v, w]]), dt)
    return out
