"""ROS bags as sources. The bags are real: written here with rosbags' own writers (ROS 2 sqlite3 and mcap
storage, a single ROS 2 ``.mcap`` file, ROS 1 ``.bag``), laid out as a robot logs them — raw and
compressed images at 5 Hz with receive times later than their header stamps, odometry at 20 Hz in
``odom``, ``map → odom`` on ``/tf``, a two-hop camera mounting on ``/tf_static``, CameraInfo. They must read
as the run they were made from, replay into the bus with the same reports as the same run in fleetwatch's
native format, import as a clean run the store serves, and fail clearly on bad input."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from conftest import base_pose, diff_pipeline, fleet_toml, paste, view

from fleet.geometry import CameraModel, Pose

FLEETWATCH = [sys.executable, "-m", "fleetwatch"]
SIZE = (320, 240)
MODEL = CameraModel(320, 240, 250.0, 250.0, 160.0, 120.0)  # fleet_toml's camera at 320×240
EXTRINSICS = Pose((0.2, 0.0, 1.2), (-0.5, 0.5, -0.5, 0.5))  # fleet_toml's mounting
T0_NS = 200 * 10**9
DURATION_S = 3
SPEED = 0.5  # m/s sideways
MAP_ODOM = (0.5, 0.0, 0.0)  # odom's origin in the map
OBJECT = (120, 80, 200, 160)  # pasted into query frames 5..9
STORAGES = ("sqlite3", "mcap", "mcap-file", "ros1")
RAW, COMPRESSED = "/front/image_raw", "/front/image_raw/compressed"


def _stamp(i: int, hz: int) -> int:
    return T0_NS + i * 10**9 // hz


def _sec(ns: int) -> float:
    """As a reader computes a header stamp: sec + 1e-9 nanosec."""
    return float(ns // 10**9) + 1e-9 * float(ns % 10**9)


def frame_image(k: int, query: bool) -> np.ndarray:
    img = view(SPEED * k / 5, SIZE)
    return paste(img, OBJECT) if query and 5 <= k <= 9 else img


def jpeg(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buf.tobytes()


class _Bag:
    """rosbags' writers behind one interface: ROS 2 (sqlite3 | mcap) or ROS 1."""

    def __init__(self, path: Path, storage: str) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.ros1 = storage == "ros1"
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if self.ros1:
            from rosbags.rosbag1 import Writer
            from rosbags.typesys import get_types_from_msg

            # rosbags' Noetic store has no tf2_msgs: register it from its .msg text, as ROS 1 defines it
            self.ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                                "tf2_msgs/msg/TFMessage"))

            self.w = Writer(path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            self.w = Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3 if storage == "sqlite3"
                            else StoragePlugin.MCAP)
        self.conns: dict[str, Any] = {}
        self.seq = 0

    def __enter__(self) -> _Bag:
        self.w.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.w.close()

    def m(self, name: str, *args: Any, **kw: Any) -> Any:
        return self.ts.types[name](*args, **kw)

    def header(self, ns: int, frame: str) -> Any:
        t = self.m("builtin_interfaces/msg/Time", ns // 10**9, ns % 10**9)
        self.seq += 1
        args = (self.seq, t, frame) if self.ros1 else (t, frame)  # ROS 1 headers carry a seq
        return self.m("std_msgs/msg/Header", *args)

    def write(self, topic: str, msgtype: str, msg: Any, t_ns: int) -> None:
        if topic not in self.conns:
            self.conns[topic] = self.w.add_connection(topic, msgtype, typestore=self.ts)
        data = self.ts.serialize_ros1(msg, msgtype) if self.ros1 else self.ts.serialize_cdr(msg, msgtype)
        self.w.write(self.conns[topic], t_ns, data)

    def tf(self, ns: int, parent: str, child: str, pose: Pose) -> Any:
        return self.m("geometry_msgs/msg/TransformStamped", self.header(ns, parent), child, self.m(
            "geometry_msgs/msg/Transform", self.m("geometry_msgs/msg/Vector3", *pose.position),
            self.m("geometry_msgs/msg/Quaternion", *pose.orientation)))


def write_bag(path: Path, storage: str, *, query: bool = False, images: bool = True, tf_static: bool = True,
              map_odom: bool = True, extra: tuple[str, ...] = (), depth: bool = False, pose_type: str = "odom",
              raw_encoding: str = "rgb8", pose_frame: str | None = None) -> Path:
    """The corridor run as a robot's bag (see the module docstring); returns what to open."""
    bag_path = path.with_suffix(".bag") if storage == "ros1" else path
    with _Bag(bag_path, storage) as b:
        if tf_static:  # base_link → front_link → front_optical: the mounting in two hops
            b.write("/tf_static", "tf2_msgs/msg/TFMessage", b.m("tf2_msgs/msg/TFMessage", [
                b.tf(T0_NS, "base_link", "front_link", Pose(EXTRINSICS.position)),
                b.tf(T0_NS, "front_link", "front_optical", Pose((0.0, 0.0, 0.0), EXTRINSICS.orientation))]), T0_NS)
        zeros = np.zeros(36)
        for i in range(DURATION_S * 20 + 1):
            ns = _stamp(i, 20)
            if map_odom and i % 10 == 0:
                b.write("/tf", "tf2_msgs/msg/TFMessage",
                        b.m("tf2_msgs/msg/TFMessage", [b.tf(ns, "map", "odom", Pose(MAP_ODOM))]), ns)
            p = base_pose(SPEED * i / 20)
            pose = b.m("geometry_msgs/msg/Pose",
                       b.m("geometry_msgs/msg/Point", *(np.subtract(p.position, MAP_ODOM) if map_odom else p.position)),
                       b.m("geometry_msgs/msg/Quaternion", *p.orientation))
            twist = b.m("geometry_msgs/msg/Twist", b.m("geometry_msgs/msg/Vector3", 0.0, 0.0, 0.0),
                        b.m("geometry_msgs/msg/Vector3", 0.0, 0.0, 0.0))
            frame = pose_frame or ("odom" if map_odom else "map")
            if pose_type == "odom":
                b.write("/odom", "nav_msgs/msg/Odometry", b.m(
                    "nav_msgs/msg/Odometry", b.header(ns, frame), "base_link",
                    b.m("geometry_msgs/msg/PoseWithCovariance", pose, zeros),
                    b.m("geometry_msgs/msg/TwistWithCovariance", twist, zeros)), ns + 2_000_000)
            elif pose_type == "pose":
                b.write("/pose", "geometry_msgs/msg/PoseStamped",
                        b.m("geometry_msgs/msg/PoseStamped", b.header(ns, frame), pose), ns + 2_000_000)
            else:
                b.write("/pose", "geometry_msgs/msg/PoseWithCovarianceStamped", b.m(
                    "geometry_msgs/msg/PoseWithCovarianceStamped", b.header(ns, frame),
                    b.m("geometry_msgs/msg/PoseWithCovariance", pose, zeros)), ns + 2_000_000)
            if i % 4 or not images:
                continue
            k = i // 4
            if k >= DURATION_S * 5:
                continue
            img = frame_image(k, query)
            late = ns + 80_000_000  # logged 80 ms after capture, after the next odometry
            raw = {"rgb8": img[:, :, ::-1], "bgr8": img, "mono8": img[:, :, 1]}[raw_encoding]
            step = SIZE[0] * (1 if raw_encoding == "mono8" else 3)
            b.write(RAW, "sensor_msgs/msg/Image", b.m(
                "sensor_msgs/msg/Image", b.header(ns, "front_optical"), SIZE[1], SIZE[0], raw_encoding, 0, step,
                np.ascontiguousarray(raw).reshape(-1)), late)
            b.write(COMPRESSED, "sensor_msgs/msg/CompressedImage", b.m(
                "sensor_msgs/msg/CompressedImage", b.header(ns, "front_optical"), "jpeg",
                np.frombuffer(jpeg(img), np.uint8)), late)
            if depth:
                d = np.full(SIZE[0] * SIZE[1] * 2, 7, np.uint8)
                b.write("/front/depth", "sensor_msgs/msg/Image", b.m(
                    "sensor_msgs/msg/Image", b.header(ns, "front_optical"), SIZE[1], SIZE[0], "16UC1", 0,
                    SIZE[0] * 2, d), late)
            k9 = np.array([250.0, 0, 160.0, 0, 250.0, 120.0, 0, 0, 1])
            p12 = np.array([250.0, 0, 160.0, 0, 0, 250.0, 120.0, 0, 0, 0, 1, 0])
            roi = b.m("sensor_msgs/msg/RegionOfInterest", 0, 0, 0, 0, False)
            b.write("/front/camera_info", "sensor_msgs/msg/CameraInfo", b.m(
                "sensor_msgs/msg/CameraInfo", b.header(ns, "front_optical"), SIZE[1], SIZE[0], "plumb_bob",
                np.array([0.01, 0, 0, 0, 0]), k9, np.eye(3).reshape(-1), p12, 0, 0, roi), late)
        for topic in extra:
            b.write(topic, "std_msgs/msg/String", b.m("std_msgs/msg/String", "hello"), T0_NS)
    if storage == "mcap-file":  # not a storage of its own: the mcap storage's file, opened alone
        return next(bag_path.glob("*.mcap"))
    return bag_path


def _storage(s: str) -> str:
    return "mcap" if s == "mcap-file" else s


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("bags")
    out = {}
    for s in STORAGES:
        p = write_bag(d / f"clean_{s}", _storage(s))
        out[s] = next(p.glob("*.mcap")) if s == "mcap-file" else p
    return out


def _expected_poses() -> list[tuple[float, Pose]]:
    return [(_sec(_stamp(i, 20)), base_pose(SPEED * i / 20)) for i in range(DURATION_S * 20 + 1)]


def _same_pose(a: Pose, b: Pose, tol: float = 1e-9) -> bool:
    return bool(np.abs(a.matrix() - b.matrix()).max() < tol)


@pytest.mark.parametrize("topic", [RAW, COMPRESSED])
@pytest.mark.parametrize("storage", STORAGES)
def test_each_storage_reads_as_the_run_it_was_made_from(bags, storage, topic):
    from agents.rosbag import RosbagSource
    from fleet.source import ImageEvent, PoseEvent

    src = RosbagSource("t", bags[storage], image_topic=topic)
    events = list(src.events())
    assert [e.stamp for e in events] == sorted(e.stamp for e in events)  # header-stamp order
    poses = [e for e in events if isinstance(e, PoseEvent)]
    frames = [e for e in events if isinstance(e, ImageEvent)]
    want = _expected_poses()
    assert [p.stamp for p in poses] == [w[0] for w in want]
    assert all(_same_pose(p.pose, w[1]) for p, w in zip(poses, want, strict=True))  # map → odom → base_link
    assert [f.stamp for f in frames] == [_sec(_stamp(k * 4, 20)) for k in range(DURATION_S * 5)]  # not receive times
    for k, f in enumerate(frames):
        img = frame_image(k, False)
        if topic == COMPRESSED:  # the JPEG is passed on untouched
            assert f.encoding == "jpeg" and f.data == jpeg(img) and (f.width, f.height) == SIZE
        else:  # rgb8 → BGR, exactly
            assert np.array_equal(f.bgr(), img)
    model, ext = src.cameras["front"]
    assert model == MODEL and _same_pose(ext, EXTRINSICS)  # base_link → front_link → front_optical
    assert src.distortion == {"model": "plumb_bob", "coefficients": [0.01, 0.0, 0.0, 0.0, 0.0]}


@pytest.mark.parametrize("pose_type, raw_encoding", [("pose", "bgr8"), ("pose_cov", "mono8")])
def test_pose_types_and_raw_encodings(tmp_path, pose_type, raw_encoding):
    """PoseStamped / PoseWithCovarianceStamped already in the map (no /tf needed); bgr8 and mono8 images."""
    from agents.rosbag import RosbagSource
    from fleet.source import ImageEvent, PoseEvent

    bag = write_bag(tmp_path / "b", "sqlite3", map_odom=False, pose_type=pose_type, raw_encoding=raw_encoding)
    src = RosbagSource("t", bag, image_topic=RAW)
    assert src.selection.pose.name == "/pose" and src.pose_frame == "map" and src.base_frame == "base_link"
    events = list(src.events())
    poses = [e for e in events if isinstance(e, PoseEvent)]
    assert all(_same_pose(p.pose, w[1]) for p, w in zip(poses, _expected_poses(), strict=True))
    frames = [e for e in events if isinstance(e, ImageEvent)]
    for k, f in enumerate(frames):
        img = frame_image(k, False)
        want = img if raw_encoding == "bgr8" else np.repeat(img[:, :, 1:2], 3, axis=2)
        assert np.array_equal(f.bgr(), want)
    assert len(frames) == 15


def test_ambiguous_topics_are_listed_and_bag_info_shows_the_choice(bags, capsys):
    from agents.rosbag import BagError, RosbagSource
    from fleetwatch.cli import main

    with pytest.raises(BagError, match="2 image topics, choose one with --image-topic") as e:
        RosbagSource("t", bags["mcap"])
    assert RAW in str(e.value) and COMPRESSED in str(e.value)
    assert main(["bag", "info", str(bags["sqlite3"])]) == 0
    out = capsys.readouterr().out
    rows = {p[0]: (p[1], int(p[2])) for p in (ln.split() for ln in out.splitlines()) if len(p) == 3 and p[0][0] == "/"}
    assert rows == {RAW: ("sensor_msgs/msg/Image", 15), COMPRESSED: ("sensor_msgs/msg/CompressedImage", 15),
                    "/front/camera_info": ("sensor_msgs/msg/CameraInfo", 15), "/odom": ("nav_msgs/msg/Odometry", 61),
                    "/tf": ("tf2_msgs/msg/TFMessage", 7), "/tf_static": ("tf2_msgs/msg/TFMessage", 1)}
    assert "cannot read it as is" in out and "2 image topics" in out
    assert main(["bag", "info", str(bags["ros1"]), "--image-topic", COMPRESSED]) == 0
    out = capsys.readouterr().out
    assert "ROS 1" in out and "camera front: /front/image_raw/compressed" in out
    assert "of base_link in odom → base base_link in map" in out


def test_depth_topics_are_not_candidates(tmp_path):
    from agents.rosbag import BagError, RosbagSource

    bag = write_bag(tmp_path / "b", "mcap", depth=True)
    with pytest.raises(BagError) as e:
        RosbagSource("t", bag)  # raw + compressed are candidates, the 16UC1 depth is not
    assert "2 image topics" in str(e.value) and "/front/depth" not in str(e.value)
    with pytest.raises(BagError, match="/front/depth carries depth images .16UC1."):
        RosbagSource("t", bag, image_topic="/front/depth")


def _import(bag: Path, out: Path, cfg: Path, *flags: str) -> subprocess.CompletedProcess:
    return subprocess.run([*FLEETWATCH, "store", "import", str(bag), "--robot", "r1", "--out", str(out),
                           "--config", str(cfg), *flags], capture_output=True, text=True, timeout=120)


@pytest.fixture
def cfg(tmp_path) -> Path:
    p = tmp_path / "fleet.toml"
    p.write_text(fleet_toml("tcp/127.0.0.1:1", ["r1"], site="t"))
    return p


def _truncate(bag: Path) -> Path:
    f = bag if bag.is_file() else next(x for x in bag.iterdir() if x.suffix in (".mcap", ".db3"))
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    return bag


@pytest.mark.parametrize("case, make, flags, message", [
    ("no images", lambda p: write_bag(p, "mcap", images=False), (),
     "no image topic (sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage); topics:"),
    ("unknown type", lambda p: write_bag(p, "sqlite3", extra=("/chatter",)), ("--image-topic", "/chatter"),
     "topic /chatter has message type std_msgs/msg/String, which fleetwatch cannot use as image"),
    ("no such topic", lambda p: write_bag(p, "ros1"), ("--image-topic", "/rear/image"), "no topic '/rear/image'"),
    ("missing mounting", lambda p: write_bag(p, "mcap", tf_static=False), ("--image-topic", RAW),
     "no transform from base frame 'base_link' to camera frame 'front_optical'"),
    ("missing map", lambda p: write_bag(p, "ros1", map_odom=False, pose_frame="odom"), ("--image-topic", RAW),
     "in frame 'odom' and there is no transform from 'map' to 'odom'"),
    ("truncated sqlite3", lambda p: _truncate(write_bag(p, "sqlite3")), ("--image-topic", RAW),
     "damaged or truncated?"),
    ("truncated mcap", lambda p: _truncate(write_bag(p, "mcap")), ("--image-topic", RAW), "damaged or truncated?"),
    ("truncated ros1", lambda p: _truncate(write_bag(p, "ros1")), ("--image-topic", RAW), "damaged or truncated?"),
])
def test_bad_bags_are_clear_errors_and_import_writes_nothing(tmp_path, cfg, case, make, flags, message):
    bag = make(tmp_path / "bad")
    out = tmp_path / "run.mcap"
    r = _import(bag, out, cfg, *flags)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and str(bag) in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not out.exists() and not out.with_name(out.name + ".partial").exists()
    for cmd in (["agent", "--robot", "r1", "--source", f"rosbag:{bag}"], ["replay", str(bag), "--as", "r1"]):
        r = subprocess.run([*FLEETWATCH, *cmd, "--config", str(cfg), *flags], capture_output=True, text=True,
                           timeout=60)  # cfg's router endpoint is closed: a bad bag is refused before the bus
        assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, (cmd, r.stderr)


def test_a_truncated_bag_is_refused_before_anything_is_written(tmp_path, cfg):
    """Truncated past its index: reading stops half-way; the import removes what it had written."""
    bag = write_bag(tmp_path / "b", "ros1")
    data = bag.read_bytes()
    bag.write_bytes(data[: int(len(data) * 0.8)])
    out = tmp_path / "run.mcap"
    r = _import(bag, out, cfg, "--image-topic", COMPRESSED)
    assert r.returncode == 2 and str(bag) in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not out.exists() and not list(tmp_path.glob("run.mcap*"))


def test_import_writes_a_clean_run_the_store_places_by_pose(bags, tmp_path, cfg):
    from store import mcap_io, serve

    out = tmp_path / "run.mcap"
    r = _import(bags["ros1"], out, cfg, "--image-topic", COMPRESSED)
    assert r.returncode == 0, r.stderr
    assert f"{out}: 15 frames, 61 poses" in r.stdout
    infos = mcap_io.read_camera_info(out)
    assert list(infos) == [("r1", "front")] and infos[("r1", "front")][0] == MODEL
    assert _same_pose(infos[("r1", "front")][1], EXTRINSICS)
    frames = [m for m in mcap_io.read_messages(out) if m.__class__.__name__ == "Frame"]
    assert [f.data for f in frames] == [jpeg(frame_image(k, False)) for k in range(15)]
    kfs = serve.load_run(out)
    assert len(kfs) == 15
    for k, kf in enumerate(kfs):
        assert _same_pose(kf.camera_pose, base_pose(SPEED * k / 5).compose(EXTRINSICS), 1e-6)
    with pytest.raises(serve.StoreError, match="is a ROS bag: convert it first"):
        serve.load_run(bags["mcap"])


def test_cli_replay_of_a_bag_publishes_header_stamps_and_the_jpeg_bytes(bags, router, tmp_path, collect):
    from fleet import bus, config, keys, messages

    cfg = tmp_path / "fleet.toml"
    cfg.write_text(fleet_toml(router.endpoint, ["r1"], site="t"))
    conf = config.load(cfg)
    with bus.open_session(bus.client_of(conf.bus)) as s:
        frames = collect(s, keys.image(conf.site, "r1", "front"), messages.Frame)
        poses = collect(s, keys.pose(conf.site, "r1"), messages.PoseMsg)
        r = subprocess.run([*FLEETWATCH, "replay", str(bags["sqlite3"]), "--rate", "max", "--config", str(cfg),
                            "--image-topic", COMPRESSED, "--wait-subscribers", "5"],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert frames.wait_for(lambda x: len(x) >= 15, 10) and poses.wait_for(lambda x: len(x) >= 61, 10)
    assert [f.stamp for f in frames.snapshot()] == [_sec(_stamp(k * 4, 20)) for k in range(15)]
    assert [f.data for f in frames.snapshot()] == [jpeg(frame_image(k, False)) for k in range(15)]
    assert [f.seq for f in frames.snapshot()] == list(range(15))
    assert all(_same_pose(p.pose, w[1]) for p, w in zip(poses.snapshot(), _expected_poses(), strict=True))


def test_sim_export_as_a_ros2_bag_reads_as_the_native_export(tmp_path, cfg):
    from agents.rosbag import RosbagSource
    from fleet import config
    from store.mcap_source import McapSource

    conf = config.load(cfg)
    native, bag = tmp_path / "native.mcap", tmp_path / "bag"
    common = ["--site", "demo", "--robot", "r1", "--frames", "4", "--config", str(cfg)]
    for extra in (["--out", str(native), "--wire-only"], ["--out", str(bag), "--format", "ros2-mcap"]):
        r = subprocess.run([*FLEETWATCH, "store", "export", *common, *extra], capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 0, r.stderr
    a = list(McapSource("n", str(native)).events())
    b = list(RosbagSource("b", bag).events())
    assert len(a) == len(b) and [type(x) for x in a] == [type(x) for x in b]
    for x, y in zip(a, b, strict=True):
        assert abs(x.stamp - y.stamp) < 1e-6
        if hasattr(x, "pose"):
            assert _same_pose(x.pose, y.pose)
        else:
            assert x.data == y.data and x.encoding == y.encoding == "jpeg"
    cam = conf.robot("r1").cameras[0]
    model, ext = RosbagSource("b", bag).cameras["front"]
    assert model == cam.intrinsics and _same_pose(ext, cam.extrinsics)
    r = subprocess.run([*FLEETWATCH, "store", "export", *common, "--out", str(bag), "--format", "ros2-sqlite3"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "exists already" in r.stderr


# --- end to end: the same run, native or as a bag of each storage, gives the same reports ----------------
def _native_query(path: Path) -> Path:
    """The query run of the bags in fleetwatch's own format: same JPEG bytes, stamps and poses."""
    from fleet.messages import Frame, PoseMsg
    from store.mcap_io import RunWriter

    with RunWriter(path, views=False) as w:
        w.write_camera_info("r1", "front", MODEL, EXTRINSICS, stamp=_sec(T0_NS))
        for i, (stamp, pose) in enumerate(_expected_poses()):
            w.write_pose(PoseMsg("r1", stamp, i, pose))
            if i % 4 == 0 and i // 4 < DURATION_S * 5:
                k = i // 4
                w.write_frame(Frame("r1", "front", stamp, k, "jpeg", *SIZE, jpeg(frame_image(k, True))))
    return path


def test_bag_replays_give_the_reports_of_the_native_run(tmp_path_factory, router, write_fleet, collect):
    from detector import service
    from fleet import bus, keys, messages
    from fleetwatch.rosbag_run import import_bag, replay_bag
    from store import replay, serve

    d = tmp_path_factory.mktemp("e2e")
    robots = {"native": "r1", "sqlite3": "r2", "mcap": "r3", "mcap-file": "r4", "ros1": "r5"}
    conf = write_fleet(router.endpoint, list(robots.values()), store="record_anomalies = false",
                       detector="delta = 0.2")
    clean = d / "clean.mcap"  # a clean run imported from a bag: what the store serves
    import_bag(conf, write_bag(d / "clean", "mcap"), "r1", clean, options={"image_topic": COMPRESSED})
    query = {s: write_bag(d / f"query_{s}", _storage(s), query=True) for s in STORAGES}
    stop, s_ready, d_ready = threading.Event(), threading.Event(), threading.Event()
    ts = [threading.Thread(target=serve.main, args=(conf, [clean], stop), kwargs=dict(
        ready_event=s_ready, pipeline_factory=diff_pipeline, serve_conf={"calibration_pairs": 4}))]
    ts[0].start()
    try:
        assert s_ready.wait(60)
        ts.append(threading.Thread(target=service.main, args=(conf, "d1", list(robots.values()), stop),
                                   kwargs=dict(ready_event=d_ready, pipeline_factory=diff_pipeline)))
        ts[1].start()
        assert d_ready.wait(60)
        with bus.open_session(bus.client_of(conf.bus)) as client:
            col = collect(client, keys.all_anomalies(conf.site), messages.AnomalyReport)
            # each replay's publishers are new: wait until they know the detector's subscription
            replay.replay(client, _native_query(d / "native.mcap"), conf.site, rate=2.0, wait_subscribers_s=5)
            for s in STORAGES:
                replay_bag(conf, query[s], robots[s], rate=2.0, options={"image_topic": COMPRESSED},
                           wait_subscribers_s=5)
            n = DURATION_S * 5
            col.wait_for(lambda items: len(items) >= n * len(robots), 20)
            time.sleep(0.5)
            reps = col.snapshot()
    finally:
        stop.set()
        for t in ts:
            t.join(60)
    by = {name: {r.seq: r for r in reps if r.robot_id == rid} for name, rid in robots.items()}
    native = by.pop("native")
    assert len(native) >= 0.8 * n
    found = [seq for seq, r in native.items() if r.report.regions]
    assert set(found) >= {6, 7, 8} and not set(found) & {0, 1, 2, 3, 12, 13, 14}, found  # the pasted object
    print(f"native: {len(native)} reports, regions in frames {sorted(found)}; "
          + ", ".join(f"{k}: {len(v)}" for k, v in by.items()))
    for name, got in by.items():
        common = set(got) & set(native)
        assert len(common) >= 0.8 * n, (name, sorted(got))
        for seq in common:
            a, b = native[seq], got[seq]
            assert (b.report.status, b.stamp) == (a.report.status, a.stamp), (name, seq)
            assert [g.bbox for g in b.report.regions] == [g.bbox for g in a.report.regions], (name, seq)
            assert b.reference_id == a.reference_id and _same_pose(b.camera_pose, a.camera_pose, 1e-6), (name, seq)


def test_a_bag_that_disagrees_with_fleet_toml_is_reported(bags, caplog):
    """The detector uses fleet.toml's camera: a bag with other intrinsics or mounting says so."""
    from agents.rosbag import RosbagSource

    other = CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0)
    with caplog.at_level("WARNING"):
        RosbagSource("t", bags["mcap"], image_topic=RAW, cameras={"cam": (other, Pose((0.0, 0.0, 1.0)), 5.0)})
    text = caplog.text
    assert "intrinsics in the bag" in text and "extrinsics in the bag" in text and "fleet.toml" in text
    caplog.clear()
    with caplog.at_level("WARNING"):
        RosbagSource("t", bags["mcap"], image_topic=RAW, cameras={"front": (MODEL, EXTRINSICS, 5.0)})
    assert "differ from fleet.toml" not in caplog.text
