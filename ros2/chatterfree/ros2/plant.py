"""Robots in the loop: a plant whose robots are ROS 2 robots (``chatterfree run --realtime --plant ros2``).

The world integrates no robot. As each tick ends it sends robot i its applied (limited) control
as a geometry_msgs/msg/Twist on ``/<ns_i>/cmd_vel``; as each tick begins it takes robot i's pose
(x, y, yaw) from the newest nav_msgs/msg/Odometry on ``/<ns_i>/odom`` (rmw_zenoh's keys, tokens
and attachments, or the DDS bridge's keys), and measures the pose's *age*: the world's wall
clock minus the odometry's header stamp, when the pose goes out in ``clock`` k.

Guarantees (the plant seam, :mod:`chatterfree.runtime.plant`):

* tick 0 waits for every robot's first odometry (``missing``); the world's start-up timeout
  names the robots that never sent one (exit 4);
* a robot whose odometry stops arriving for ``deadline`` seconds is out (``odometry_stale``),
  like a robot whose follower died, and rejoins once its odometry and its controller are back;
* every end of the run (completed, a fault, an abort, a signal, the process leaving) sends every
  robot one zero Twist, sent at once and never dropped (:meth:`stop`);
* no command sent exceeds the scenario's ``[limits]`` ``v_max`` and ``omega_max``; a command that
  is not finite is sent as zero;
* a sample on a robot's odometry key that is not its odometry (no or a malformed attachment,
  CDR that is not an Odometry, a pose that is not finite, a second publisher, an older stamp)
  is refused and counted by its reason (``odometry_<reason>``, with the world's rejections).

Samples arrive on the world's own loop (:mod:`chatterfree.runtime.inputs`); nothing here runs
in a Zenoh callback.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from chatterfree.consensus.kinematics import Limits
from chatterfree.consensus.scenario import Scenario
from chatterfree.runtime.plant import Plant
from chatterfree.runtime.role import Sub
from chatterfree.transport.link import Item
from chatterfree.transport.ros2.cdr import CdrError, TwistEncoder, decode_odometry
from chatterfree.transport.ros2.messages import CMD_VEL_QOS, ODOM_QOS, ODOMETRY, TWIST, Topic
from chatterfree.transport.ros2.rmw import AttachmentError, check_namespace_template, fully_qualified, namespace_of, parse_attachment

if TYPE_CHECKING:
    from chatterfree.transport.link import Link
    from chatterfree.transport.ros2.node import RosNode, RosPublisher

__all__ = ["PlantConfig", "Ros2Plant", "TwistOut", "NodeTwists", "pose_age_ms", "ODOM_RING", "MAX_ODOMETRY_BYTES"]

ODOM_RING = 8  # odometry samples of one robot queued for the world's loop (only the newest matters)
MAX_ODOMETRY_BYTES = 4096  # an Odometry with frame ids of MAX_FRAME_ID bytes is under 1 kB
TAG = "plant_odom_"  # + robot id: the world's tags never start so


@dataclass(frozen=True)
class PlantConfig:
    """Which ROS 2 graph the robots are on, and when a robot's odometry is stale."""

    domain: int = 0
    namespace: str = "robot{i}"  # robot i's namespace template
    distro: str = "jazzy"
    format: str = "rmw_zenoh"
    deadline: float = 2.0  # seconds without odometry after which a robot is out

    def __post_init__(self) -> None:
        check_namespace_template(self.namespace)
        if not (math.isfinite(self.deadline) and self.deadline > 0):
            raise ValueError(f"deadline must be > 0, got {self.deadline}")


class TwistOut(Protocol):
    """Where the robots' commands go: ROS 2 publishers on Zenoh in a process, a list in a unit test."""

    def send(self, i: int, twist: bytes, *, last: bool = False) -> None: ...


