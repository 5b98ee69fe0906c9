"""The parts of a scenario (robots, obstacles, leader, law, analysis), its size limits and its error.

:class:`~chatterfree.consensus.scenario.Scenario` holds them; :mod:`.scenarioparse` makes them
from TOML tables.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from .laws import Law, LawError, make_law
from .userlaw import UserLawSpec

LEADER_KINDS = ("circle", "figure8", "waypoints", "straight", "apf")
USER_LAW = "python"  # [law] kind of a user class (consensus/userlaw.py)
USER_DISCRETISATIONS = ("explicit", "implicit-network")  # what a user law's phi alone supports

# Size limits of a scenario. Every number must be finite and at most MAX_MAGNITUDE in size (a
# million metres, seconds or gain units is far beyond any robot); the trace of a run holds
# about 56 bytes per robot and tick, so MAX_ROBOT_TICKS keeps it below about 300 MB.
MAX_TEXT_BYTES = 1 << 20
MAX_MAGNITUDE = 1e6
MAX_ROBOTS = 4096
MAX_TICKS = 2_000_000
MAX_ROBOT_TICKS = 5_000_000
MAX_EDGES = 65536


class ScenarioError(ValueError):
    """A scenario that cannot be run; the message names source, key and expectation."""


@dataclass(frozen=True)
class Robot:
    id: int
    pose: tuple[float, float, float]
    offset: tuple[float, float]
    pin: float


@dataclass(frozen=True)
class Obstacle:
    center: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class LeaderSpec:
    kind: str
    params: tuple[tuple[str, Any], ...]  # sorted (key, value) pairs, values as loaded

    def get(self, key: str, default: Any = None) -> Any:
        return dict(self.params).get(key, default)


@dataclass(frozen=True)
class LawSpec:
    kind: str
    discretisation: str
    gamma: float
    p: float
    q: float
    u1: tuple[float, float]  # (alpha, beta) for channel 1 (u1: omega / x)
    u2: tuple[float, float]  # (alpha, beta) for channel 2 (u2: xi2' / y)
    user: UserLawSpec | None = None  # kind = "python": the loaded user class and its params

    @property
    def builtin(self) -> bool:
        """A law of ``laws.LAWS`` (gains, exponents and the paper's bounds apply)."""
        return self.user is None

    def laws(self) -> tuple[Law, Law]:
        if self.user is not None:
            raise LawError(f"a python law ({self.user.entry}) has no built-in channel laws")
        return (
            make_law(self.kind, *self.u1, gamma=self.gamma, p=self.p, q=self.q),
            make_law(self.kind, *self.u2, gamma=self.gamma, p=self.p, q=self.q),
        )


@dataclass(frozen=True)
class Analysis:
    settle_tol: float = 0.05
    steady_fraction: float = 1.0 / 3.0
    rho: float = 0.0
    paper_k: float = 1.0
    target_settle: float = 7.0
    # Peak inputs beyond these are warned about (summary "warnings"): 10 m/s is faster than
    # almost any wheeled mobile robot, 2*pi rad/s is a full turn every second.
    v_plausible: float = 10.0
    omega_plausible: float = 2.0 * math.pi
