"""The built-in plant: the world integrates every unicycle itself (the plant seam, :class:`Plant`,
is ``chatterfree.runtime.plant``; another plant, robots in the loop, lives with its role)."""

from __future__ import annotations

import numpy as np

from chatterfree.consensus.kinematics import step_unicycles
from chatterfree.runtime.plant import Plant

__all__ = ["Plant", "Integrator"]


class Integrator(Plant):
    """The built-in plant: the exact zero-order-hold step of eq. (1) for every robot."""

    def __init__(self, poses: np.ndarray, dt: float) -> None:
        self.current = np.asarray(poses, dtype=np.float64)
        self.dt = dt

    def poses(self, k: int) -> np.ndarray:
        return self.current

    def apply(self, k: int, applied: np.ndarray) -> None:
        self.current = step_unicycles(self.current, applied, self.dt)
