"""Zenoh key expressions of one run: everything lives under ``chatterfree/<run_id>/``."""

from __future__ import annotations

import re

__all__ = [
    "ROOT", "validate_run_id", "prefix", "clock", "state", "leader", "control", "share",
    "event", "inject", "done", "report", "scenario", "alive", "all_keys", "strip_prefix",
]

ROOT = "chatterfree"
_RUN_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")
_ROLE = re.compile(r"[A-Za-z0-9_-]{1,32}")


def validate_run_id(run_id: str) -> str:
    """Return ``run_id`` if it matches ``[A-Za-z0-9_-]{1,64}``, else raise ValueError."""
    if not isinstance(run_id, str) or _RUN_ID.fullmatch(run_id) is None:
        raise ValueError(f"invalid run_id {run_id!r}: must match [A-Za-z0-9_-]{{1,64}}")
    return run_id


def _robot(i: int) -> int:
    if isinstance(i, bool) or not isinstance(i, int) or i < 1:
        raise ValueError(f"invalid robot id {i!r}: must be an int >= 1")
    return i


def _role_id(role: str, id: int) -> str:
    if not isinstance(role, str) or _ROLE.fullmatch(role) is None:
        raise ValueError(f"invalid role {role!r}: must match [A-Za-z0-9_-]{{1,32}}")
    if isinstance(id, bool) or not isinstance(id, int) or id < 0:
        raise ValueError(f"invalid id {id!r}: must be an int >= 0")
    return f"{role}/{id}"


def prefix(run_id: str) -> str:
    """``chatterfree/<run_id>`` (no trailing slash)."""
    return f"{ROOT}/{validate_run_id(run_id)}"


def clock(run: str) -> str:
    """World clock/tick announcements."""
    return f"{prefix(run)}/clock"


def state(run: str, i: int) -> str:
    """Pose of robot ``i`` published by the world."""
    return f"{prefix(run)}/state/{_robot(i)}"


def leader(run: str) -> str:
    """Virtual leader reference."""
    return f"{prefix(run)}/leader"


def feedforward(run: str) -> str:
    """The leader's velocity u_0, broadcast to every follower."""
    return f"{prefix(run)}/feedforward"


def applied(run: str) -> str:
    """What the world integrated over each tick."""
    return f"{prefix(run)}/applied"


def control(run: str, i: int) -> str:
    """Control input of robot ``i`` published by its follower."""
    return f"{prefix(run)}/control/{_robot(i)}"


def share(run: str, i: int) -> str:
    """Feed-forward estimate shared by follower ``i`` with its neighbours."""
    return f"{prefix(run)}/share/{_robot(i)}"


def event(run: str) -> str:
    """Events emitted by the world."""
    return f"{prefix(run)}/event"


def inject(run: str) -> str:
    """Fault injection commands."""
    return f"{prefix(run)}/inject"


def done(run: str) -> str:
    """End-of-run announcement."""
    return f"{prefix(run)}/done"


def report(run: str, role: str, id: int) -> str:
    """End-of-run report of one process, e.g. ``.../report/follower/3``."""
    return f"{prefix(run)}/report/{_role_id(role, id)}"


def scenario(run: str) -> str:
    """Queryable serving the scenario."""
    return f"{prefix(run)}/scenario"


def alive(run: str, role: str, id: int) -> str:
    """Liveliness token key, e.g. ``.../alive/follower/3`` or ``.../alive/world/0``."""
    return f"{prefix(run)}/alive/{_role_id(role, id)}"


def all_keys(run: str) -> str:
    """Wildcard over the whole run: ``chatterfree/<run>/**``."""
    return f"{prefix(run)}/**"


def strip_prefix(run: str, key: str) -> str:
    """``chatterfree/<run>/state/3`` -> ``state/3``; ValueError if ``key`` is not in the run."""
    head = prefix(run) + "/"
    if not key.startswith(head) or len(key) == len(head):
        raise ValueError(f"key {key!r} is not under {head!r}")
    return key[len(head):]
