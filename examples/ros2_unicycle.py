"""A simulated ROS 2 robot that speaks only rmw_zenoh, with only eclipse-zenoh and rosbags (docs/ros2.md).

It is the ROS 2 node ``/robot{i}/unicycle``: it takes geometry_msgs/msg/Twist on ``/robot{i}/cmd_vel``,
integrates a unicycle exactly on its own wall clock, and publishes nav_msgs/msg/Odometry on
``/robot{i}/odom`` at ``--rate`` Hz, with rmw_zenoh's data keys, node/publisher/subscription liveliness
tokens and 33-byte attachments (ros2/rmw_zenoh docs/design.md), so ``ros2 topic echo`` on rmw_zenoh
sees it like any robot, and a controller on rmw_zenoh drives it.

Safety as on a real robot: a command older than ``--timeout`` seconds stops it (v = omega = 0).
Samples on cmd_vel that are not rmw_zenoh Twists are counted by reason and never stop it. SIGINT or
SIGTERM ends it with one line: what it received and published (and, with ``--report FILE``, the
same as JSON: twists, last_twist, odometry, final_pose, rejected).

Usage: python examples/ros2_unicycle.py --connect tcp/127.0.0.1:7447 --id 1 [--pose X,Y,THETA]
       [--namespace 'robot{i}'] [--domain 0] [--rate 100] [--timeout 0.5] [--distro jazzy] [--report FILE]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import signal
import struct
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np  # rosbags' own dependency: its messages hold arrays as numpy arrays
import zenoh
from rosbags.typesys import Stores, get_typestore

STORES = {"jazzy": Stores.ROS2_JAZZY, "kilted": Stores.ROS2_KILTED, "rolling": Stores.ROS2_LYRICAL, "humble": Stores.ROS2_HUMBLE}
ODOM, TWIST = "nav_msgs/msg/Odometry", "geometry_msgs/msg/Twist"
ZEROS = np.zeros(36)


@dataclass
class Latest:
    """The newest command received, and when (time.monotonic); shared with the callback under a lock."""

    twist: tuple[float, float] = (0.0, 0.0)
    at: float | None = None


def dds(msgtype: str) -> str:  # nav_msgs/msg/Odometry -> nav_msgs::msg::dds_::Odometry_
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--connect", required=True, help="the Zenoh router to join, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--id", type=int, required=True, help="robot id i: namespace robot{i}")
    ap.add_argument("--namespace", default="robot{i}", help="namespace template (default robot{i})")
    ap.add_argument("--pose", default="0,0,0", help="start pose x,y,theta (m, m, rad)")
    ap.add_argument("--domain", type=int, default=0, help="ROS_DOMAIN_ID (default 0)")
    ap.add_argument("--rate", type=float, default=100.0, help="odometry rate in Hz (default 100)")
    ap.add_argument("--timeout", type=float, default=0.5, help="a command older than this (s) stops the robot (default 0.5)")
    ap.add_argument("--distro", default="jazzy", choices=sorted(STORES), help="type hashes of this distro (default jazzy)")
    ap.add_argument("--report", default=None, metavar="FILE", help="on exit, write what it received and published as JSON here")
    args = ap.parse_args()
    x, y, theta = (float(v) for v in args.pose.split(","))
    ns = "/" + args.namespace.replace("{i}", str(args.id)).strip("/")
    store = get_typestore(STORES[args.distro])

    def type_hash(msgtype: str) -> str:
        return "TypeHashNotSupported" if args.distro == "humble" else store.hash_rihs01(msgtype)

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{args.connect}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    zid, d, mangled_ns = str(session.info.zid()), args.domain, ns.replace("/", "%")
    node = f"@ros2_lv/{d}/{zid}/0/0/NN/%/{mangled_ns}/unicycle"

    def entity(eid: int, kind: str, topic: str, msgtype: str) -> tuple[str, str]:
        """(data key, liveliness token) of a keep-last-10 publisher or subscription."""
        key = f"{d}/{topic.strip('/')}/{dds(msgtype)}/{type_hash(msgtype)}"
        token = (f"@ros2_lv/{d}/{zid}/0/{eid}/{kind}/%/{mangled_ns}/unicycle/{topic.replace('/', '%')}/{dds(msgtype)}/"
                 f"{type_hash(msgtype)}/::,10:,:,:,,")
        return key, token

    odom_key, odom_token = entity(1, "MP", f"{ns}/odom", ODOM)
    cmd_key, cmd_token = entity(2, "MS", f"{ns}/cmd_vel", TWIST)
    # rmw_zenoh's GID is the XXH3-128 of the token; subscribers accept any 16 bytes that name the publisher
    gid = hashlib.blake2b(odom_token.encode(), digest_size=16).digest()

    lock = threading.Lock()
    latest = Latest()
    counts = {"twists": 0, "odometry": 0}
    rejected: dict[str, int] = {}

    def on_cmd(sample: zenoh.Sample) -> None:  # quick, never blocking: decode and keep the newest
        att = sample.attachment
        raw = None if att is None else att.to_bytes()
        why = "no_attachment" if not raw else "attachment_size" if len(raw) < 33 or raw[16] != 16 else None
        if why is None:
            try:
                msg: Any = store.deserialize_cdr(sample.payload.to_bytes(), TWIST)
                v, w = float(msg.linear.x), float(msg.angular.z)
                why = None if math.isfinite(v) and math.isfinite(w) else "not_finite"
            except Exception:  # noqa: BLE001 - a foreign payload on our key
                why = "cdr"
        with lock:
            if why is not None:
                rejected[why] = rejected.get(why, 0) + 1
                return
            latest.twist, latest.at = (v, w), time.monotonic()
            counts["twists"] += 1

    tokens = [session.liveliness().declare_token(t) for t in (node, odom_token, cmd_token)]
    pub = session.declare_publisher(odom_key, congestion_control=zenoh.CongestionControl.DROP)
    sub = session.declare_subscriber(cmd_key, on_cmd)
    # a plain flag, not a threading.Event: a handler that sets an Event can deadlock on the
    # Event's own lock when the signal lands while the main thread is inside Event.wait
    stop: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: stop.append(signum))

    try:
        return run(args, store, session, pub, (x, y, theta), lock, latest, counts, rejected, gid, ns, stop)
    finally:
        sub.undeclare()
        pub.undeclare()
        for t in tokens:
            t.undeclare()
        session.close()


def run(args, store, session, pub, pose, lock, latest, counts, rejected, gid, ns, stop) -> int:  # noqa: ANN001
    """Integrate and publish until stopped; print the robot's line."""
    x, y, theta = pose
    T = store.types
    V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    period = 1.0 / args.rate
    last = time.monotonic()
    next_at = last
    seq = 0
    v = w = 0.0
    while not stop:
        now = time.monotonic()
        dt, last = now - last, now
        # exact unicycle step over dt with the command held since the last step
        if abs(w) > 1e-12:
            x += v / w * (math.sin(theta + w * dt) - math.sin(theta))
            y -= v / w * (math.cos(theta + w * dt) - math.cos(theta))
        else:
            x += v * dt * math.cos(theta)
            y += v * dt * math.sin(theta)
        theta += w * dt
        with lock:
            fresh = latest.at is not None and now - latest.at <= args.timeout
            v, w = latest.twist if fresh else (0.0, 0.0)
        stamp_ns = time.time_ns()
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        msg = T[ODOM](
            header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=f"{ns[1:]}/odom"),
            child_frame_id=f"{ns[1:]}/base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                orientation=Q(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))), covariance=ZEROS),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T[TWIST](linear=V3(x=v, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=w)),
                                                             covariance=ZEROS))
        seq += 1
        pub.put(bytes(store.serialize_cdr(msg, ODOM)), attachment=struct.pack("<qqB16s", seq, stamp_ns, 16, gid))
        counts["odometry"] += 1
        next_at += period
        time.sleep(max(0.0, next_at - time.monotonic()))
    with lock:
        v_last, w_last = latest.twist
        line = (f"ros2_unicycle {ns[1:]}: received {counts['twists']} twists (last v={v_last:g} omega={w_last:g}), published "
                f"{counts['odometry']} odometry, final pose {x:.6f},{y:.6f},{theta:.6f}, rejected {dict(sorted(rejected.items()))}")
    print(line, flush=True)
    if args.report:
        with open(args.report, "w") as f:
            json.dump({"robot": ns[1:], "twists": counts["twists"], "last_twist": [v_last, w_last], "odometry": counts["odometry"],
                       "final_pose": [x, y, theta], "rejected": dict(sorted(rejected.items()))}, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
