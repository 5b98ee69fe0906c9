"""The ROS 2 bridge role without Zenoh (fed decoded world messages, publishing into a list), and the
ROS 2 commands' bad input: one line, exit 2."""

from __future__ import annotations

import re
import sys

import pytest

from chatterfree.consensus.scenario import load_scenario, parse_scenario
from chatterfree.orchestrator import cli
from chatterfree.orchestrator.launch.plan import plan
from chatterfree.ros2.bridge import Bridge, BridgeConfig
from chatterfree.runtime import exits
from chatterfree.transport import keys, wire
from chatterfree.transport.link import DELETE, PUT, Item
from chatterfree.transport.ros2 import typesupport
from chatterfree.transport.ros2.messages import ODOMETRY, Topic
from support.roles import Clock

RUN = "unit"
JAZZY = typesupport.typestore("jazzy")


class Sink:
    """The bridge's ROS 2 output, kept: (topic name, payload)."""

    def __init__(self) -> None:
        self.opened = False
        self.sent: list[tuple[str, bytes]] = []

    def open(self) -> None:
        self.opened = True

    def publish(self, topic: Topic, payload: bytes) -> None:
        self.sent.append((topic.name, payload))

    def stamps(self, name: str) -> list[int]:
        out = []
        for n, p in self.sent:
            if n == name:
                h = JAZZY.deserialize_cdr(p, ODOMETRY if name.endswith("odom") else "rosgraph_msgs/msg/Clock")
                stamp = h.header.stamp if name.endswith("odom") else h.clock
                out.append(round((stamp.sec * 10**9 + stamp.nanosec) / 1e7))
        return out


def short(duration: float = 0.1):
    sc = load_scenario("paper")
    return parse_scenario(re.sub(r"(?m)^duration = .*$", f"duration = {duration!r}", sc.source), "<paper short>")


def make(**kw) -> tuple[Bridge, Sink, Clock, object]:
    sc = short()
    sink, now = Sink(), Clock()
    b = Bridge(BridgeConfig(run=RUN, **kw), sc, sink, now=now)
    b.start()
    return b, sink, now, sc


def clock(sc, k: int, src: str = "a0") -> Item:
    poses = [(float(k), float(i), 0.1 * k) for i in range(sc.n)]
    msg = wire.clock(k, k * sc.dt, [True] * len(sc.edge_list), [True] * sc.n, [True] * sc.n, poses, (0.0, 0.0, 0.0, 1.0, 0.0), (1.0, 0.0))
    return Item("clock", keys.clock(RUN), wire.encode(msg), src, 0)


def applied(sc, k: int, src: str = "a0") -> Item:
    u = [(0.5, 0.1)] * sc.n
    return Item("applied", keys.applied(RUN), wire.encode(wire.applied(k, u, u)), src, 0)


def done(sc, k: int, src: str = "a0") -> Item:
    poses = [(9.0, float(i), 1.0) for i in range(sc.n)]
    return Item("done", keys.done(RUN), wire.encode(wire.done(k, "0" * 64, "completed", poses, (0.0, 0.0, 0.0, 1.0, 0.0))), src, 0)


WORLD = Item("world", keys.alive(RUN, "world", 0, "a0"), PUT, None, 0)


def test_a_tick_is_published_when_its_clock_and_applied_are_both_in_whatever_their_order():
    b, sink, _now, sc = make()
    b.handle(WORLD)
    assert sink.opened
    b.handle(clock(sc, 0))
    assert not sink.sent, "tick 0 waits for its twist"
    b.handle(applied(sc, 0))
    b.handle(clock(sc, 1))
    b.handle(clock(sc, 2))  # clock 2 overtakes applied 1 (two channels)
    b.handle(applied(sc, 1))
    b.handle(applied(sc, 2))
    assert sink.stamps("/clock") == [0, 1, 2] and sink.stamps("/robot3/odom") == [0, 1, 2]
    names = {n for n, _p in sink.sent}
    assert names == {"/clock", "/tf", "/robot1/odom", "/robot2/odom", "/robot3/odom", "/robot4/odom", "/leader/odom"}
    odom = JAZZY.deserialize_cdr(next(p for n, p in sink.sent if n == "/robot2/odom"), ODOMETRY)
    assert (odom.pose.pose.position.x, odom.pose.pose.position.y, odom.twist.twist.linear.x) == (0.0, 1.0, 0.5)
    assert b.stats.dropped == 0 and b.stats.published == 3


def test_ticks_the_ring_lost_are_counted_and_the_final_pose_always_published():
    b, sink, now, sc = make()
    b.handle(WORLD)
    for k in (0, 1, 4, 5):
        b.handle(clock(sc, k))
        b.handle(applied(sc, k))
    b.handle(applied(sc, 3))  # older than what was published: a replay
    assert b.stats.dropped == 2 and b.rejected["stale_tick"] == 1
    b.handle(done(sc, sc.ticks))
    assert not b.finished, "the final pose waits for the ticks still queued behind done"
    for k in range(6, sc.ticks):
        b.handle(clock(sc, k))
        b.handle(applied(sc, k))
    assert b.finished and b.exit_code == exits.OK and b.stats.final
    assert sink.stamps("/clock")[-1] == sc.ticks and b.stats.dropped == 2
    last = JAZZY.deserialize_cdr([p for n, p in sink.sent if n == "/robot1/odom"][-1], ODOMETRY)
    assert (last.pose.pose.position.x, last.twist.twist.linear.x) == (9.0, 0.0)


