"""rmw_zenoh, in and out. The contract is checked against values published by ROS 2 itself (the rmw_zenoh
design document's example keys and tokens, the RIHS01 hash rosidl generates for
vision_msgs/msg/Detection2DArray, the attachment's byte layout); then a test client plays a ROS 2 robot
(CDR images and odometry on rmw_zenoh keys, with the attachment) into a real agent, and another plays a
ROS 2 node subscribing to the anomalies topic and CDR-decoding it."""

from __future__ import annotations

import struct
import threading
import time

import cv2
import numpy as np
import pytest
from conftest import base_pose, view

from fleet import bus, keys, messages, ros
from fleet.geometry import Pose

# From ros2/rmw_zenoh docs/design.md (examples of demo_nodes_cpp's talker / chatter)
CHATTER_KEY = ("0/chatter/std_msgs::msg::dds_::String_/"
               "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18")
TALKER_TOKEN = ("@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
                "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,")
LISTENER_NODE = "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
# rosidl_generator_c's type hash of vision_msgs/msg/Detection2DArray (vision_msgs 4.x)
DETECTIONS_HASH = "RIHS01_214274120007f4a683866481336b70310268cfa107aebe9d594a6acf75bda968"
TIME_HASH = "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197"


def test_keys_tokens_and_type_hashes_are_rmw_zenohs():
    assert ros.topic_key(0, "/chatter", "std_msgs/msg/String") == CHATTER_KEY
    assert ros.parse_topic_key(CHATTER_KEY) == ros.TopicKey(0, "/chatter", "std_msgs/msg/String", CHATTER_KEY[-71:])
    assert ros.topic_key(0, "/robot1/chatter", "std_msgs/msg/String").startswith("0/robot1/chatter/std_msgs::msg")
    assert ros.entity_token(2, "8b20917502ee955ac4476e0266340d5c", 0, 10, "MP", "talker", "/chatter",
                            "std_msgs/msg/String", qos="::,7:,:,:,,") == TALKER_TOKEN
    assert ros.node_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener") == LISTENER_NODE
    assert ros.rihs01("vision_msgs/msg/Detection2DArray") == DETECTIONS_HASH
    assert ros.rihs01("builtin_interfaces/msg/Time") == TIME_HASH
    assert ros.dds_type("sensor_msgs/msg/CompressedImage") == "sensor_msgs::msg::dds_::CompressedImage_"
    for bad in ("chatter", "/front/1cam", "/a//b", "/a-b"):
        with pytest.raises(ros.RosContractError):
            ros.check_topic(bad)
    assert ros.ros_name("r-1.a") == "r_1_a" and ros.ros_name("7x") == "_7x"


def test_attachment_is_seq_stamp_and_gid_as_rmw_zenoh_lays_it_out():
    gid = bytes(range(100, 116))
    data = ros.encode_attachment(41, 1_765_000_000_123_456_789, gid)
    assert len(data) == 33 and struct.unpack("<qqB16s", data) == (41, 1_765_000_000_123_456_789, 16, gid)
    assert ros.decode_attachment(data) == ros.Attachment(41, 1_765_000_000_123_456_789, gid)
    for bad in (None, b"", b"\x93garbage", data[:20], messages.attachment(3, "r1")):
        assert ros.decode_attachment(bad) is None


