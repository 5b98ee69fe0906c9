"""The ROS 2 plant (robots in the loop) without Zenoh: decoded odometry in, Twists out."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from chatterfree.consensus.kinematics import Limits
from chatterfree.ros2.plant import TAG, PlantConfig, Ros2Plant
from chatterfree.transport.link import Item
from chatterfree.transport.ros2.cdr import OdometryEncoder, decode_twist
from chatterfree.transport.ros2.messages import yaw_quaternion
from chatterfree.transport.ros2.rmw import pack_attachment

GID = bytes(range(16))
WALL0 = 1_700_000_000_000_000_000


class Clock:
    def __init__(self) -> None:
        self.mono = 0
        self.wall = WALL0


class Sent:
    def __init__(self) -> None:
        self.twists: list[tuple[int, tuple[float, float], bool]] = []

    def send(self, i: int, twist: bytes, *, last: bool = False) -> None:
        t = decode_twist(twist)
        self.twists.append((i, (t.linear[0], t.angular[2]), last))


def make(n: int = 2, limits: Limits = Limits(v_max=1.0, omega_max=2.0), deadline: float = 0.5) -> tuple[Ros2Plant, Sent, Clock]:
    clock, sent = Clock(), Sent()
    plant = Ros2Plant(PlantConfig(deadline=deadline), n, limits, sent, [f"0/robot{i}/odom/T/H" for i in range(1, n + 1)],
                      now_ns=lambda: clock.mono, wall_ns=lambda: clock.wall)
    return plant, sent, clock


def odom(i: int, pose: tuple[float, float, float], stamp_ns: int, t_ns: int, *, seq: int = 1, gid: bytes = GID,
         attachment: bytes | None = b"", payload: bytes | None = None) -> Item:
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    x, y, yaw = pose
    body = OdometryEncoder(f"robot{i}/odom", f"robot{i}/base_link").pack(sec, nsec, (x, y, 0.0), yaw_quaternion(yaw),
                                                                          (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    att = pack_attachment(seq, stamp_ns, gid) if attachment == b"" else attachment
    return Item(f"{TAG}{i}", f"0/robot{i}/odom/T/H", body if payload is None else payload, "zid", t_ns, att)


def test_tick_zero_waits_for_every_robots_first_odometry_and_poses_are_the_newest():
    plant, _sent, clock = make()
    assert [s.key_expr for s in plant.subscriptions()] == ["0/robot1/odom/T/H", "0/robot2/odom/T/H"]
    assert all(s.tag.startswith(TAG) and s.mode == "ring" for s in plant.subscriptions())
    assert plant.missing() == ["odometry of robot 1", "odometry of robot 2"]
    assert plant.take(odom(1, (1.0, 2.0, 0.5), WALL0, 0)) is None
    assert plant.missing() == ["odometry of robot 2"]
    assert plant.take(odom(2, (3.0, 4.0, -1.0), WALL0, 0)) is None
    assert plant.take(odom(1, (1.5, 2.5, 0.25), WALL0 + 10_000_000, 10_000_000, seq=2)) is None
    assert plant.missing() == []
    clock.wall = WALL0 + 14_000_000
    np.testing.assert_allclose(plant.poses(0), [[1.5, 2.5, 0.25], [3.0, 4.0, -1.0]])
    rep = plant.report()
    per = rep["per_robot"]
    assert per[0]["pose_age"]["count"] == 1 and per[0]["pose_age"]["mean_ms"] == pytest.approx(4.0)
    assert per[1]["pose_age"]["max_ms"] == pytest.approx(14.0)
    assert rep["pose_age"]["count"] == 2 and rep["pose_age"]["p95_ms"] is not None
    assert per[0]["odometry"] == 2 and per[1]["odometry"] == 1


def test_the_heading_is_continuous_across_the_odometrys_wrap_at_pi():
    """A quaternion's yaw lies in (-pi, pi]; the chained form's xi1 is theta itself, so a jump of
    2 pi would make a robot turn a whole circle. The plant unwraps it, as the integrator's is."""
    plant, _sent, clock = make(n=1)
    for seq, yaw in enumerate((3.0, 3.1, -3.1, -2.9, 3.1), start=1):
        assert plant.take(odom(1, (0.0, 0.0, yaw), WALL0 + seq, seq, seq=seq)) is None
        clock.wall = WALL0 + seq
        theta = plant.poses(seq)[0, 2]
        assert math.isclose(math.remainder(theta - yaw, math.tau), 0.0, abs_tol=1e-9)
    assert theta == pytest.approx(3.1)  # -2.9 was 3.38; back to 3.1, never round the circle
    assert plant.take(odom(1, (0.0, 0.0, -3.1), WALL0 + 9, 9, seq=9)) is None
    assert plant.poses(9)[0, 2] == pytest.approx(2 * math.pi - 3.1)


