"""Write a run as a ROS 2 bag (rosbags' writer, mcap or sqlite3 storage), the layout a real robot logs.

``fleetwatch store export ... --format ros2-mcap`` uses it for simulated runs, so the ROS path can be tried
end to end with fleetwatch alone (export a bag → ``fleetwatch bag info`` → ``replay`` / ``store import``).

Layout written (ROS conventions: REP-103 base frame, REP-105 map → odom → base_link, optical frames)::

    /<camera>/image_raw/compressed   sensor_msgs/msg/CompressedImage  jpeg|png (or /<camera>/image_raw,
                                                                      sensor_msgs/msg/Image bgr8, for raw)
    /<camera>/camera_info            sensor_msgs/msg/CameraInfo       once per frame, plumb_bob, zero distortion
    /odom                            nav_msgs/msg/Odometry            odom → base_link, at the pose rate
    /tf_static                       tf2_msgs/msg/TFMessage           map → odom (identity), base_link →
                                                                      <camera>_optical_frame (the extrinsics)

Header stamps are the run's stamps; the bag's receive time is the same instant. The bag is written into
a scratch directory beside ``PATH`` and moved there when complete: an interrupted export leaves no bag that looks whole.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from fleet import images
from fleet.geometry import CameraModel, Pose
from fleet.source import Event, ImageEvent, PoseEvent

log = logging.getLogger(__name__)

STORAGES = ("mcap", "sqlite3")
MAP, ODOM, BASE = "map", "odom", "base_link"


def optical_frame(camera: str) -> str:
    return f"{camera}_optical_frame"


class BagWriter:
    """One camera's frames, camera info and the base's odometry into a new ROS 2 bag (context manager)."""

    def __init__(self, path: str | Path, storage: str = "mcap") -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        if storage not in STORAGES:
            raise ValueError(f"storage {storage!r}: expected one of {', '.join(STORAGES)}")
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists already; a bag is written only into a new path")
        # rosbags names the storage file after the bag directory: write PATH's own name inside a scratch dir
        self.scratch = self.path.with_name(f".{self.path.name}.partial")
        if self.scratch.exists():
            shutil.rmtree(self.scratch)
        self.scratch.mkdir(parents=True)
        self.partial = self.scratch / self.path.name
        self.ts = get_typestore(Stores.ROS2_HUMBLE)
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self._writer = Writer(self.partial, version=9, storage_plugin=plugin)
        self._conns: dict[str, Any] = {}
        self.counts = {"frames": 0, "poses": 0}
        self._open = False

    def __enter__(self) -> BagWriter:
        self._writer.open()
        self._open = True
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        try:
            self._writer.close()
            if exc_type is None:
                self.partial.rename(self.path)
                log.info("%s: wrote %s", self.path, self.counts)
        finally:
            shutil.rmtree(self.scratch, ignore_errors=True)

    # -- messages
    def _conn(self, topic: str, msgtype: str) -> Any:
        c = self._conns.get(topic)
        if c is None:
            c = self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=self.ts)
        return c

    def _write(self, topic: str, msgtype: str, msg: Any, stamp_ns: int) -> None:
        self._writer.write(self._conn(topic, msgtype), stamp_ns, self.ts.serialize_cdr(msg, msgtype))

    def _header(self, stamp_ns: int, frame_id: str) -> Any:
        T = self.ts.types
        return T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](stamp_ns // 10**9, stamp_ns % 10**9), frame_id)

    def _geometry(self, pose: Pose) -> tuple[Any, Any]:
        T = self.ts.types
        return (T["geometry_msgs/msg/Vector3"](*pose.position), T["geometry_msgs/msg/Quaternion"](*pose.orientation))

    def write_static(self, camera: str, extrinsics: Pose, stamp_ns: int) -> None:
        """``/tf_static``: map → odom (identity: the simulator's odometry does not drift) and the mounting."""
        T = self.ts.types
        tfs = []
        for parent, child, pose in ((MAP, ODOM, Pose()), (BASE, optical_frame(camera), extrinsics)):
            tr, rot = self._geometry(pose)
            tfs.append(T["geometry_msgs/msg/TransformStamped"](self._header(stamp_ns, parent), child,
                                                                T["geometry_msgs/msg/Transform"](tr, rot)))
        self._write("/tf_static", "tf2_msgs/msg/TFMessage", T["tf2_msgs/msg/TFMessage"](tfs), stamp_ns)

    def write_pose(self, stamp_ns: int, pose: Pose) -> None:
        """The base in the map as ``/odom`` (odom = map here, see ``write_static``)."""
        T = self.ts.types
        cov = np.zeros(36, dtype=np.float64)
        p = T["geometry_msgs/msg/Pose"](T["geometry_msgs/msg/Point"](*pose.position),
                                        T["geometry_msgs/msg/Quaternion"](*pose.orientation))
        twist = T["geometry_msgs/msg/Twist"](T["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0),
                                             T["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0))
        msg = T["nav_msgs/msg/Odometry"](self._header(stamp_ns, ODOM), BASE,
                                         T["geometry_msgs/msg/PoseWithCovariance"](p, cov),
                                         T["geometry_msgs/msg/TwistWithCovariance"](twist, cov.copy()))
        self._write("/odom", "nav_msgs/msg/Odometry", msg, stamp_ns)
        self.counts["poses"] += 1

    def write_camera_info(self, camera: str, model: CameraModel, stamp_ns: int) -> None:
        T = self.ts.types
        k = np.array([model.fx, 0, model.cx, 0, model.fy, model.cy, 0, 0, 1], dtype=np.float64)
        p = np.array([model.fx, 0, model.cx, 0, 0, model.fy, model.cy, 0, 0, 0, 1, 0], dtype=np.float64)
        msg = T["sensor_msgs/msg/CameraInfo"](
            self._header(stamp_ns, optical_frame(camera)), model.height, model.width, "plumb_bob",
            np.zeros(5, dtype=np.float64), k, np.eye(3, dtype=np.float64).reshape(-1), p, 0, 0,
            T["sensor_msgs/msg/RegionOfInterest"](0, 0, 0, 0, False))
        self._write(f"/{camera}/camera_info", "sensor_msgs/msg/CameraInfo", msg, stamp_ns)

    def write_frame(self, camera: str, stamp_ns: int, encoding: str, data: bytes | None = None,
                    image: np.ndarray | None = None) -> None:
        """A frame: encoded bytes (jpeg | png) as CompressedImage, or a BGR array as Image (bgr8)."""
        T = self.ts.types
        header = self._header(stamp_ns, optical_frame(camera))
        if encoding in ("jpeg", "png"):
            msg = T["sensor_msgs/msg/CompressedImage"](header, encoding, np.frombuffer(data or b"", np.uint8))
            self._write(f"/{camera}/image_raw/compressed", "sensor_msgs/msg/CompressedImage", msg, stamp_ns)
        elif encoding == "raw" and image is not None:
            h, w = image.shape[:2]
            msg = T["sensor_msgs/msg/Image"](header, h, w, "bgr8", 0, w * 3,
                                             np.ascontiguousarray(image, dtype=np.uint8).reshape(-1))
            self._write(f"/{camera}/image_raw", "sensor_msgs/msg/Image", msg, stamp_ns)
        else:
            raise ValueError(f"encoding {encoding!r}: expected jpeg or png bytes, or raw with an image")
        self.counts["frames"] += 1


def _ns(stamp: float) -> int:
    return int(round(stamp * 1e9))


def write_events(path: str | Path, events: Iterable[Event], camera: str, model: CameraModel, extrinsics: Pose,
                 *, storage: str = "mcap", encoding: str = "jpeg", jpeg_quality: int = 90) -> dict[str, int]:
    """A source's events (one camera) into a new ROS 2 bag; frames encoded as the agent would publish them."""
    with BagWriter(path, storage) as w:
        started = False
        for ev in events:
            ns = _ns(ev.stamp)
            if not started:
                w.write_static(camera, extrinsics, ns)
                started = True
            if isinstance(ev, PoseEvent):
                w.write_pose(ns, ev.pose)
                continue
            if not isinstance(ev, ImageEvent) or ev.camera != camera:
                continue
            w.write_camera_info(camera, model, ns)
            if encoding == "raw":
                w.write_frame(camera, ns, "raw", image=ev.bgr())
            elif ev.data is not None and ev.encoding == encoding:
                w.write_frame(camera, ns, encoding, data=ev.data)
            else:
                w.write_frame(camera, ns, encoding,
                              data=images.encode(ev.bgr(), encoding, jpeg_quality=jpeg_quality))
        return dict(w.counts)


def write_sim_bag(path: str | Path, site: str, seed: int, camera_conf: list[Any], kind: str = "reference", *,
                  run_seed: int = 0, sim_path: str = "main", n_frames: int | None = None,
                  duration: float | None = None, pose_rate_hz: float = 20.0, nuisances: str | None = None,
                  storage: str = "mcap", encoding: str = "jpeg", jpeg_quality: int = 90) -> dict[str, int]:
    """One simulated pass (as ``fleetwatch.sources.write_sim_run``) as a ROS 2 bag of the robot's first camera."""
    from agents.sources import SimSource

    if len(camera_conf) != 1:
        log.warning("a ROS 2 bag export holds one camera; writing %s of %s", camera_conf[0].name,
                    [c.name for c in camera_conf])
    cam = camera_conf[0]
    src = SimSource(f"sim:{site}:seed={seed}:kind={kind}", site, seed=seed, kind=kind, run_seed=run_seed,
                    path=sim_path, n_frames=n_frames, duration=duration, nuisances=nuisances,
                    cameras={cam.name: (cam.intrinsics, cam.extrinsics, cam.rate_hz)}, pose_rate_hz=pose_rate_hz)
    return write_events(path, src.events(), cam.name, cam.intrinsics, cam.extrinsics, storage=storage,
                        encoding=encoding, jpeg_quality=jpeg_quality)