class RosRobot:
    """A ROS 2 robot as rmw_zenoh puts it on the wire: CDR on typed keys, every put with an attachment."""

    def __init__(self, session, domain: int = 0) -> None:
        self.s, self.domain = session, domain
        self.pubs: dict[str, tuple] = {}
        self.T = ros.typestore().types

    def declare(self, topic: str, msgtype: str) -> str:
        k = ros.topic_key(self.domain, topic, msgtype)
        if k not in self.pubs:
            self.pubs[k] = [self.s.declare_publisher(k), 0, ros.new_gid()]
        return k

    def matched(self) -> bool:
        """Every publisher knows a subscriber (a put before that is not sent)."""
        return all(p[0].matching_status.matching for p in self.pubs.values())

    def put(self, topic: str, msgtype: str, msg, seq: int | None = None) -> None:
        p = self.pubs[self.declare(topic, msgtype)]
        n = p[1] if seq is None else seq
        p[0].put(ros.serialize(msg, msgtype), attachment=ros.encode_attachment(n, time.time_ns(), p[2]))
        p[1] = n + 1

    def header(self, stamp_ns: int, frame: str):
        return self.T["std_msgs/msg/Header"](self.T["builtin_interfaces/msg/Time"](stamp_ns // 10**9, stamp_ns % 10**9),
                                             frame)

    def close(self) -> None:
        for p in self.pubs.values():
            p[0].undeclare()


def _wait_until(pred, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_agent_takes_a_live_rmw_zenoh_robot(router, write_fleet, collect):
    from agents import agent
    from agents.ros2_live import Ros2Source

    conf = write_fleet(router.endpoint, ["r1"])
    src = Ros2Source("ros2:/front/image_raw/compressed", "/front/image_raw/compressed", pose_topic="/odom")
    stop = threading.Event()
    t = threading.Thread(target=agent.main, args=(conf, "r1", src),
                         kwargs=dict(agent_conf={"frame_congestion": "block"}, stop_event=stop))
    sent_jpeg, sent_pose = [], []
    with bus.open_session(bus.client_of(conf.bus)) as robot_s, bus.open_session(bus.client_of(conf.bus)) as fleet_s:
        frames = collect(fleet_s, keys.image(conf.site, "r1", "front"), messages.Frame)
        poses = collect(fleet_s, keys.pose(conf.site, "r1"), messages.PoseMsg)
        robot = RosRobot(robot_s)
        T = robot.T
        t.start()
        try:
            for topic, typ in (("/odom", "nav_msgs/msg/Odometry"), ("/tf", "tf2_msgs/msg/TFMessage"),
                               ("/front/image_raw/compressed", "sensor_msgs/msg/CompressedImage"),
                               ("/front/image_raw/compressed", "std_msgs/msg/String")):
                robot.declare(topic, typ)
            assert _wait_until(robot.matched), "the agent never subscribed"
            t0 = 300 * 10**9
            tf = T["geometry_msgs/msg/TransformStamped"](
                robot.header(t0, "map"), "odom", T["geometry_msgs/msg/Transform"](
                    T["geometry_msgs/msg/Vector3"](0.5, 0.0, 0.0),
                    T["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0)))
            robot.put("/tf", "tf2_msgs/msg/TFMessage", T["tf2_msgs/msg/TFMessage"]([tf]))
            robot.put("/front/image_raw/compressed", "std_msgs/msg/String", T["std_msgs/msg/String"]("not an image"))
            time.sleep(0.3)  # the transform is in before the first pose
            zeros = np.zeros(36)
            for i in range(20):
                ns = t0 + i * 50_000_000
                p = base_pose(0.05 * i)
                pose = T["geometry_msgs/msg/Pose"](T["geometry_msgs/msg/Point"](p.position[0] - 0.5, *p.position[1:]),
                                                   T["geometry_msgs/msg/Quaternion"](*p.orientation))
                twist = T["geometry_msgs/msg/Twist"](T["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0),
                                                     T["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0))
                odom = T["nav_msgs/msg/Odometry"](robot.header(ns, "odom"), "base_link",
                                                  T["geometry_msgs/msg/PoseWithCovariance"](pose, zeros),
                                                  T["geometry_msgs/msg/TwistWithCovariance"](twist, zeros))
                robot.put("/odom", "nav_msgs/msg/Odometry", odom, seq=i + (i >= 10))  # one gap in the sequence
                sent_pose.append((ns / 1e9, p))
                if i % 4 == 0:
                    ok, buf = cv2.imencode(".jpg", view(0.05 * i), [cv2.IMWRITE_JPEG_QUALITY, 90])
                    robot.put("/front/image_raw/compressed", "sensor_msgs/msg/CompressedImage",
                              T["sensor_msgs/msg/CompressedImage"](robot.header(ns, "front_optical"), "jpeg",
                                                                   np.frombuffer(buf.tobytes(), np.uint8)))
                    sent_jpeg.append((ns / 1e9, buf.tobytes()))
                time.sleep(0.05)
            assert frames.wait_for(lambda x: len(x) >= 5, 10) and poses.wait_for(lambda x: len(x) >= 20, 10)
        finally:
            stop.set()
            t.join(20)
            robot.close()
    assert not t.is_alive()
    got = frames.snapshot()
    assert [(f.stamp, f.data) for f in got] == sent_jpeg  # header stamps, the robot's JPEG bytes
    assert [f.seq for f in got] == list(range(5))
    pp = poses.snapshot()
    assert [p.stamp for p in pp] == [s for s, _ in sent_pose]
    assert all(np.abs(a.pose.matrix() - b.matrix()).max() < 1e-9 for a, (_, b) in zip(pp, sent_pose, strict=True))
    assert src.counts.lost == 1 and src.counts.no_attachment == 0 and src.counts.bad == 1


def test_ros2_source_refuses_bad_topics():
    from agents.sources import SourceError, open_source

    with pytest.raises(SourceError, match="needs --pose-topic"):
        open_source("ros2:/front/image_raw")
    with pytest.raises(SourceError, match="expected a fully qualified ROS 2 name"):
        open_source("ros2:front-cam/image:pose_topic=/odom")


def test_anomalies_reach_a_ros2_subscriber_as_detection2darray(router, write_fleet):
    from fleet.report import Region, Report
    from monitor import ros2_out

    conf = write_fleet(router.endpoint, ["r-1"])
    stop, ready = threading.Event(), threading.Event()
    t = threading.Thread(target=ros2_out.main, args=(conf, stop), kwargs=dict(domain=0, ready_event=ready))
    key = f"0/fleetwatch/r_1/front/anomalies/vision_msgs::msg::dds_::Detection2DArray_/{DETECTIONS_HASH}"
    got, lock = [], threading.Lock()

    def on_sample(sample) -> None:
        with lock:
            got.append((str(sample.key_expr), sample.payload.to_bytes(), sample.attachment.to_bytes()))

    cam_pose = Pose((1.0, 2.0, 1.2), (-0.5, 0.5, -0.5, 0.5))
    reports = [
        messages.AnomalyReport("r-1", "front", 1765000000.25, 7, "d1", Report(
            "ok", regions=[Region(kind="added", source="segment", bbox=(10, 20, 50, 80), score=0.9),
                              Region(kind="missing", source="change", bbox=(100, 40, 140, 60), score=0.6)],
            image_size=(320, 240)), camera_pose=cam_pose),
        messages.AnomalyReport("r-1", "front", 1765000000.45, 8, "d1", Report("ok", image_size=(320, 240))),
        messages.AnomalyReport("r-1", "front", 1765000000.65, 9, "d1", Report("cannot_compare", reason="no reference")),
    ]
    with bus.open_session(bus.client_of(conf.bus)) as node, bus.open_session(bus.client_of(conf.bus)) as det:
        sub = node.declare_subscriber(key, on_sample)  # a ROS node already listening when ros2-out starts
        t.start()
        try:
            assert ready.wait(20)
            pub = det.declare_publisher(keys.anomalies(conf.site, "r-1", "front"))
            assert _wait_until(lambda: pub.matching_status.matching)
            t_put = time.time_ns()
            for r in reports:
                pub.put(messages.encode(r), attachment=messages.attachment(r.seq, "d1"))
            assert _wait_until(lambda: len(got) >= 2)
            time.sleep(0.3)
            tokens = sorted(str(r.ok.key_expr) for r in node.liveliness().get("@ros2_lv/0/**", timeout=2) if r.ok)
            pub.undeclare()
        finally:
            stop.set()
            t.join(20)
            sub.undeclare()
    assert len(got) == 2  # the cannot_compare report is not a detection
    msgs = [ros.deserialize(data, "vision_msgs/msg/Detection2DArray") for _k, data, _a in got]
    a, b = msgs
    assert (a.header.stamp.sec, a.header.stamp.nanosec, a.header.frame_id) == (1765000000, 250000000, "front")
    assert [(d.bbox.center.position.x, d.bbox.center.position.y, d.bbox.size_x, d.bbox.size_y) for d in a.detections] \
        == [(30.0, 50.0, 40.0, 60.0), (120.0, 50.0, 40.0, 20.0)]
    assert [(d.id, d.results[0].hypothesis.class_id, d.results[0].hypothesis.score) for d in a.detections] \
        == [("7/0", "added", 0.9), ("7/1", "missing", 0.6)]
    assert a.detections[0].results[0].pose.pose.position.x == 1.0 and b.detections.__len__() == 0
    atts = [ros.decode_attachment(att) for _k, _d, att in got]
    assert [x.seq for x in atts] == [0, 1] and atts[0].gid == atts[1].gid
    assert all(abs(x.stamp_ns - t_put) < 5e9 for x in atts)
    mp = [tok for tok in tokens if "/MP/" in tok]
    assert len(mp) == 1 and mp[0].endswith(f"/fleetwatch/%fleetwatch%r_1%front%anomalies/"
                                           f"vision_msgs::msg::dds_::Detection2DArray_/{DETECTIONS_HASH}/::,10:,:,:,,")
    assert any(tok.endswith("/0/0/NN/%/%/fleetwatch") for tok in tokens)


def test_agent_takes_a_dds_robot_through_zenoh_bridge_ros2dds(router, write_fleet, collect):
    """The bridge's layout: topic keys without types or attachment, types in its publisher tokens."""
    from agents import agent
    from agents.ros2_live import Ros2Source

    assert ros.parse_bridge_token(ros.bridge_token("abc", "/bot1/odom", "nav_msgs/msg/Odometry")) \
        == ("/bot1/odom", "nav_msgs/msg/Odometry")
    assert ros.parse_bridge_token(TALKER_TOKEN) is None
    conf = write_fleet(router.endpoint, ["r1"])
    src = Ros2Source("ros2:bridge", "/bot1/front/image_raw/compressed", pose_topic="/bot1/pose", keys="bridge")
    stop = threading.Event()
    t = threading.Thread(target=agent.main, args=(conf, "r1", src),
                         kwargs=dict(agent_conf={"frame_congestion": "block"}, stop_event=stop))
    T = ros.typestore().types
    with bus.open_session(bus.client_of(conf.bus)) as bridge_s, bus.open_session(bus.client_of(conf.bus)) as fleet_s:
        frames = collect(fleet_s, keys.image(conf.site, "r1", "front"), messages.Frame)
        poses = collect(fleet_s, keys.pose(conf.site, "r1"), messages.PoseMsg)
        zid = str(bridge_s.info.zid())
        tokens = [bridge_s.liveliness().declare_token(ros.bridge_token(zid, topic, typ)) for topic, typ in (
            ("/bot1/front/image_raw/compressed", "sensor_msgs/msg/CompressedImage"),
            ("/bot1/pose", "geometry_msgs/msg/PoseStamped"))]
        img_pub = bridge_s.declare_publisher("bot1/front/image_raw/compressed")
        pose_pub = bridge_s.declare_publisher("bot1/pose")
        t.start()
        try:
            assert _wait_until(lambda: img_pub.matching_status.matching and pose_pub.matching_status.matching)
            time.sleep(0.3)  # the tokens' history reaches the source
            sent = []
            for i in range(3):
                ns = 400 * 10**9 + i * 200_000_000
                hdr = T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](ns // 10**9, ns % 10**9), "map")
                p = base_pose(0.1 * i)
                pose_pub.put(ros.serialize(T["geometry_msgs/msg/PoseStamped"](hdr, T["geometry_msgs/msg/Pose"](
                    T["geometry_msgs/msg/Point"](*p.position), T["geometry_msgs/msg/Quaternion"](*p.orientation))),
                    "geometry_msgs/msg/PoseStamped"))
                ok, buf = cv2.imencode(".jpg", view(0.1 * i), [cv2.IMWRITE_JPEG_QUALITY, 90])
                jpeg = np.frombuffer(buf.tobytes(), np.uint8)
                cam_hdr = T["std_msgs/msg/Header"](hdr.stamp, "front_optical")
                img = T["sensor_msgs/msg/CompressedImage"](cam_hdr, "jpeg", jpeg)
                img_pub.put(ros.serialize(img, "sensor_msgs/msg/CompressedImage"))
                sent.append((ns / 1e9, buf.tobytes(), p))
                time.sleep(0.2)
            assert frames.wait_for(lambda x: len(x) >= 3, 10) and poses.wait_for(lambda x: len(x) >= 3, 10)
        finally:
            stop.set()
            t.join(20)
            img_pub.undeclare()
            pose_pub.undeclare()
            for tok in tokens:
                tok.undeclare()
    assert [(f.stamp, f.data) for f in frames.snapshot()] == [(s, d) for s, d, _p in sent]
    assert all(np.abs(a.pose.matrix() - p.matrix()).max() < 1e-9
               for a, (_s, _d, p) in zip(poses.snapshot(), sent, strict=True))
    assert src.counts.no_attachment == 0 and src.counts.bad == 0