def test_nothing_measured_is_null():
    plant, _sent, _clock = make()
    rep = plant.report()
    assert rep["pose_age"] == {"count": 0, "mean_ms": None, "median_ms": None, "p95_ms": None, "max_ms": None}
    assert rep["stopped"] is None


def test_a_robot_whose_odometry_stops_for_the_deadline_is_a_fault_until_it_speaks_again():
    plant, _sent, clock = make(deadline=0.5)
    for i in (1, 2):
        plant.take(odom(i, (0.0, 0.0, 0.0), WALL0, 0))
    clock.mono = 400_000_000
    plant.take(odom(2, (0.0, 0.0, 0.0), WALL0 + 400_000_000, clock.mono, seq=2))
    assert plant.faults() == {}
    clock.mono = 600_000_000
    assert plant.faults() == {1: "odometry_stale"}
    assert plant.faults() == {1: "odometry_stale"}
    plant.take(odom(1, (0.1, 0.0, 0.0), WALL0 + 600_000_000, clock.mono, seq=2))
    assert plant.faults() == {}
    assert [r["stale_faults"] for r in plant.report()["per_robot"]] == [1, 0]


def test_apply_sends_limited_twists_and_stop_sends_zeros_once():
    plant, sent, _clock = make(limits=Limits(v_max=1.0, omega_max=2.0))
    plant.apply(0, np.array([[0.5, -0.25], [3.0, -5.0]]))
    assert sent.twists == [(1, (0.5, -0.25), False), (2, (1.0, -2.0), False)]
    plant.apply(1, np.array([[math.nan, 1.0], [math.inf, 0.0]]))
    assert [t[1] for t in sent.twists[2:]] == [(0.0, 0.0), (0.0, 0.0)]
    sent.twists.clear()
    plant.stop("interrupted")
    plant.stop("closed")
    plant.apply(2, np.array([[0.5, 0.5], [0.5, 0.5]]))  # nothing moves a robot after the end
    assert sent.twists == [(1, (0.0, 0.0), True), (2, (0.0, 0.0), True)]
    rep = plant.report()
    assert rep["stopped"] == "interrupted" and [r["twists"] for r in rep["per_robot"]] == [3, 3]


def test_malformed_and_foreign_samples_are_counted_by_reason_and_never_raise():
    plant, _sent, clock = make()
    good = odom(1, (1.0, 1.0, 0.0), WALL0, 0)
    assert plant.take(good._replace(attachment=None)) == "odometry_no_attachment"
    assert plant.take(good._replace(attachment=b"\x01" * 20)) == "odometry_attachment_size"
    assert plant.take(good._replace(attachment=struct.pack("<qqB16s", 1, WALL0, 8, GID))) == "odometry_attachment_gid_length"
    assert plant.take(good._replace(payload=b"\x00\x01\x00\x00garbage")) is not None
    assert plant.take(good._replace(payload=b"\0" * 5000)) == "odometry_size"
    assert plant.take(odom(1, (math.nan, 1.0, 0.0), WALL0, 0)) == "odometry_not_finite"
    assert plant.take(good._replace(tag="elsewhere")) == "odometry_unknown_tag"
    assert plant.take(good._replace(tag=f"{TAG}9")) == "odometry_unknown_tag"
    assert plant.missing() == ["odometry of robot 1", "odometry of robot 2"]
    assert plant.take(good) is None
    clock.mono = 100_000_000
    assert plant.take(odom(1, (9.0, 9.0, 0.0), WALL0 + 1, clock.mono, gid=b"\xff" * 16)) == "odometry_foreign_publisher"
    assert plant.take(odom(1, (9.0, 9.0, 0.0), WALL0 - 1, clock.mono, seq=2)) == "odometry_out_of_order"
    clock.wall = WALL0
    np.testing.assert_allclose(plant.poses(0)[0], [1.0, 1.0, 0.0])
    refused = plant.report()["refused"]
    assert sum(refused.values()) == 10 and refused["odometry_foreign_publisher"] == 1
    # once its own publisher is silent past the deadline, another (the robot restarted) is taken
    clock.mono = 700_000_000
    assert plant.take(odom(1, (2.0, 2.0, 0.0), WALL0 + 700_000_000, clock.mono, gid=b"\xee" * 16)) is None


