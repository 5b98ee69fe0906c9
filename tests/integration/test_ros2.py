"""ROS 2 without ROS, black-box: a real co-simulation mirrored by ``chatterfree ros2`` and watched by
a plain Zenoh client that knows only rmw_zenoh's documented keys, tokens and attachments, with
every payload decoded by rosbags; the run's log exported by ``chatterfree rosbag`` and read back
with rosbags' AnyReader and mcap-ros2-support's decoder.

One co-simulation (a shortened ``paper``) serves every assertion of the mirror and the export;
a second, shorter one covers ``chatterfree run --ros2`` with its options.
"""

from __future__ import annotations

import collections
import json
import math
import subprocess
import time

import numpy as np
import pytest
import yaml
import zenoh
import zenoh.handlers
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from chatterfree.recorder.runlog import load_run
from chatterfree.transport.ros2 import rmw, typesupport
from chatterfree.transport.ros2.messages import CLOCK, ODOMETRY, TF, TWIST
from chatterfree.transport.session import TransportError, open_session
from support.procs import chatterfree_cmd
from support.swarm import CosimRun, run_cli, write_short_scenario

pytestmark = pytest.mark.integration

N = 4
DURATION = 8.0  # 800 ticks: within the 1000 the world keeps for a bridge that joins late
JAZZY = typesupport.typestore("jazzy")
STARTUP = ("--startup-timeout", "120")  # seven processes start on two shared cores
TOPICS = {"/clock": CLOCK, "/tf": TF, **{f"/robot{i}/odom": ODOMETRY for i in range(1, N + 1)}, "/leader/odom": ODOMETRY}


def key_of(topic: str, msgtype: str, domain: int = 0) -> str:
    return rmw.data_key(domain, topic, typesupport.type_name(msgtype), typesupport.type_hash(msgtype, "jazzy"))


TOPIC_OF_KEY = {key_of(t, ty): t for t, ty in TOPICS.items()}


class Observer:
    """A plain Zenoh client of the run's router: every sample on ``<domain>/**`` (FIFO, drained at the end)."""

    def __init__(self, endpoint: str, domain: int = 0, timeout: float = 120.0) -> None:
        end = time.monotonic() + timeout
        while True:  # the world opens the router once its process has started: on a loaded machine, late
            try:
                self.session = open_session(mode="client", connect=[endpoint], open_timeout=10.0)
                break
            except TransportError:
                if time.monotonic() > end:
                    raise
        self.sub = self.session.declare_subscriber(f"{domain}/**", zenoh.handlers.FifoChannel(200_000))
        self.samples: list[tuple[str, bytes, bytes | None]] = []
        self.domain = domain

    def drain(self) -> list[tuple[str, bytes, bytes | None]]:
        while (s := self.sub.try_recv()) is not None:
            att = s.attachment
            self.samples.append((str(s.key_expr), s.payload.to_bytes(), None if att is None else att.to_bytes()))
        return self.samples

    def settle(self, quiet_s: float = 1.0, timeout: float = 20.0) -> list[tuple[str, bytes, bytes | None]]:
        """Drain until nothing has arrived for ``quiet_s`` (samples still crossing the router)."""
        end = time.monotonic() + timeout
        seen, quiet_since = -1, time.monotonic()
        while time.monotonic() < end:
            if len(self.drain()) != seen:
                seen, quiet_since = len(self.samples), time.monotonic()
            elif time.monotonic() - quiet_since >= quiet_s:
                break
            time.sleep(0.05)
        return self.samples

    def tokens(self) -> set[str]:
        return {str(r.ok.key_expr) for r in self.session.liveliness().get(rmw.liveliness_prefix(self.domain), timeout=3.0)
                if r.ok is not None}

    def close(self) -> None:
        self.session.close()


