"""Who takes part in the run, as the world sees it.

The sessions behind every role's liveliness tokens, the one session that controls each
robot, which robots are alive, since when a dead one is out, and which ones rejoin at the
next tick. A robot is out when its controller's token goes, when it misses a deadline, or
when the plant cannot drive it; a controller that announces itself (or sends a control) for
a dead robot is readmitted at the next tick. A control and its author's token travel on
different paths: a control for a robot that has no controller at that moment (its old one
gone, its replacement's token not yet in) is held until a token for that robot arrives, then
judged; one never vouched for is an intrusion at the end of the run. Observers started with the run (a viewer, the
ROS 2 bridge) are awaited before tick 0, so that they see the whole run; their leaving later
changes nothing. The loss of the leader or the recorder ends the
run, believed a moment after its token goes (a signal to the whole run reaches every process
at once, and a peer that exits first must not pass for a lost process).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from chatterfree.runtime.held import Held
from chatterfree.runtime.say import say
from chatterfree.transport import keys, wire
from chatterfree.transport.link import Item

__all__ = ["Membership", "Change", "CORE_LOST_GRACE_S", "MAX_UNVOUCHED_REFS", "MAX_UNVOUCHED_CONTROLS"]

CORE_LOST_GRACE_S = 0.3
MAX_UNVOUCHED_REFS = 64  # leader references held until the leader's token is seen
MAX_UNVOUCHED_CONTROLS = 64  # controls for robots without a controller, held until a token for the robot is seen
Who = tuple[str, int]  # (role, id)
EventSink = Callable[[str, str, dict[str, object]], None]  # (type, level, detail)


class Change(NamedTuple):
    """What a token change did: whose it was, the references its arrival vouched for (the
    leader's), the robot whose controller it took away, and the controls held for the robot
    whose token it was (to be judged now)."""

    role: str
    released: list[tuple[wire.LeaderRef, Item]]
    exited: int | None
    controls: list[tuple[wire.Control, Item]]


class Membership:
    def __init__(self, run: str, n: int, *, record: bool, alive: np.ndarray, event: EventSink,
                 now: Callable[[], float], startup_timeout: float = 30.0, awaited: tuple[str, ...] = ()) -> None:
        self.run, self.n, self.event, self.now = run, n, event, now
        self.expected: set[Who] = {("leader", 0)} | {("follower", i) for i in range(1, n + 1)} | ({("record", 0)} if record else set())
        self.expected |= {(role, 0) for role in awaited}  # observers started with the run: they see it from tick 0
        self.startup_deadline = now() + startup_timeout  # every expected process is there by then
        self.own_control = {keys.control(run, i): i for i in range(1, n + 1)}  # robot i's control key -> i
        self.present: dict[Who, set[str]] = {}  # the live sessions of each role instance
        self.controller: dict[int, str] = {}  # robot -> the session that controls it
        self.alive = alive
        self.rejoining: set[int] = set()
        self.dead_since: dict[int, int] = {}
        self.outages: list[dict[str, int]] = []
        self.faulted = False
        self.core_lost: tuple[str, float] | None = None  # (reason, when to believe it)
        self.unvouched: Held[tuple[wire.LeaderRef, Item]] = Held(MAX_UNVOUCHED_REFS)
        self.unvouched_controls: dict[int, Held[tuple[wire.Control, Item]]] = {}  # robot -> controls held for it

    # ------------------------------------------------------------------ tokens
    def on_token(self, key: str, present: bool, k: int, *, over: bool) -> Change | None:
        """A token came or went (None: a key that is no token of this run). While the run goes on
        (not ``over``) it also changes the robots' controllers and notices a core process lost."""
        parsed = keys.parse_alive(self.run, key)
        if parsed is None:
            return None
        role, rid, zid = parsed
        sessions = self.present.setdefault((role, rid), set())
        (sessions.add if present else sessions.discard)(zid)
        released = self.unvouched.release() if role == "leader" and present else []
        exited = None
        controls: list[tuple[wire.Control, Item]] = []
        if over:
            pass
        elif role == "follower" and 1 <= rid <= self.n:
            exited = rid if self.follower_token(rid, zid, present, k) else None
            if present and rid in self.unvouched_controls:
                controls = self.unvouched_controls.pop(rid).release()
        elif role in ("leader", "record") and not present and k >= 0 and not sessions:
            self.core_lost = (f"{'recorder' if role == 'record' else role}_lost", self.now() + CORE_LOST_GRACE_S)
        return Change(role, released, exited, controls)

    def follower_token(self, i: int, zid: str, present: bool, k: int) -> bool:
        """Follower i's token came or went; True when the robot's controller is gone (it is out)."""
        current = self.controller.get(i)
        if present:
            if current is None:
                self.controller[i] = zid
            elif current != zid:
                if self.alive[i - 1] and k >= 0:
                    self.event("duplicate_controller", "error", {"robot": i, "zid": zid, "controller": current})
                    return False
                self.controller[i] = zid
            if k >= 0 and not self.alive[i - 1]:
                self.rejoining.add(i)
        elif current == zid:
            del self.controller[i]
            others = self.present.get(("follower", i), set())
            if others:  # a second controller was waiting: it takes over at the next tick
                self.controller[i] = next(iter(sorted(others)))
            return k >= 0
        return False

    def vouch_leader(self, ref: wire.LeaderRef, item: Item) -> str:
        """``taken`` for a reference from the leader's session; ``held`` while no leader's token
        is known (it may come a moment after the sample); else ``refused``."""
        leaders = self.present.get(("leader", 0))
        if item.source is not None and item.source in (leaders or ()):
            return "taken"
        return "held" if not leaders and self.unvouched.hold((ref, item)) else "refused"

    def controls(self, i: int, source: str | None) -> bool:
        """Whether ``source`` is the session that controls robot i."""
        return source is not None and source == self.controller.get(i)

    def hold_control(self, msg: wire.Control, item: Item) -> bool:
        """Hold a control from a session that is not robot i's controller while robot i has none
        (its replacement's token may come a moment after its first control); False when it has
        one, or when the buffer is full: then the control is judged now."""
        i = msg.id
        if self.controller.get(i) is not None or item.source is None:
            return False
        held = self.unvouched_controls.setdefault(i, Held(MAX_UNVOUCHED_CONTROLS))
        return held.hold((msg, item))

    def never_vouched(self) -> list[tuple[wire.Control, Item]]:
        """The controls still held (no token for their robot ever came), oldest first per robot."""
        out = [entry for i in sorted(self.unvouched_controls) for entry in self.unvouched_controls[i].release()]
        self.unvouched_controls.clear()
        return out

    def missing(self) -> list[str]:
        """The expected processes without a live token, as ``role/id``."""
        return sorted(f"{r}/{i}" for r, i in self.expected if not self.present.get((r, i)))

    def timed_out(self, timeout: float, first_tick: int, has_reference: bool, plant: list[str]) -> None:
        """The start-up timed out: say what the first tick never got (processes, the leader's first
        reference, what the plant lacks)."""
        missing = self.missing()
        if not has_reference and "leader/0" not in missing:
            missing.append(f"the leader's reference of tick {first_tick}")
        missing += plant
        self.event("startup_timeout", "error", {"missing": missing})
        say(f"world: start-up timed out after {timeout:g} s; never came: {', '.join(missing)}")

    def others_present(self) -> bool:
        """Whether a process other than the world is still there."""
        return any(zids and who[0] != "world" for who, zids in self.present.items())

    # ------------------------------------------------------------------ robots
    def mark_dead(self, i: int, cause: str, k: int) -> bool:
        """Robot i is out from tick k; False if it already was."""
        if not self.alive[i - 1]:
            return False
        self.faulted = True
        self.alive[i - 1] = False
        self.dead_since[i] = max(k, 0)
        self.event("fault", "error", {"robot": i, "tick": k, "cause": cause})
        return True

    def admit(self, k: int, faults: dict[int, str]) -> list[int]:
        """At the start of tick k: every dead robot with a controller again is back in, unless the
        plant cannot drive it (``faults``: robot -> cause); those the plant cannot drive are out.
        Returns the robots newly out."""
        for i in sorted(self.rejoining):
            if not self.alive[i - 1] and self.controller.get(i) and i not in faults:
                self.alive[i - 1] = True
                start = self.dead_since.pop(i, k)
                self.outages.append({"robot": i, "from_tick": start, "to_tick": k})
                self.event("rejoined", "warn", {"robot": i, "from_tick": start, "to_tick": k})
        self.rejoining.clear()
        return [i for i, cause in sorted(faults.items()) if self.mark_dead(i, cause, k)]

    def dead(self) -> list[int]:
        return [i + 1 for i in range(self.n) if not self.alive[i]]

    def degraded(self) -> bool:
        return bool(self.outages or self.dead_since or self.faulted)