def test_the_config_refuses_what_ros_refuses():
    with pytest.raises(ValueError, match="no \\{i\\}"):
        PlantConfig(namespace="robot")
    with pytest.raises(ValueError, match="deadline"):
        PlantConfig(deadline=0.0)


def test_the_plan_gives_the_world_its_plant_flags():
    from chatterfree.orchestrator.launch.plan import plan

    services = plan("apf-obstacles", 4, run="r", connect="tcp/127.0.0.1:7447", out="o", realtime={"speed": 1.0},
                    plant=("--plant", "ros2", "--domain", "7"))
    world = next(s for s in services if s.role == "world")
    assert world.argv[-7:] == ("--realtime", "--speed", "1", "--plant", "ros2", "--domain", "7")
    assert all("--plant" not in s.argv for s in services if s.role != "world")


@pytest.mark.parametrize(("argv", "says"), [
    (["run", "apf-obstacles", "--plant", "ros2"], "--plant ros2 needs --realtime"),
    (["run", "apf-obstacles", "--plant", "gazebo", "--realtime"], "invalid choice: 'gazebo'"),
    (["run", "apf-obstacles", "--realtime", "--plant", "ros2", "--namespace", "robot"], "has no {i}"),
    (["run", "apf-obstacles", "--realtime", "--plant", "ros2", "--domain", "300"], "--domain must be in 0..232"),
    (["run", "apf-obstacles", "--realtime", "--distro", "jazzy"], "--distro needs --ros2 or --plant ros2"),
    (["world", "--run", "r", "--plant", "ros2"], "--plant ros2 needs --realtime"),
])
def test_bad_plant_flags_are_one_line_and_exit_2(argv, says, capsys):
    from chatterfree.orchestrator.cli import main

    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2 and says in err and err.count("\n") == 1, err


def test_a_real_time_world_on_the_ros2_plant_starts_on_odometry_and_stops_every_robot():
    """The world's side of the seam with this plant: tick 0 waits for every robot's odometry, the
    clock carries the odometry's poses, a SIGTERM (the role's stop) sends every robot a zero Twist."""
    from test_realtime import RUN, ref, short, token

    from chatterfree.transport import wire
    from chatterfree.world.lockstep import WorldConfig
    from chatterfree.world.realtime import RealtimeConfig, realtime_world
    from support.roles import Clock as WorldClock
    from support.roles import Outbox

    sc = short()
    clock, sent = Clock(), Sent()
    plant = Ros2Plant(PlantConfig(), sc.n, sc.limits, sent, [f"0/robot{i}/odom/T/H" for i in range(1, sc.n + 1)],
                      now_ns=lambda: clock.mono, wall_ns=lambda: clock.wall)
    out = Outbox()
    w = realtime_world(WorldConfig(run=RUN, record=False), sc, out, now=WorldClock(50.0), realtime=RealtimeConfig(), plant=plant)
    assert {s.tag for s in plant.subscriptions()} <= {s.tag for s in w.subscriptions()}
    w.handle(token("leader", 0, "b0"))
    for i in range(1, sc.n + 1):
        w.handle(token("follower", i, f"d{i}"))
    w.handle(ref(sc, 0))
    for i in range(1, sc.n):
        w.handle(odom(i, (float(i), 0.0, 0.0), WALL0, 0))
    assert not out.of(wire.Clock), "tick 0 waits for the last robot's odometry"
    w.handle(odom(sc.n, (9.0, 9.0, 1.0), WALL0, 0)._replace(attachment=None))
    assert not out.of(wire.Clock) and w.rejected.as_dict() == {"odometry_no_attachment": 1}
    w.handle(odom(sc.n, (9.0, 9.0, 1.0), WALL0, 0))
    (c0,) = out.of(wire.Clock)
    assert c0.poses == ((1.0, 0.0, 0.0), (2.0, 0.0, 0.0), (3.0, 0.0, 0.0), (9.0, 9.0, 1.0))
    w.stop()
    assert sent.twists == [(i, (0.0, 0.0), True) for i in range(1, sc.n + 1)]
    report = out.of(wire.Report)[-1]
    assert report.extra["plant"]["stopped"] == "interrupted"