@pytest.fixture(scope="module")
def mirrored(tmp_path_factory):
    """`chatterfree run` of a short paper, a plain observer, then `chatterfree ros2` joined to it."""
    tmp = tmp_path_factory.mktemp("ros2")
    scenario = write_short_scenario(tmp / "paper.toml", duration=DURATION)
    # --await ros2: tick 0 waits for the bridge started below on its own, so that it mirrors every tick
    run = CosimRun(scenario, tmp / "run", deadline=30.0, extra=(*STARTUP, "--await", "ros2"))
    observer = bridge = None
    try:
        observer = Observer(run.endpoint)
        t_start = time.time_ns()
        with open(tmp / "bridge.log", "wb") as log:
            bridge = subprocess.Popen(chatterfree_cmd() + ["ros2", "--run", run.run_id, "--connect", run.endpoint, "--startup-timeout", "60"],
                                      stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        tokens: set[str] = set()
        end = time.monotonic() + 120
        while not observer.drain() and time.monotonic() < end and bridge.poll() is None:
            time.sleep(0.02)
        if observer.samples:
            tokens = observer.tokens()  # the bridge is publishing: its tokens must be there
        assert run.wait(240) == 0, run.stdout + run.stderr
        bridge_code = bridge.wait(60)
        observer.settle()
        yield {"run": run, "tokens": tokens, "samples": observer.samples, "bridge_code": bridge_code, "t_start": t_start,
               "t_end": time.time_ns(), "bridge_log": (tmp / "bridge.log").read_text(), "log": load_run(run.out / "run.mcap"),
               "tmp": tmp}
    finally:
        if bridge is not None and bridge.poll() is None:
            bridge.kill()
            bridge.wait(10)
        if observer is not None:
            observer.close()
        run.kill_everything()


def test_every_sample_has_the_rmw_zenoh_key_with_the_jazzy_hash_and_a_33_byte_attachment(mirrored):
    m = mirrored
    assert m["bridge_code"] == 0, m["bridge_log"]
    expected = TOPIC_OF_KEY
    by_key = collections.defaultdict(list)
    for key, payload, att in m["samples"]:
        by_key[key].append((payload, att))
    assert set(by_key) == set(expected), (set(by_key) ^ set(expected))
    assert not any("cmd_vel" in k for k in by_key), "no cmd_vel unless asked"
    for key, samples in by_key.items():
        atts = [rmw.parse_attachment(att) for _p, att in samples]
        assert all(len(att) == 33 for _p, att in samples)
        assert [a.sequence for a in atts] == list(range(1, len(atts) + 1)), key
        assert len({a.gid for a in atts}) == 1, key
        assert all(m["t_start"] <= a.source_ns <= m["t_end"] for a in atts), key


def test_payloads_decode_with_rosbags_and_hold_every_tick(mirrored):
    m = mirrored
    ticks = m["log"].trace.ticks
    assert ticks == round(DURATION / 0.01)
    by_topic = collections.defaultdict(list)
    for key, payload, _att in m["samples"]:
        topic = TOPIC_OF_KEY[key]
        by_topic[topic].append(JAZZY.deserialize_cdr(payload, TOPICS[topic]))
    clock_ns = [c.clock.sec * 10**9 + c.clock.nanosec for c in by_topic["/clock"]]
    assert clock_ns == [round(k * 0.01 * 1e9) for k in range(ticks + 1)], "one /clock per tick, in order"
    for i in range(1, N + 1):
        odom = by_topic[f"/robot{i}/odom"]
        assert [o.header.stamp.sec * 10**9 + o.header.stamp.nanosec for o in odom] == clock_ns
        assert (odom[0].header.frame_id, odom[0].child_frame_id) == (f"robot{i}/odom", f"robot{i}/base_link")
    assert len(by_topic["/tf"]) == ticks + 1 and len(by_topic["/tf"][0].transforms) == 2 * (N + 1)


def test_the_last_odometry_is_the_runs_final_pose(mirrored):
    m = mirrored
    final = m["log"].trace.poses[-1]
    last = {}
    for key, payload, _att in m["samples"]:
        topic = TOPIC_OF_KEY[key]
        if topic.startswith("/robot"):
            last[int(topic[6:].split("/")[0])] = payload
    last = {i: JAZZY.deserialize_cdr(p, ODOMETRY) for i, p in last.items()}
    for i in range(1, N + 1):
        p = last[i].pose.pose
        assert math.hypot(p.position.x - final[i - 1, 0], p.position.y - final[i - 1, 1]) < 1e-6
        yaw = 2 * math.atan2(p.orientation.z, p.orientation.w)
        assert abs(math.remainder(yaw - final[i - 1, 2], 2 * math.pi)) < 1e-6
        assert last[i].twist.twist.linear.x == 0.0  # nothing is applied after the last tick
    assert "final pose published" in m["bridge_log"] and " 0 dropped" in m["bridge_log"], m["bridge_log"]


def test_a_liveliness_query_finds_the_node_and_publisher_tokens(mirrored):
    tokens = mirrored["tokens"]
    parts = [t.split("/") for t in tokens]
    nodes = [p for p in parts if p[5] == "NN"]
    assert len(nodes) == 1 and nodes[0][8].startswith("chatterfree_") and nodes[0][6:8] == ["%", "%"], tokens
    pubs = {rmw.strip_slashes(p[9].replace("%", "/")): p for p in parts if p[5] == "MP"}
    assert set(pubs) == {rmw.strip_slashes(t) for t in TOPICS}, tokens
    for topic, p in pubs.items():
        assert p[2] == nodes[0][2] and p[3] == nodes[0][3] == "0", "same session and node"
        assert p[11] == typesupport.type_hash(TOPICS["/" + topic], "jazzy") and p[12] == ("::,100:,:,:,," if topic == "tf" else "::,10:,:,:,,")
    # each publisher's GID in its attachments is the XXH3-128 of its token
    gids = {key: rmw.parse_attachment(att).gid for key, _p, att in mirrored["samples"]}
    for token in tokens:
        p = token.split("/")
        if p[5] == "MP":
            topic = "/" + p[9][1:].replace("%", "/")
            assert gids[key_of(topic, TOPICS[topic])] == rmw.gid_of(token)


def test_the_rosbag_export_reads_back_with_rosbags_and_mcap_ros2(mirrored):
    m = mirrored
    run_log = m["run"].out / "run.mcap"
    bag = m["tmp"] / "bag"
    r = run_cli(["rosbag", str(run_log), "--out", str(bag)], timeout=120)
    assert r.returncode == 0, r.stderr
    ticks = m["log"].trace.ticks
    counts = collections.Counter()
    first_odom = None
    with AnyReader([bag]) as reader:
        for conn, t_ns, raw in reader.messages():
            counts[conn.topic] += 1
            if conn.topic == "/robot2/odom" and first_odom is None:
                first_odom = reader.deserialize(raw, conn.msgtype)
                assert t_ns == 0
    for i in range(1, N + 1):
        assert counts[f"/robot{i}/odom"] == ticks + 1 and counts[f"/robot{i}/cmd_vel"] == ticks
    assert counts["/tf"] == counts["/clock"] == counts["/leader/odom"] == ticks + 1
    assert first_odom.pose.pose.position.x == m["log"].trace.poses[0, 1, 0]
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap" and meta["message_count"] == sum(counts.values())
    topics = {t["topic_metadata"]["name"]: t["topic_metadata"] for t in meta["topics_with_message_count"]}
    assert topics["/robot1/cmd_vel"]["type"] == TWIST and topics["/tf"]["serialization_format"] == "cdr"
    assert topics["/robot1/odom"]["type_description_hash"] == typesupport.type_hash(ODOMETRY, "jazzy")
    assert topics["/tf"]["offered_qos_profiles"][0]["depth"] == 100
    (mcap_file,) = bag.glob("*.mcap")
    applied = m["log"].trace.applied
    with open(mcap_file, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        seen = 0
        for schema, channel, _msg, decoded in reader.iter_decoded_messages(topics=["/robot3/cmd_vel"]):
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            assert (decoded.linear.x, decoded.angular.z) == tuple(applied[seen, 2])
            seen += 1
        assert seen == ticks


def test_run_with_ros2_mirrors_with_its_options(tmp_path):
    scenario = write_short_scenario(tmp_path / "paper.toml", duration=1.0)
    run = CosimRun(scenario, tmp_path / "run", deadline=30.0,
                   extra=(*STARTUP, "--ros2", "--domain", "7", "--namespace", "fleet/r{i}", "--distro", "humble", "--publish-cmd-vel"))
    observer = None
    try:
        observer = Observer(run.endpoint, domain=7)
        assert run.wait(240) == 0, run.stdout + run.stderr
        assert "warning: --publish-cmd-vel" in run.stderr
        keys = collections.Counter(k for k, _p, _a in observer.settle())
    finally:
        if observer is not None:
            observer.close()
        run.kill_everything()
    log = (tmp_path / "run" / "logs" / "ros2.log").read_text()
    assert "final pose published" in log, log
    for i in range(1, N + 1):
        assert keys[f"7/fleet/r{i}/cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported"] > 0, keys
        assert keys[f"7/fleet/r{i}/odom/nav_msgs::msg::dds_::Odometry_/TypeHashNotSupported"] > 0, keys
    summary = run.summary()
    assert {(p["role"], p["exit_code"]) for p in summary["processes"]} >= {("ros2", 0)}
    assert np.isfinite(summary["final_formation_error"])


def test_a_secure_run_lets_the_bridge_publish_ros2_keys_and_nothing_of_the_run(tmp_path):
    """With --secure credentials, the router's rules let the ros2 identity use the ROS 2 keys (a ROS 2
    system joins with the same credentials) and drop whatever it puts on the run's keys."""
    from chatterfree.orchestrator.launch.plan import plan
    from chatterfree.orchestrator.launch.swarm import Swarm
    from chatterfree.transport import keys
    from chatterfree.transport.session import SecureIdentity
    from support.secure import client, credentials, tls_endpoint

    scenario = write_short_scenario(tmp_path / "paper.toml", duration=2.0)
    run, ep = "sec-ros2", tls_endpoint()
    creds = credentials(tmp_path / "creds", run, N)
    services = plan(str(scenario), N, run=run, connect=ep, listen=ep, out=str(tmp_path / "out"), startup_timeout=120, figures=False,
                    secure=str(creds), ros2=())
    swarm = Swarm(tmp_path)
    links = []
    ros = None
    try:
        swarm.start(services[:1])  # serve: the router
        watcher = client(ep, run, creds / "viewer", open_timeout=60)
        links.append(watcher)
        seen: list[bytes] = []
        watcher.session.declare_subscriber(keys.all_keys(run), lambda s: seen.append(s.payload.to_bytes()))
        ros = open_session(mode="client", connect=[ep], secure=SecureIdentity.from_dir(creds / "ros2"), open_timeout=30)
        ros_seen = collections.Counter()
        ros_sub = ros.declare_subscriber("0/**", lambda s: ros_seen.update([str(s.key_expr)]))
        forger = client(ep, run, creds / "ros2")
        links.append(forger)
        marker = b"forged-by-ros2"
        for topic in ("clock", "applied", "done", "control/1", "inject", "report/ros2/0"):
            forger.put(f"{keys.prefix(run)}/{topic}", marker)
        swarm.start(services[1:])
        codes = swarm.wait(300)
        time.sleep(0.5)
        for topic in ("clock", "inject"):
            forger.put(f"{keys.prefix(run)}/{topic}", marker)
        ros_sub.undeclare()
    finally:
        swarm.kill()
        for link in links:
            link.close()
        if ros is not None:
            ros.close()
    logs = swarm.logs()
    assert all(c == 0 for c in codes.values()), (codes, logs)
    assert "final pose published" in logs["ros2"], logs["ros2"]
    for i in range(1, N + 1):
        assert ros_seen[key_of(f"/robot{i}/odom", ODOMETRY)] > 0, ros_seen
    assert ros_seen[key_of("/clock", CLOCK)] > 0
    assert seen and not any(p.startswith(marker) for p in seen), "the router must drop the ros2 identity's puts on the run's keys"
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["completed"] and summary["intrusions"] == []
