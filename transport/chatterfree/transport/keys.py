"""Zenoh key expressions of one run, and the table of who publishes and reads each of them.

Everything of a run lives under ``chatterfree/<run_id>/``. :data:`KEY_TABLE` is the single
description of the run's keys: the message kind each carries, the role that publishes it,
and the roles that read it. The transport declares subscriptions from it, the access-control
rules of a secure run are derived from it, and ``docs/wire.md`` documents it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = [
    "ROOT", "ROLES", "PROCESS_ROLES", "TOKEN_ROLES", "ACCESS", "KeySpec", "KEY_TABLE", "validate_run_id", "prefix", "clock", "state", "leader",
    "control", "applied", "event", "inject", "done", "report", "scenario", "alive", "alive_prefix",
    "all_keys", "strip_prefix", "spec_of", "keys_published_by", "keys_read_by",
]

ROOT = "chatterfree"
_RUN_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")
_ROLE = re.compile(r"[A-Za-z0-9_-]{1,32}")
_ZID = re.compile(r"[0-9a-f]{1,32}")

#: Every role a process of a run can play. ``operator`` sends injections, ``viewer`` only reads,
#: ``ros2`` (the ROS 2 bridge) reads the world's per-tick keys and publishes on ROS 2 keys only.
ROLES = ("world", "leader", "follower", "record", "orchestrator", "operator", "viewer", "ros2")

#: The roles that run as role processes (:func:`chatterfree.runtime.process.run_process`): each
#: declares its own liveliness token and publishes its own report; these are what ``"any"`` means
#: as a publisher in :data:`KEY_TABLE`.
PROCESS_ROLES = ("world", "leader", "follower", "record")

#: Roles that declare their own liveliness token and publish nothing else of the run: the ROS 2
#: bridge and the live viewer. A world started with them (``world --await``) waits for their token
#: before tick 0; a world that is the router stays until they have left; no tick waits for them.
TOKEN_ROLES = ("ros2", "viewer")

#: How a key is used: ``sample`` (put and subscribe), ``queryable`` (the publisher serves a
#: queryable, the readers query it) or ``token`` (liveliness: the publisher declares a token,
#: the readers subscribe to and query tokens).
ACCESS = ("sample", "queryable", "token")

_EVERY_READER = ("follower", "leader", "record", "viewer", "orchestrator", "ros2")


@dataclass(frozen=True)
class KeySpec:
    """One key of a run: ``pattern`` below the run prefix, ``{i}`` standing for a robot id.

    A per-robot key published by ``follower`` belongs to robot i alone: follower i may put on
    ``control/i`` and no other. ``{role}/{id}`` keys published by ``any`` belong to one role
    process each (``report/follower/3`` is follower 3's). Every publisher also watches its own
    keys (to see an impostor), so it reads them too.
    """

    pattern: str
    kind: str  # message kind on this key ("" for liveliness tokens and the queryable)
    publisher: str  # the role that may put on it ("any": each of PROCESS_ROLES on its own key)
    readers: tuple[str, ...]
    what: str
    access: str = "sample"

    @property
    def per_robot(self) -> bool:
        return "{i}" in self.pattern


KEY_TABLE: tuple[KeySpec, ...] = (
    KeySpec("clock", "clock", "world", _EVERY_READER,
            "tick k: poses, link state, robots alive and the leader's reference in force during tick k"),
    KeySpec("applied", "applied", "world", ("record", "viewer", "ros2"), "what the world integrated over tick k"),
    KeySpec("event", "event", "world", ("record", "viewer", "orchestrator"), "topology changes, faults, rejoins, intrusions"),
    KeySpec("done", "done", "world", _EVERY_READER, "end of the run"),
    KeySpec("state/{i}", "state", "world", ("viewer",), "pose of robot i (published only while someone listens)"),
    KeySpec("control/{i}", "control", "follower", ("world", "viewer"), "robot i's control for tick k"),
    KeySpec("leader", "leader", "leader", ("world", "viewer"), "the virtual leader's reference for tick k"),
    KeySpec("inject", "inject", "operator", ("world", "record", "viewer"), "link-fault commands"),
    KeySpec("report/{role}/{id}", "report", "any", ("record", "orchestrator", "viewer"), "each process's end-of-run report"),
    KeySpec("scenario", "run_config", "orchestrator", ("world", "leader", "follower", "record", "viewer", "ros2"),
            "queryable: the run's scenario and settings", access="queryable"),
    KeySpec("alive/{role}/{id}/{zid}", "", "any", ("world", "leader", "follower", "record", "orchestrator", "viewer", "ros2"),
            "liveliness token of one process (its Zenoh session id last)", access="token"),
)


def validate_run_id(run_id: str) -> str:
    """Return ``run_id`` if it matches ``[A-Za-z0-9_-]{1,64}``, else raise ValueError."""
    if not isinstance(run_id, str) or _RUN_ID.fullmatch(run_id) is None:
        raise ValueError(f"invalid run_id {run_id!r}: must match [A-Za-z0-9_-]{{1,64}}")
    return run_id


def _robot(i: object) -> int:
    """``i`` if it is a robot id (an int >= 1); ValueError for anything else."""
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
    return f"{prefix(run)}/clock"


def applied(run: str) -> str:
    return f"{prefix(run)}/applied"


def event(run: str) -> str:
    return f"{prefix(run)}/event"


def done(run: str) -> str:
    return f"{prefix(run)}/done"


def state(run: str, i: int) -> str:
    return f"{prefix(run)}/state/{_robot(i)}"


def control(run: str, i: int | str) -> str:
    """``control/<i>``; ``i = "*"`` gives the key expression of every robot's control."""
    return f"{prefix(run)}/control/{'*' if i == '*' else _robot(i)}"


def leader(run: str) -> str:
    return f"{prefix(run)}/leader"


def inject(run: str) -> str:
    return f"{prefix(run)}/inject"


def report(run: str, role: str, id: int) -> str:
    """End-of-run report of one process, e.g. ``.../report/follower/3``."""
    return f"{prefix(run)}/report/{_role_id(role, id)}"


def scenario(run: str) -> str:
    return f"{prefix(run)}/scenario"


def alive(run: str, role: str, id: int, zid: str) -> str:
    """Liveliness token of one process: ``.../alive/follower/3/<zid>``.

    The session id makes every process's token unique, so a replacement or a duplicate
    controller of the same robot is a token of its own.
    """
    if not isinstance(zid, str) or _ZID.fullmatch(zid) is None:
        raise ValueError(f"invalid zenoh session id {zid!r}")
    return f"{prefix(run)}/alive/{_role_id(role, id)}/{zid}"


def alive_prefix(run: str, role: str | None = None, id: int | None = None) -> str:
    """Key expression over the tokens of a run, a role, or one role instance."""
    if role is None:
        return f"{prefix(run)}/alive/**"
    if id is None:
        return f"{prefix(run)}/alive/{role}/**"
    return f"{prefix(run)}/alive/{_role_id(role, id)}/*"


def parse_alive(run: str, key: str) -> tuple[str, int, str] | None:
    """``(role, id, zid)`` of a token key of this run, or None if it is not one."""
    head = prefix(run) + "/alive/"
    if not key.startswith(head):
        return None
    parts = key[len(head):].split("/")
    if len(parts) != 3 or _ROLE.fullmatch(parts[0]) is None or not parts[1].isdigit() or _ZID.fullmatch(parts[2]) is None:
        return None
    return parts[0], int(parts[1]), parts[2]


def all_keys(run: str) -> str:
    """Wildcard over the whole run: ``chatterfree/<run>/**``."""
    return f"{prefix(run)}/**"


def strip_prefix(run: str, key: str) -> str:
    """``chatterfree/<run>/state/3`` -> ``state/3``; ValueError if ``key`` is not in the run."""
    head = prefix(run) + "/"
    if not key.startswith(head) or len(key) == len(head):
        raise ValueError(f"key {key!r} is not under {head!r}")
    return key[len(head):]


def spec_of(topic: str) -> KeySpec | None:
    """The table entry of a key below the run prefix (``control/3`` -> the control entry)."""
    head = topic.split("/", 1)[0]
    for spec in KEY_TABLE:
        if spec.pattern.split("/", 1)[0] == head:
            return spec
    return None


def keys_published_by(role: str) -> tuple[KeySpec, ...]:
    return tuple(s for s in KEY_TABLE if s.publisher in (role, "any"))


def keys_read_by(role: str) -> tuple[KeySpec, ...]:
    return tuple(s for s in KEY_TABLE if role in s.readers)
