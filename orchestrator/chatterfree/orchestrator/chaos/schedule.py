"""A chaos run's fault schedule: drawn from a seed, a pure function of (seed, scenario size, duration, rate, deadline).

Every schedule holds at least one fault of each kind the issue names (:data:`REQUIRED`), then
more drawn at random until it holds ``rate`` faults per minute of sim time. Faults start in
the first :data:`WINDOW` of the run (sim time), so the formation has the rest to converge.
Actions run one after the other; ``at_tick`` is the earliest tick an action may start at.

Stops of a follower are either clearly below the tick deadline (at most half of it: the run
must not mark the robot dead) or clearly above it (at least the deadline plus
:data:`ABOVE_MARGIN_S`: the robot must be marked dead and rejoin after SIGCONT); no stop falls
in between, where a loaded machine decides. Stops of the leader, the recorder or the world
last 0.2 to 3 s and must mark nobody dead whatever their length.
"""

from __future__ import annotations

import math
import random
from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["Action", "make_schedule", "schedule_to_json", "schedule_from_json", "expectation", "WINDOW", "MAX_RATE"]

WINDOW = (0.05, 0.35)  # faults start between these fractions of the run's sim time
MIN_STOP_S, MAX_STOP_S = 0.2, 3.0
ABOVE_MARGIN_S = 0.5
MAX_RATE = 60.0  # faults per minute of sim time
KINDS = ("kill", "stop", "drop", "isolate", "duplicate", "malformed")
MALFORMED_KEYS = ("clock", "applied", "state")  # keys only the world publishes: each sample is an intrusion with its tick


@dataclass(frozen=True)
class Action:
    """One fault. ``kind``: kill (a follower, then a replacement after ``seconds``), stop
    (SIGSTOP ``role`` for ``seconds``, then SIGCONT), drop (link ``edge`` for ``seconds`` of sim
    time), isolate (``robot`` for ``seconds`` of sim time), duplicate (a second controller for
    ``robot``), malformed (``count`` malformed samples on ``key``)."""

    index: int
    at_tick: int
    kind: str
    role: str = "follower"
    robot: int | None = None
    edge: tuple[int, int] | None = None
    seconds: float = 0.0
    key: str | None = None
    count: int = 0


def _stop_seconds(rnd: random.Random, deadline: float, above: bool) -> float:
    if above:
        lo = min(deadline + ABOVE_MARGIN_S, MAX_STOP_S)
        return round(rnd.uniform(lo, max(lo, MAX_STOP_S)), 3)
    return round(rnd.uniform(MIN_STOP_S, max(MIN_STOP_S, min(deadline / 2, MAX_STOP_S))), 3)


def _action(rnd: random.Random, kind: str, role: str, robots: int, edges: list[tuple[int, int]], deadline: float,
            above: bool | None = None) -> dict[str, Any]:
    robot = rnd.randint(1, robots)
    if kind == "kill":
        return {"kind": kind, "robot": robot, "seconds": round(rnd.uniform(0.3, 2.0), 3)}
    if kind == "stop":
        if above is None and role == "follower":
            above = rnd.random() < 0.5
        seconds = round(rnd.uniform(MIN_STOP_S, MAX_STOP_S), 3) if above is None else _stop_seconds(rnd, deadline, above)
        return {"kind": kind, "role": role, "robot": robot if role == "follower" else None, "seconds": seconds}
    if kind == "drop":
        return {"kind": kind, "edge": edges[rnd.randrange(len(edges))], "seconds": round(rnd.uniform(1.0, 5.0), 3)}
    if kind == "isolate":
        return {"kind": kind, "robot": robot, "seconds": round(rnd.uniform(1.0, 5.0), 3)}
    if kind == "duplicate":
        return {"kind": kind, "robot": robot}
    key = MALFORMED_KEYS[rnd.randrange(len(MALFORMED_KEYS))]
    return {"kind": kind, "key": f"state/{robot}" if key == "state" else key, "count": rnd.randint(5, 50)}


def make_schedule(seed: int, *, robots: int, edges: list[tuple[int, int]], ticks: int, dt: float, rate: float,
                  deadline: float) -> list[Action]:
    """The schedule of seed ``seed``: the required faults and ``rate`` per minute in all, in tick order."""
    rnd = random.Random(seed)
    drafts = [
        _action(rnd, "kill", "follower", robots, edges, deadline),
        _action(rnd, "stop", "follower", robots, edges, deadline, above=False),
        _action(rnd, "stop", "follower", robots, edges, deadline, above=True),
        _action(rnd, "stop", "leader", robots, edges, deadline),
        _action(rnd, "stop", "record", robots, edges, deadline),
        _action(rnd, "stop", "world", robots, edges, deadline, above=True),  # the world away past its own deadline
        _action(rnd, "drop", "follower", robots, edges, deadline) if edges else _action(rnd, "isolate", "follower", robots, edges, deadline),
        _action(rnd, "isolate", "follower", robots, edges, deadline),
        _action(rnd, "duplicate", "follower", robots, edges, deadline),
        _action(rnd, "malformed", "follower", robots, edges, deadline),
    ]
    total = max(len(drafts), math.ceil(rate * ticks * dt / 60.0))
    while len(drafts) < total:
        kind = rnd.choice(KINDS if edges else tuple(k for k in KINDS if k != "drop"))
        role = rnd.choice(("follower", "follower", "follower", "leader", "record", "world")) if kind == "stop" else "follower"
        drafts.append(_action(rnd, kind, role, robots, edges, deadline))
    rnd.shuffle(drafts)
    lo, hi = int(WINDOW[0] * ticks), int(WINDOW[1] * ticks)
    starts = sorted(rnd.randint(lo, max(lo, hi)) for _ in drafts)
    return [Action(index=n, at_tick=k, **d) for n, (k, d) in enumerate(zip(starts, drafts))]


def expectation(a: Action, deadline: float) -> str:
    """What the run must record for an action: ``fault`` (a fault and, once back, an outage of
    its robot), ``inject`` (an inject event), ``intrusion`` (intrusion events on its key),
    ``refused`` (the duplicate exits 2; nothing recorded) or ``nothing``."""
    if a.kind == "kill" or (a.kind == "stop" and a.role == "follower" and a.seconds > deadline):
        return "fault"
    if a.kind in ("drop", "isolate"):
        return "inject"
    if a.kind == "malformed":
        return "intrusion"
    if a.kind == "duplicate":
        return "refused"
    return "nothing"


def schedule_to_json(actions: list[Action]) -> list[dict[str, Any]]:
    return [{k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(a).items()} for a in actions]


def schedule_from_json(rows: list[dict[str, Any]]) -> list[Action]:
    return [Action(**{**r, "edge": None if r.get("edge") is None else (int(r["edge"][0]), int(r["edge"][1]))}) for r in rows]
