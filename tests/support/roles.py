"""Test doubles for driving a role without Zenoh: a clock the test moves, an outbox that keeps
what the role sent, and a plant the test scripts."""

from __future__ import annotations

from chatterfree.transport import wire
from chatterfree.world.plant import Plant


class Clock:
    """``time.monotonic`` stand-in: the role reads ``t``, the test sets it."""

    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class Outbox:
    """Keeps every (key, message) a role sends, in order."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, wire.Message]] = []

    def send(self, key: str, msg: wire.Message) -> None:
        self.sent.append((key, msg))

    def of(self, cls: type) -> list:
        return [m for _k, m in self.sent if isinstance(m, cls)]

    def events(self, type_: str) -> list[wire.Event]:
        return [m for m in self.of(wire.Event) if m.type == type_]


class ScriptedPlant(Plant):
    """A plant the test scripts, without Zenoh: robot i's odometry is a JSON ``[x, y, theta]``
    on ``robots/<i>/odom`` (a key outside the run), its pose is the newest one, and a robot
    whose odometry is older than ``stale_after`` s cannot be driven (``odometry_stale``)."""

    KEY = "robots/*/odom"

    def __init__(self, n: int, now: Clock, stale_after: float = 1.0) -> None:
        self.n, self.now, self.stale_after = n, now, stale_after
        self.odom: dict[int, tuple[tuple[float, float, float], float]] = {}
        self.applied: list[tuple[int, list[list[float]]]] = []
        self.stopped: list[str] = []

    def subscriptions(self) -> list:
        from chatterfree.runtime.role import Sub

        return [Sub(self.KEY, "plant.odom", "ring", capacity=64)]

    def take(self, item) -> str | None:
        import json

        try:
            i = int(item.key.split("/")[1])
            x, y, th = (float(v) for v in json.loads(item.payload))
        except (ValueError, TypeError, IndexError):
            return "bad_odometry"
        if not 1 <= i <= self.n:
            return "unknown_robot"
        self.odom[i] = ((x, y, th), self.now())
        return None

    def missing(self) -> list[str]:
        return [f"odometry of robot {i}" for i in range(1, self.n + 1) if i not in self.odom]

    def poses(self, k: int):
        import numpy as np

        return np.array([self.odom[i][0] for i in range(1, self.n + 1)], dtype=np.float64)

    def apply(self, k: int, applied) -> None:
        self.applied.append((k, applied.tolist()))

    def faults(self) -> dict[int, str]:
        return {i: "odometry_stale" for i, (_pose, t) in self.odom.items() if self.now() - t > self.stale_after}

    def report(self) -> dict[str, object]:
        return {"pose_age_s": {str(i): self.now() - t for i, (_pose, t) in sorted(self.odom.items())}}

    def stop(self, reason: str) -> None:
        self.stopped.append(reason)
