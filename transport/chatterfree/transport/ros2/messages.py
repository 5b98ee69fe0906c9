"""The ROS 2 topics of a run and the messages of one tick (pure: numbers in, CDR out).

One definition for the live bridge (``chatterfree ros2``) and the rosbag2 export
(``chatterfree rosbag``): tick k of a run with poses ``p_k`` (N x 3), the leader's reference
``(x0, y0, theta0, v0, omega0)`` and the twist ``u_k`` (N x 2, what the world integrated over
tick k) becomes, stamped with the sim time ``t_k = k dt``:

=========================  =========================  ==========================================
topic                      type                       content
=========================  =========================  ==========================================
``/clock``                 rosgraph_msgs/msg/Clock    t_k
``/<ns_i>/odom``           nav_msgs/msg/Odometry      pose p_k,i in ``<ns_i>/odom``, twist u_k,i in
                                                      ``<ns_i>/base_link``
``/leader/odom``           nav_msgs/msg/Odometry      the leader's pose and (v0, omega0)
``/tf``                    tf2_msgs/msg/TFMessage     ``map -> <ns>/odom`` (identity) and
                                                      ``<ns>/odom -> <ns>/base_link`` of every robot
                                                      and the leader
``/<ns_i>/cmd_vel``        geometry_msgs/msg/Twist    u_k,i (only when asked for)
=========================  =========================  ==========================================

Frames follow REP-103 (x forward, y left, z up, yaw counter-clockwise) and REP-105: ``map`` is
the world-fixed frame of the scenario; each robot's ``odom`` frame coincides with it (the
simulation knows every pose exactly, so odometry never drifts and the map -> odom transform
is the identity); ``base_link`` is the robot's body. The last tick of a run (k = K, after the
last integration) has no twist of its own: nothing is applied after the run, so it is zero.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from .cdr import ClockEncoder, OdometryEncoder, TFEncoder, TwistEncoder
from .rmw import Qos, check_namespace_template, fully_qualified, namespace_of

__all__ = ["ODOMETRY", "TF", "CLOCK", "TWIST", "WORLD_FRAME", "LEADER_NAMESPACE", "Topic", "RunTopics", "stamp",
           "yaw_quaternion"]

ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"
CLOCK = "rosgraph_msgs/msg/Clock"
TWIST = "geometry_msgs/msg/Twist"
WORLD_FRAME = "map"
LEADER_NAMESPACE = "/leader"

#: depths as the usual ROS 2 publishers of these topics use them (tf2's broadcaster keeps 100)
ODOM_QOS = Qos(depth=10)
TF_QOS = Qos(depth=100)
CLOCK_QOS = Qos(depth=10)
CMD_VEL_QOS = Qos(depth=10)


@dataclass(frozen=True)
class Topic:
    name: str  # fully qualified, e.g. /robot1/odom
    msgtype: str  # nav_msgs/msg/Odometry
    qos: Qos


def stamp(t_ns: int) -> tuple[int, int]:
    """builtin_interfaces/Time of ``t_ns`` nanoseconds: (sec, nanosec)."""
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return int(sec), int(nsec)


def yaw_quaternion(theta: float) -> tuple[float, float, float, float]:
    """The rotation by ``theta`` about z, as (x, y, z, w)."""
    half = 0.5 * theta
    return (0.0, 0.0, math.sin(half), math.cos(half))


def _frame_prefix(namespace: str) -> str:
    return namespace.strip("/")


class RunTopics:
    """The topics of a run of ``n`` robots named by ``namespace`` (``robot{i}``), and the CDR of each tick."""

    def __init__(self, n: int, namespace: str = "robot{i}", *, cmd_vel: bool = False) -> None:
        check_namespace_template(namespace)
        self.n = n
        self.namespaces = [namespace_of(namespace, i) for i in range(1, n + 1)]
        self.cmd_vel = cmd_vel
        self.odom = [Topic(fully_qualified(ns, "odom"), ODOMETRY, ODOM_QOS) for ns in self.namespaces]
        self.cmd_vel_topics = [Topic(fully_qualified(ns, "cmd_vel"), TWIST, CMD_VEL_QOS) for ns in self.namespaces]
        self.leader = Topic(fully_qualified(LEADER_NAMESPACE, "odom"), ODOMETRY, ODOM_QOS)
        self.tf = Topic("/tf", TF, TF_QOS)
        self.clock = Topic("/clock", CLOCK, CLOCK_QOS)
        bodies = [_frame_prefix(ns) for ns in [*self.namespaces, LEADER_NAMESPACE]]
        self.frames = [(f"{b}/odom", f"{b}/base_link") for b in bodies]
        self._odom = [OdometryEncoder(odom, base) for odom, base in self.frames]
        tf_frames: list[tuple[str, str]] = []
        for odom, base in self.frames:
            tf_frames += [(WORLD_FRAME, odom), (odom, base)]
        self._tf = TFEncoder(tf_frames)
        self._clock = ClockEncoder()
        self._twist = TwistEncoder()

    def topics(self, *, cmd_vel: bool | None = None) -> list[Topic]:
        """Every topic a mirror of the run publishes (``cmd_vel``: with the robots' commands)."""
        out = [self.clock, self.tf, *self.odom, self.leader]
        return out + (self.cmd_vel_topics if (self.cmd_vel if cmd_vel is None else cmd_vel) else [])

    def tick(self, t_ns: int, poses: Sequence[Sequence[float]], leader: Sequence[float],
             applied: Sequence[Sequence[float]] | None, *, cmd_vel: bool | None = None) -> list[tuple[Topic, bytes]]:
        """The messages of one tick: poses (x, y, theta) of the n robots, the leader's
        (x0, y0, theta0, v0, omega0), the applied (v, omega) of each robot or None (zero twists,
        no cmd_vel)."""
        return list(zip(self.topics(cmd_vel=cmd_vel), self.payloads(t_ns, poses, leader, applied, cmd_vel=cmd_vel)))

    def payloads(self, t_ns: int, poses: Sequence[Sequence[float]], leader: Sequence[float],
                 applied: Sequence[Sequence[float]] | None, *, cmd_vel: bool | None = None) -> list[bytes]:
        """The CDR of the messages of :meth:`tick` alone, in the order of :meth:`topics` (the
        cmd_vel ones, last, only with ``applied``): what a mirror puts on its publishers each tick."""
        n = self.n
        if len(poses) != n or (applied is not None and len(applied) != n):
            raise ValueError(f"{n} robots expected")
        sec, nsec = stamp(t_ns)
        sin, cos = math.sin, math.cos
        odom = self._odom
        out = [self._clock.pack(sec, nsec), b""]  # the tf's place, packed once every body is known
        bodies: list[tuple[float, float, float, float]] = []
        for i in range(n):
            p = poses[i]
            x, y, half = p[0], p[1], 0.5 * p[2]  # yaw_quaternion, inline
            qz, qw = sin(half), cos(half)
            if applied is None:
                v = w = 0.0
            else:
                u = applied[i]
                v, w = u[0], u[1]
            out.append(odom[i].planar(sec, nsec, x, y, qz, qw, v, w))
            bodies.append((x, y, qz, qw))
        lx, ly, half = leader[0], leader[1], 0.5 * leader[2]
        qz, qw = sin(half), cos(half)
        out.append(odom[n].planar(sec, nsec, lx, ly, qz, qw, leader[3], leader[4]))
        bodies.append((lx, ly, qz, qw))
        out[1] = self._tf.planar(sec, nsec, bodies)
        if applied is not None and (self.cmd_vel if cmd_vel is None else cmd_vel):
            twist = self._twist.planar
            out += [twist(u[0], u[1]) for u in applied]
        return out