def pose_age_ms(ages_s: list[float]) -> dict[str, float | int | None]:
    """count, mean, median, p95, max of pose ages in seconds, in ms (None when nothing was measured)."""
    if not ages_s:
        return {"count": 0, "mean_ms": None, "median_ms": None, "p95_ms": None, "max_ms": None}
    ms = np.asarray(ages_s, dtype=np.float64) * 1e3
    return {"count": int(ms.size), "mean_ms": float(ms.mean()), "median_ms": float(np.median(ms)),
            "p95_ms": float(np.percentile(ms, 95)), "max_ms": float(ms.max())}


@dataclass
class _Pose:
    x: float
    y: float
    yaw: float  # continuous: the odometry's yaw, unwrapped against the robot's previous one
    stamp_ns: int  # the odometry's header stamp (the robot's clock, ns since the epoch)
    arrived_ns: int  # time.monotonic_ns() when the world's loop took it
    gid: bytes | None  # the publisher's GID (rmw_zenoh), the one this robot's odometry comes from


class Ros2Plant(Plant):
    """The robots of a run on a ROS 2 graph: poses from their odometry, commands as Twists."""

    def __init__(self, cfg: PlantConfig, n: int, limits: Limits, twists: TwistOut, odom_keys: list[str], *,
                 now_ns: Callable[[], int] = time.monotonic_ns, wall_ns: Callable[[], int] = time.time_ns) -> None:
        if len(odom_keys) != n:
            raise ValueError(f"{n} odometry keys expected, got {len(odom_keys)}")
        self.cfg, self.n, self.limits, self.twists, self.odom_keys = cfg, n, limits, twists, odom_keys
        self.now_ns, self.wall_ns = now_ns, wall_ns
        self.encoder = TwistEncoder()
        self.zero = self.encoder.planar(0.0, 0.0)
        self.newest: list[_Pose | None] = [None] * n
        self.ages: list[list[float]] = [[] for _ in range(n)]
        self.odometry = [0] * n  # accepted odometry samples per robot
        self.sent = [0] * n  # Twists sent per robot
        self.stale_faults = [0] * n  # times a robot went out for stale odometry
        self.stale: set[int] = set()
        self.refused: Counter[str] = Counter()
        self.stopped: str | None = None  # why the run ended, once stop() ran

    # ------------------------------------------------------------------ inputs
    def subscriptions(self) -> list[Sub]:
        return [Sub(key, f"{TAG}{i}", "ring", ODOM_RING) for i, key in enumerate(self.odom_keys, start=1)]

    def take(self, item: Item) -> str | None:
        why = self._take(item)
        if why is not None:
            why = f"odometry_{why}"
            self.refused[why] += 1
        return why

    def _take(self, item: Item) -> str | None:
        try:
            i = int(item.tag.removeprefix(TAG))
        except ValueError:
            return "unknown_tag"
        if not 1 <= i <= self.n:
            return "unknown_tag"
        gid = None
        if self.cfg.format == "rmw_zenoh":
            try:
                gid = parse_attachment(item.attachment).gid
            except AttachmentError as exc:
                return exc.reason
        if len(item.payload) > MAX_ODOMETRY_BYTES:
            return "size"
        try:
            msg = decode_odometry(item.payload)
        except CdrError as exc:
            return exc.reason
        x, y, _z = msg.position
        yaw = msg.yaw
        if not all(math.isfinite(v) for v in (x, y, yaw, *msg.orientation)):
            return "not_finite"
        last = self.newest[i - 1]
        if last is not None:
            fresh = item.t_ns - last.arrived_ns < self.cfg.deadline * 1e9
            if gid != last.gid and fresh:
                return "foreign_publisher"  # a second publisher on the robot's odometry while its own still speaks
            if gid == last.gid and msg.stamp_ns < last.stamp_ns:
                return "out_of_order"
        if last is not None:  # the heading a law sees turns on, never jumps by 2 pi (as the integrator's)
            yaw = last.yaw + math.remainder(yaw - last.yaw, math.tau)
        self.newest[i - 1] = _Pose(x, y, yaw, msg.stamp_ns, item.t_ns, gid)
        self.odometry[i - 1] += 1
        return None

    def missing(self) -> list[str]:
        return [f"odometry of robot {i + 1}" for i, p in enumerate(self.newest) if p is None]

    # ------------------------------------------------------------------ the ticks
    def poses(self, k: int) -> np.ndarray:
        wall = self.wall_ns()
        out = np.zeros((self.n, 3))
        for idx, p in enumerate(self.newest):
            if p is None:  # only before the start-up completed (a final pose of an aborted start)
                out[idx] = np.nan
                continue
            out[idx] = (p.x, p.y, p.yaw)
            self.ages[idx].append((wall - p.stamp_ns) * 1e-9)
        return out

    def apply(self, k: int, applied: np.ndarray) -> None:
        if self.stopped is not None:
            return
        for idx in range(self.n):
            v, w = self.bounded(float(applied[idx, 0]), float(applied[idx, 1]))
            self.twists.send(idx + 1, self.encoder.planar(v, w))
            self.sent[idx] += 1

    def bounded(self, v: float, w: float) -> tuple[float, float]:
        """A command within ``[limits]`` v_max and omega_max; zero if it is not finite."""
        if not (math.isfinite(v) and math.isfinite(w)):
            return 0.0, 0.0
        lim = self.limits
        if lim.v_max is not None:
            v = min(max(v, -lim.v_max), lim.v_max)
        if lim.omega_max is not None:
            w = min(max(w, -lim.omega_max), lim.omega_max)
        return v, w

    def faults(self) -> dict[int, str]:
        now = self.now_ns()
        out: dict[int, str] = {}
        for idx, p in enumerate(self.newest):
            if p is not None and now - p.arrived_ns > self.cfg.deadline * 1e9:
                out[idx + 1] = "odometry_stale"
        for i in out.keys() - self.stale:
            self.stale_faults[i - 1] += 1
        self.stale = set(out)
        return out

    def stop(self, reason: str) -> None:
        if self.stopped is not None:
            return
        self.stopped = reason
        for i in range(1, self.n + 1):
            self.twists.send(i, self.zero, last=True)
            self.sent[i - 1] += 1

    def report(self) -> dict[str, object]:
        every = [a for ages in self.ages for a in ages]
        return {"kind": "ros2", "domain": self.cfg.domain, "namespace": self.cfg.namespace, "format": self.cfg.format,
                "distro": self.cfg.distro, "deadline_s": self.cfg.deadline, "stopped": self.stopped,
                "pose_age": pose_age_ms(every), "refused": dict(sorted(self.refused.items())),
                "per_robot": [{"robot": i + 1, "pose_age": pose_age_ms(self.ages[i]), "odometry": self.odometry[i],
                               "twists": self.sent[i], "stale_faults": self.stale_faults[i]} for i in range(self.n)]}

    # ------------------------------------------------------------------ in a process
    @classmethod
    def on_link(cls, cfg: PlantConfig, sc: Scenario, link: Link, name: str = "chatterfree_world") -> Ros2Plant:
        """The plant of a world process: a ROS 2 node on the world's session publishing every
        robot's cmd_vel and subscribing to its odom."""
        from chatterfree.transport.ros2.node import RosNode

        node = RosNode(link.session, name=name, domain=cfg.domain, distro=cfg.distro, format=cfg.format)
        namespaces = [namespace_of(cfg.namespace, i) for i in range(1, sc.n + 1)]
        twists = NodeTwists(node, [Topic(fully_qualified(ns, "cmd_vel"), TWIST, CMD_VEL_QOS) for ns in namespaces])
        odom = [node.announce_subscription(Topic(fully_qualified(ns, "odom"), ODOMETRY, ODOM_QOS)) for ns in namespaces]
        return cls(cfg, sc.n, sc.limits, twists, odom)


class NodeTwists:
    """The robots' cmd_vel publishers of the plant's ROS 2 node (DROP congestion control, as
    rmw_zenoh's keep-last: a robot that does not keep up never blocks the world)."""

    def __init__(self, node: RosNode, topics: list[Topic]) -> None:
        self.node = node
        self.pubs: list[RosPublisher] = [node.publisher(t) for t in topics]

    def send(self, i: int, twist: bytes, *, last: bool = False) -> None:
        self.pubs[i - 1].put(twist, last=last)
