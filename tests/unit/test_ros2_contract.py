"""The ROS 2 wire contract without ROS: rmw_zenoh's keys and tokens reproduced byte for byte from
the examples of its design document (ros2/rmw_zenoh ``docs/design.md``), attachments, GIDs, and
our precompiled CDR checked byte for byte against rosbags' serialiser and deserialiser."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
import xxhash
from hypothesis import given, settings
from hypothesis import strategies as st

from chatterfree.transport.ros2 import cdr, rmw, typesupport
from chatterfree.transport.ros2.messages import CLOCK, ODOMETRY, TF, TWIST, RunTopics, yaw_quaternion
from chatterfree.transport.ros2.rmw import EntityInfo, NodeInfo, Qos

JAZZY = typesupport.typestore("jazzy")
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
ADD_TWO_INTS_HASH = "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"
STRING = "std_msgs::msg::dds_::String_"


# ------------------------------------------------------------------------- design.md's examples
def test_data_keys_of_the_design_document():
    assert typesupport.type_hash("std_msgs/msg/String", "jazzy") == STRING_HASH
    assert typesupport.type_name("std_msgs/msg/String") == STRING
    assert rmw.data_key(0, "/chatter", STRING, STRING_HASH) == f"0/chatter/{STRING}/{STRING_HASH}"
    assert rmw.data_key(0, "/robot1/chatter", STRING, STRING_HASH) == f"0/robot1/chatter/{STRING}/{STRING_HASH}"
    srv = rmw.dds_type_name("example_interfaces/srv/AddTwoInts")
    assert rmw.data_key(2, "/add_two_ints", srv, ADD_TWO_INTS_HASH) == \
        "2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/" + ADD_TWO_INTS_HASH


def test_the_issues_cmd_vel_key():
    twist = typesupport.type_hash(TWIST, "jazzy")
    assert rmw.data_key(0, "/robot1/cmd_vel", typesupport.type_name(TWIST), twist) == \
        "0/robot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"


def test_liveliness_tokens_of_the_design_document():
    listener = NodeInfo(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener")
    assert listener.token() == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    sub = EntityInfo(listener, 10, "MS", "/chatter", STRING, STRING_HASH, Qos(depth=10))
    assert sub.token() == ("@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
                           f"{STRING}/{STRING_HASH}/::,10:,:,:,,")
    talker = NodeInfo(2, "8b20917502ee955ac4476e0266340d5c", 0, "talker")
    pub = EntityInfo(talker, 10, "MP", "/chatter", STRING, STRING_HASH, Qos(depth=7))
    assert pub.token() == ("@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
                           f"{STRING}/{STRING_HASH}/::,7:,:,:,,")
    srv = "example_interfaces::srv::dds_::AddTwoInts_"
    server = EntityInfo(NodeInfo(2, "f9980ee0495eaafb3e38f0d19e2eae12", 0, "add_two_ints_server"), 10, "SS", "/add_two_ints", srv,
                        ADD_TWO_INTS_HASH, Qos(depth=10))
    assert server.token() == ("@ros2_lv/2/f9980ee0495eaafb3e38f0d19e2eae12/0/10/SS/%/%/add_two_ints_server/%add_two_ints/"
                              f"{srv}/{ADD_TWO_INTS_HASH}/::,10:,:,:,,")
    client = EntityInfo(NodeInfo(2, "e1dc8d1b45ae8717fce78689cc655685", 0, "add_two_ints_client"), 10, "SC", "/add_two_ints", srv,
                        ADD_TWO_INTS_HASH, Qos(depth=10))
    assert client.token() == ("@ros2_lv/2/e1dc8d1b45ae8717fce78689cc655685/0/10/SC/%/%/add_two_ints_client/%add_two_ints/"
                              f"{srv}/{ADD_TWO_INTS_HASH}/::,10:,:,:,,")


def test_namespaced_node_tokens_mangle_every_slash():
    node = NodeInfo(0, "ab12", 0, "mirror", "/fleet/robot1", "/secure")
    assert node.token() == "@ros2_lv/0/ab12/0/0/NN/%secure/%fleet%robot1/mirror"
    ent = EntityInfo(node, 3, "MP", "/fleet/robot1/odom", "nav_msgs::msg::dds_::Odometry_", rmw.TYPE_HASH_NOT_SUPPORTED)
    assert ent.token().split("/")[9:] == ["%fleet%robot1%odom", "nav_msgs::msg::dds_::Odometry_", "TypeHashNotSupported", "::,:,:,:,,"]
    assert ent.key() == "0/fleet/robot1/odom/nav_msgs::msg::dds_::Odometry_/TypeHashNotSupported"
    assert all(part for part in ent.token().split("/")), "rmw_zenoh refuses tokens with empty parts"


def test_qos_field_writes_only_what_differs_from_rmw_zenohs_defaults():
    assert Qos().token() == "::,:,:,:,,"
    assert Qos(depth=10).token() == "::,10:,:,:,,"
    assert Qos(reliability=rmw.BEST_EFFORT, durability=rmw.TRANSIENT_LOCAL, history=rmw.KEEP_ALL, depth=1).token() == "2:1:2,1:,:,:,,"
    assert Qos(deadline=(1, 500)).token() == "::,:1,500:,:,,"


def test_strip_slashes_removes_one_at_each_end():
    assert rmw.strip_slashes("/a/b/") == "a/b"
    assert rmw.strip_slashes("a") == "a"
    assert rmw.bridge_key("/robot1/odom") == "robot1/odom"


# ------------------------------------------------------------------------- GID and attachment
def test_gid_is_xxh3_128_of_the_token_low_then_high_little_endian():
    token = NodeInfo(0, "ab12", 0, "mirror").token()
    canonical = xxhash.xxh3_128_digest(token.encode())  # big-endian: high 64 bits first
    assert rmw.gid_of(token) == canonical[8:][::-1] + canonical[:8][::-1]
    assert len(rmw.gid_of(token)) == 16


def test_attachment_is_33_bytes_and_round_trips():
    gid = bytes(range(16))
    raw = rmw.pack_attachment(7, 1_700_000_000_123_456_789, gid)
    assert len(raw) == 33 and raw[16] == 0x10 and raw[17:] == gid
    assert struct.unpack("<qq", raw[:16]) == (7, 1_700_000_000_123_456_789)
    assert rmw.parse_attachment(raw) == rmw.Attachment(7, 1_700_000_000_123_456_789, gid)


@pytest.mark.parametrize("raw, reason", [
    (None, "no_attachment"), (b"", "no_attachment"), (b"\x01" * 32, "attachment_size"),
    (struct.pack("<qqB16s", 1, 0, 15, b"\0" * 16), "attachment_gid_length"),
    (struct.pack("<qqB16s", 0, 0, 16, b"\0" * 16), "attachment_sequence"),
])
def test_a_foreign_attachment_is_refused_with_its_reason(raw, reason):
    with pytest.raises(rmw.AttachmentError) as err:
        rmw.parse_attachment(raw)
    assert err.value.reason == reason


# ------------------------------------------------------------------------- distros, names
def test_type_hashes_per_distro():
    for distro in ("jazzy", "kilted", "rolling"):
        assert typesupport.type_hash(ODOMETRY, distro) == "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
        assert typesupport.type_hash(TF, distro) == "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"
        assert typesupport.type_hash(CLOCK, distro) == "RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564"
    assert typesupport.type_hash(ODOMETRY, "humble") == "TypeHashNotSupported"
    with pytest.raises(ValueError, match="unknown ROS 2 distro 'iron'"):
        typesupport.check_distro("iron")


@pytest.mark.parametrize("template, robot, ns", [("robot{i}", 3, "/robot3"), ("/fleet/r{i}/", 12, "/fleet/r12")])
def test_namespace_templates(template, robot, ns):
    assert rmw.namespace_of(rmw.check_namespace_template(template), robot) == ns


@pytest.mark.parametrize("template, why", [("robot", "has no {i}"), ("{i}", "not a ROS 2 name"), ("r{i}/x y", "not a ROS 2 name"),
                                           ("r{i}{j}", "only {i}"), ("r{i}/*", "not a ROS 2 name")])
def test_bad_namespace_templates_say_why(template, why):
    with pytest.raises(ValueError, match=why.replace("{", r"\{").replace("}", r"\}")):
        rmw.check_namespace_template(template)


@pytest.mark.parametrize("domain", [-1, 233, True, 1.0])
def test_domains_outside_0_to_232_are_refused(domain):
    with pytest.raises(ValueError, match="0..232"):
        rmw.validate_domain(domain)


# ------------------------------------------------------------------------- CDR against rosbags
T = JAZZY.types
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
frame = st.text(alphabet=st.characters(min_codepoint=0x21, max_codepoint=0x7e), min_size=0, max_size=40)


def rb_time(sec, nsec):
    return T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def rb_odometry(sec, nsec, fr, child, pose, twist):
    V, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    return T[ODOMETRY](
        header=T["std_msgs/msg/Header"](stamp=rb_time(sec, nsec), frame_id=fr), child_frame_id=child,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=pose[0], y=pose[1], z=pose[2]),
            orientation=Q(x=pose[3], y=pose[4], z=pose[5], w=pose[6])), covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T[TWIST](
            linear=V(x=twist[0], y=twist[1], z=twist[2]), angular=V(x=twist[3], y=twist[4], z=twist[5])), covariance=np.zeros(36)))


@settings(max_examples=60, deadline=None)
@given(sec=st.integers(-2**31, 2**31 - 1), nsec=st.integers(0, 2**32 - 1), fr=frame, child=frame,
       pose=st.lists(finite, min_size=7, max_size=7), twist=st.lists(finite, min_size=6, max_size=6))
def test_odometry_encoder_equals_rosbags_byte_for_byte(sec, nsec, fr, child, pose, twist):
    ours = cdr.OdometryEncoder(fr, child).pack(sec, nsec, pose[:3], pose[3:], twist[:3], twist[3:])
    theirs = bytes(JAZZY.serialize_cdr(rb_odometry(sec, nsec, fr, child, pose, twist), ODOMETRY))
    assert ours == theirs
    back = cdr.decode_odometry(theirs)
    assert (back.sec, back.nanosec, back.frame_id, back.child_frame_id) == (sec, nsec, fr, child)
    assert list(back.position + back.orientation) == pose and list(back.linear + back.angular) == twist


@settings(max_examples=40, deadline=None)
@given(frames=st.lists(st.tuples(frame, frame), min_size=0, max_size=6), sec=st.integers(0, 2**31 - 1), nsec=st.integers(0, 999_999_999),
       data=st.data())
def test_tf_encoder_equals_rosbags_byte_for_byte(frames, sec, nsec, data):
    trs = [data.draw(st.lists(finite, min_size=7, max_size=7)) for _ in frames]
    V, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    msg = T[TF](transforms=[T["geometry_msgs/msg/TransformStamped"](
        header=T["std_msgs/msg/Header"](stamp=rb_time(sec, nsec), frame_id=p), child_frame_id=c,
        transform=T["geometry_msgs/msg/Transform"](translation=V(x=t[0], y=t[1], z=t[2]), rotation=Q(x=t[3], y=t[4], z=t[5], w=t[6])))
        for (p, c), t in zip(frames, trs)])
    assert cdr.TFEncoder(frames).pack(sec, nsec, trs) == bytes(JAZZY.serialize_cdr(msg, TF))


@settings(max_examples=40, deadline=None)
@given(v=st.lists(finite, min_size=6, max_size=6), sec=st.integers(-2**31, 2**31 - 1), nsec=st.integers(0, 2**32 - 1))
def test_twist_and_clock_encoders_equal_rosbags(v, sec, nsec):
    V = T["geometry_msgs/msg/Vector3"]
    theirs = bytes(JAZZY.serialize_cdr(T[TWIST](linear=V(x=v[0], y=v[1], z=v[2]), angular=V(x=v[3], y=v[4], z=v[5])), TWIST))
    assert cdr.TwistEncoder().pack(v[:3], v[3:]) == theirs and len(theirs) == 52
    assert cdr.decode_twist(theirs) == cdr.Twist(tuple(v[:3]), tuple(v[3:]))
    assert cdr.ClockEncoder().pack(sec, nsec) == bytes(JAZZY.serialize_cdr(T[CLOCK](clock=rb_time(sec, nsec)), CLOCK))


def test_malformed_cdr_is_refused_with_its_reason():
    good = cdr.OdometryEncoder("odom", "base_link").pack(1, 2, (0, 0, 0), (0, 0, 0, 1), (0, 0, 0), (0, 0, 0))
    cases = {
        "cdr_short": [good[:3], good[:-1], good[:20]],
        "cdr_encapsulation": [b"\x00\x00\x00\x00" + good[4:]],
        "cdr_string": [good[:12] + struct.pack("<I", 10_000) + good[16:], good[:12] + struct.pack("<I", 0) + good[16:]],
    }
    for reason, payloads in cases.items():
        for p in payloads:
            with pytest.raises(cdr.CdrError) as err:
                cdr.decode_odometry(p)
            assert err.value.reason == reason
    with pytest.raises(cdr.CdrError) as err:
        cdr.decode_twist(cdr.TwistEncoder().pack((math.nan, 0, 0), (0, 0, 0)))
    assert err.value.reason == "not_finite"


# ------------------------------------------------------------------------- one tick's messages
def test_a_ticks_messages_decode_with_rosbags():
    topics = RunTopics(2, "robot{i}", cmd_vel=True)
    poses = [(1.0, 2.0, 0.5), (-3.0, 4.0, 7.0)]
    leader = (5.0, 6.0, -1.0, 0.8, 0.1)
    msgs = dict((t.name, (t, p)) for t, p in topics.tick(1_234_500_000, poses, leader, [(0.3, -0.2), (1.0, 0.0)]))
    assert set(msgs) == {"/clock", "/tf", "/robot1/odom", "/robot2/odom", "/leader/odom", "/robot1/cmd_vel", "/robot2/cmd_vel"}

    def dec(name):
        topic, payload = msgs[name]
        return JAZZY.deserialize_cdr(payload, topic.msgtype)

    assert (dec("/clock").clock.sec, dec("/clock").clock.nanosec) == (1, 234_500_000)
    odom = dec("/robot2/odom")
    assert (odom.header.frame_id, odom.child_frame_id) == ("robot2/odom", "robot2/base_link")
    assert (odom.pose.pose.position.x, odom.pose.pose.position.y) == (-3.0, 4.0)
    q = odom.pose.pose.orientation
    assert math.isclose(math.atan2(2 * q.w * q.z, 1 - 2 * q.z * q.z), math.remainder(7.0, 2 * math.pi), abs_tol=1e-12)
    assert (odom.twist.twist.linear.x, odom.twist.twist.angular.z) == (1.0, 0.0)
    lead = dec("/leader/odom")
    assert (lead.pose.pose.position.x, lead.twist.twist.linear.x, lead.twist.twist.angular.z) == (5.0, 0.8, 0.1)
    tf = dec("/tf").transforms
    assert [(t.header.frame_id, t.child_frame_id) for t in tf] == [
        ("map", "robot1/odom"), ("robot1/odom", "robot1/base_link"), ("map", "robot2/odom"), ("robot2/odom", "robot2/base_link"),
        ("map", "leader/odom"), ("leader/odom", "leader/base_link")]
    assert tf[1].transform.translation.x == 1.0 and tf[1].transform.rotation.z == yaw_quaternion(0.5)[2]
    assert tf[0].transform.rotation.w == 1.0 and tf[0].header.stamp.nanosec == 234_500_000
    cmd = dec("/robot1/cmd_vel")
    assert (cmd.linear.x, cmd.angular.z) == (0.3, -0.2)
    final = dict((t.name, p) for t, p in topics.tick(2_000_000_000, poses, leader, None))
    assert "/robot1/cmd_vel" not in final
    assert JAZZY.deserialize_cdr(final["/robot1/odom"], ODOMETRY).twist.twist.linear.x == 0.0