def test_done_with_ticks_missing_waits_a_moment_then_publishes_the_final_pose():
    b, sink, now, sc = make()
    b.handle(WORLD)
    b.handle(clock(sc, 0))
    b.handle(applied(sc, 0))
    b.handle(done(sc, sc.ticks))
    assert not b.finished
    now.t += 2.0
    b.on_time()
    assert b.finished and b.stats.final and b.stats.dropped == sc.ticks - 1


def test_a_bridge_behind_at_the_end_publishes_what_it_holds_as_long_as_ticks_come_out():
    b, sink, now, sc = make()
    b.handle(WORLD)
    b.handle(done(sc, sc.ticks))
    for k in range(sc.ticks - 1):  # the backlog comes out slowly: each tick within the grace of the last
        now.t += 0.9
        b.on_time()
        assert not b.finished, k
        b.handle(clock(sc, k))
        b.handle(applied(sc, k))
    now.t += 1.1
    b.on_time()
    assert b.finished and b.stats.final and b.stats.dropped == 1  # the last tick never came


def test_samples_not_from_the_world_are_refused_and_early_ones_wait_for_its_token():
    b, sink, _now, sc = make()
    b.handle(clock(sc, 0))
    b.handle(applied(sc, 0))
    assert not sink.sent, "before the world's token, nothing is known to be the world's"
    b.handle(WORLD)
    assert sink.stamps("/clock") == [0]
    b.handle(clock(sc, 1, src="ff"))
    b.handle(done(sc, sc.ticks, src="ff"))
    b.handle(Item("clock", keys.clock(RUN), b"\x93garbage", "a0", 0))
    assert b.rejected["not_from_world"] == 2 and not b.finished
    assert sum(v for k, v in b.rejected.items() if k != "not_from_world") == 1  # the malformed one, by its wire reason


def test_the_world_lost_without_done_ends_the_bridge_aborted():
    b, _sink, now, _sc = make()
    b.handle(WORLD)
    b.handle(Item("world", WORLD.key, DELETE, None, 0))
    now.t += 1.5
    b.on_time()
    assert b.finished and b.exit_code == exits.ABORTED


def test_cmd_vel_only_when_asked():
    b, sink, _now, sc = make(cmd_vel=True, namespace="fleet/r{i}")
    b.handle(WORLD)
    b.handle(clock(sc, 0))
    b.handle(applied(sc, 0))
    cmd = [JAZZY.deserialize_cdr(p, "geometry_msgs/msg/Twist") for n, p in sink.sent if n == "/fleet/r2/cmd_vel"]
    assert len(cmd) == 1 and (cmd[0].linear.x, cmd[0].angular.z) == (0.5, 0.1)


def test_the_bridge_sends_nothing_on_the_runs_keys():
    b, _sink, _now, _sc = make()
    with pytest.raises(RuntimeError, match="read-only"):
        b.out.send(keys.clock(RUN), wire.report("ros2", 0))


def test_run_plans_the_bridge_beside_the_swarm():
    services = plan("paper", 4, run="r1", connect="tcp/127.0.0.1:7447", out="o", ros2=("--domain", "3"), secure="/creds")
    ros2 = [s for s in services if s.role == "ros2"]
    assert len(ros2) == 1 and ros2[0].argv[:5] == ("ros2", "--run", "r1", "--connect", "tcp/127.0.0.1:7447")
    assert ros2[0].argv[-4:] == ("--domain", "3", "--secure", "/creds/ros2")


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("argv, says", [
    (["ros2", "--run", "r", "--connect", "tcp/127.0.0.1:1", "--distro", "iron"], "invalid choice: 'iron'"),
    (["ros2", "--run", "r", "--connect", "tcp/127.0.0.1:1", "--domain", "233"], "--domain must be in 0..232"),
    (["ros2", "--run", "r", "--connect", "tcp/127.0.0.1:1", "--namespace", "robot"], "has no {i}"),
    (["rosbag", "no-such.mcap", "--out", "x", "--domain", "-1"], "--domain must be in 0..232"),
    (["run", "paper", "--domain", "3"], "--domain needs --ros2"),
    (["run", "paper", "--engine", "inproc", "--ros2"], "--ros2 needs the cosim engine"),
])
def test_bad_input_is_one_line_and_exit_2(capsys, argv, says):
    code = code_of(argv)
    err = capsys.readouterr().err
    assert code == exits.BAD_INPUT and says in err and err.count("\n") == 1, err


def code_of(argv):
    """cli.main's exit code, argparse's refusals (SystemExit) included."""
    try:
        return cli.main(argv)
    except SystemExit as exc:
        return exc.code


def test_rosbag_of_what_is_not_a_log_or_into_an_existing_dir_is_bad_input(tmp_path, capsys):
    assert cli.main(["rosbag", str(tmp_path / "none.mcap"), "--out", str(tmp_path / "bag")]) == exits.BAD_INPUT
    assert "no such file" in capsys.readouterr().err
    assert cli.main(["rosbag", str(tmp_path / "none.mcap"), "--out", str(tmp_path)]) == exits.BAD_INPUT
    assert "exists already" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["ros2", "--run", "r", "--connect", "tcp/127.0.0.1:1"], ["rosbag", "x.mcap", "--out", "b"],
                                  ["run", "paper", "--ros2"]])
def test_without_the_ros2_extra_every_ros2_command_names_the_fix(monkeypatch, capsys, argv):
    for name in ("rosbags", "rosbags.typesys"):
        monkeypatch.setitem(sys.modules, name, None)
    assert cli.main(argv) == exits.BAD_INPUT
    err = capsys.readouterr().err
    assert "pip install 'chatterfree[ros2]'" in err and err.count("\n") == 1, err
