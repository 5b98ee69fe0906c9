"""What the ROS 2 bridge costs, measured in one session: the CDR encoders against rosbags' generic
serialiser, and ``chatterfree run`` with and without ``--ros2`` (docs/ros2.md, docs/performance.md).

Usage: python tools/ros2_bench.py [--repeats 2] [--paper-duration 20] [--ring 64] [--ring-duration 5] [--out DIR]

Rows are interleaved (without, with, without, with, ...) so that the load of the machine falls on
both alike; each prints the world's ticks/s (summary.json), the 1-minute load average before and
after the run and, with --ros2, the bridge's own CPU per tick (its last line). Nothing here is asserted: these are figures to read next to each other.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from chatterfree.orchestrator.analysis.benchcosim import ring_scenario_toml
from chatterfree.transport.ros2.messages import ODOMETRY, RunTopics
from chatterfree.transport.ros2.typesupport import typestore


def encode_costs(n_iter: int = 2000) -> list[str]:
    ts = typestore("jazzy")
    T = ts.types
    V, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    zeros = np.zeros(36)

    def rosbags_odometry(k: int) -> bytes:
        msg = T[ODOMETRY](
            header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=k, nanosec=0), frame_id="robot1/odom"),
            child_frame_id="robot1/base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=0.0), orientation=Q(x=0.0, y=0.0, z=0.1, w=0.99)), covariance=zeros),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](
                linear=V(x=1.0, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=0.3)), covariance=zeros))
        return bytes(ts.serialize_cdr(msg, ODOMETRY))

    t0 = time.perf_counter()
    for k in range(n_iter):
        rosbags_odometry(k)
    rb = (time.perf_counter() - t0) / n_iter
    lines = [f"one Odometry, rosbags (build + serialize_cdr): {rb * 1e6:.1f} us"]
    for n in (4, 64):
        topics = RunTopics(n)
        poses = [(float(i), 2.0, 0.3) for i in range(n)]
        u = [(1.0, 0.2)] * n
        t0 = time.perf_counter()
        reps = max(50, n_iter // n)
        for k in range(reps):
            out = topics.tick(k * 10_000_000, poses, (0.0, 0.0, 0.0, 1.0, 0.0), u)
        ours = (time.perf_counter() - t0) / reps
        lines.append(f"one tick of N = {n} ({len(out)} messages: clock, tf of {2 * (n + 1)} transforms, {n + 1} Odometry), "
                     f"precompiled: {ours * 1e6:.0f} us; rosbags would take about {(n + 1) * rb * 1e3:.1f} ms for the Odometry alone")
    return lines


def run_once(scenario: Path, out: Path, ros2: bool) -> dict[str, object]:
    cmd = [sys.executable, "-m", "chatterfree", "run", str(scenario), "--out", str(out), "--quiet", "--no-figures",
           "--deadline", "30", "--startup-timeout", "300"] + (["--ros2"] if ros2 else [])
    load = os.getloadavg()[0]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    summary = json.loads((out / "summary.json").read_text())
    row: dict[str, object] = {"code": r.returncode, "ticks_per_s": summary.get("ticks_per_s"), "ros2": ros2,
                              "load_1min": f"{load:.1f} -> {os.getloadavg()[0]:.1f}"}
    if ros2:
        log = (out / "logs" / "ros2.log").read_text()
        m = re.search(r"published (\d+) ticks .*?(\d+) dropped, (\d+) us CPU per tick", log)
        row.update(bridge_ticks=int(m.group(1)), dropped=int(m.group(2)), cpu_us=int(m.group(3))) if m else row.update(bridge=log[-300:])
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--paper-duration", type=float, default=20.0)
    ap.add_argument("--ring", type=int, default=64)
    ap.add_argument("--ring-duration", type=float, default=5.0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    for line in encode_costs():
        print(line, flush=True)
    work = Path(args.out or tempfile.mkdtemp(prefix="ros2-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    paper = subprocess.run([sys.executable, "-m", "chatterfree", "show", "paper"], capture_output=True, text=True, check=True).stdout
    scenarios = {"paper (N = 4)": re.sub(r"(?m)^duration = .*$", f"duration = {args.paper_duration!r}", paper),
                 f"ring (N = {args.ring})": ring_scenario_toml(args.ring, args.ring_duration)}
    for name, text in scenarios.items():
        path = work / (name.split()[0] + ".toml")
        path.write_text(text)
        for rep in range(args.repeats):
            for ros2 in (False, True):
                row = run_once(path, work / f"{path.stem}-{rep}-{'ros2' if ros2 else 'plain'}", ros2)
                print(f"{name:14s} {'with --ros2   ' if ros2 else 'without --ros2'} run {rep + 1}: {row}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
