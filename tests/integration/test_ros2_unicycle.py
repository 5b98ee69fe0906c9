"""The simulated ROS 2 robot of ``examples/ros2_unicycle.py`` (only zenoh and rosbags), driven through
our own ROS 2 node (:mod:`chatterfree.transport.ros2.node`, what the plant uses): its tokens are the
ones our contract module writes, it answers Twists with odometry on an exact unicycle arc, stops
when commands stop, and counts foreign samples on its cmd_vel by reason."""

from __future__ import annotations

import math
import re
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from chatterfree.transport.ros2 import rmw, typesupport
from chatterfree.transport.ros2.cdr import TwistEncoder
from chatterfree.transport.ros2.messages import ODOMETRY, TWIST, Topic
from chatterfree.transport.ros2.node import RosNode
from chatterfree.transport.ros2.rmw import Qos
from chatterfree.transport.session import free_tcp_endpoint, open_session

pytestmark = pytest.mark.integration

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "ros2_unicycle.py"


def wait_for(what, check, timeout=60.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = check()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def test_the_example_robot_answers_twists_with_odometry(tmp_path):
    endpoint = free_tcp_endpoint()
    router = open_session(mode="router", listen=[endpoint])
    log = open(tmp_path / "robot.log", "w+")
    robot = subprocess.Popen([sys.executable, str(EXAMPLE), "--connect", endpoint, "--id", "1", "--timeout", "0.3"],
                             stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    node = RosNode(router, name="plant_test")
    try:
        cmd = node.publisher(Topic("/robot1/cmd_vel", TWIST, Qos(depth=10)))
        odom = node.odometry("/robot1/odom", capacity=1000)
        node.watch_foreign(Topic("/robot1/odom", ODOMETRY, Qos(depth=10)))  # as a mirror watches its own topics
        first = wait_for("the robot's first odometry", odom.newest)
        assert first.msg.position == (0.0, 0.0, 0.0) and first.age_ns() >= 0
        tokens = {str(r.ok.key_expr) for r in router.liveliness().get(rmw.liveliness_prefix(0), timeout=3.0) if r.ok is not None}
        zid = next(t.split("/")[2] for t in tokens if t.endswith("/NN/%/%robot1/unicycle"))
        robot_node = rmw.NodeInfo(0, zid, 0, "unicycle", "/robot1")
        for eid, kind, topic, msgtype in ((1, "MP", "/robot1/odom", ODOMETRY), (2, "MS", "/robot1/cmd_vel", TWIST)):
            ent = rmw.EntityInfo(robot_node, eid, kind, topic, typesupport.type_name(msgtype), typesupport.type_hash(msgtype, "jazzy"),
                                 Qos(depth=10))
            assert ent.token() in tokens, (ent.token(), tokens)
        assert robot_node.token() in tokens

        twist = TwistEncoder()
        taken = []
        for _ in range(60):  # v = 1 m/s, omega = 0.5 rad/s: an arc of radius 2 about (0, 2)
            cmd.put(twist.planar(1.0, 0.5))
            time.sleep(0.02)
            taken += odom.take()

        def moving():
            taken.extend(odom.take())
            return [t for t in taken if t.msg.linear[0] == 1.0]

        wait_for("odometry with the commanded twist", moving)
        for t in taken:
            x, y, _z = t.msg.position
            assert abs(math.hypot(x, y - 2.0) - 2.0) < 1e-9, t.msg
        assert max(t.msg.position[0] for t in taken) > 0.0
        seqs = [t.sample.attachment.sequence for t in taken]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)

        # commands stop: after --timeout the robot stops by itself
        stopped = wait_for("the robot to stop", lambda: (n := odom.newest()) is not None and n.msg.linear == (0.0, 0.0, 0.0) and n)
        time.sleep(0.3)
        assert odom.newest().msg.position == stopped.msg.position

        # foreign samples on its cmd_vel: counted, never fatal
        raw = router.declare_publisher(cmd.key)
        raw.put(twist.planar(5.0, 0.0))
        raw.put(twist.planar(5.0, 0.0), attachment=b"\x01" * 32)
        raw.put(b"\x00\x01\x00\x00garbage", attachment=struct.pack("<qqB16s", 1, time.time_ns(), 16, b"\0" * 16))
        raw.undeclare()
        cmd.put(twist.planar(0.0, 0.0))  # a zero twist, as the plant sends on every end
        time.sleep(0.5)
        assert robot.poll() is None, "foreign samples must not stop the robot"
        assert odom.newest().msg.linear[0] == 0.0
        assert node.foreign["/robot1/odom"] >= len(taken), "another session's samples on a watched topic are counted"
    finally:
        node.close()
        robot.send_signal(signal.SIGTERM)
        try:
            code = robot.wait(20)
        finally:
            if robot.poll() is None:
                robot.kill()
                robot.wait(5)
            router.close()
    log.seek(0)
    line = log.read().strip().splitlines()[-1]
    assert code == 0, line
    m = re.match(r"ros2_unicycle robot1: received (\d+) twists \(last v=0 omega=0\), published (\d+) odometry", line)
    assert m and int(m.group(1)) >= 2 and int(m.group(2)) > len(taken), line
    assert line.endswith("rejected {'attachment_size': 1, 'cdr': 1, 'no_attachment': 1}"), line
