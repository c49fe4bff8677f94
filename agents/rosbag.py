"""ROS bags as fleetwatch sources: ROS 2 bags (sqlite3 or mcap storage, or one ``.mcap``/``.db3`` file) and
ROS 1 ``.bag`` files, read with ``rosbags`` (pure Python, no ROS installation).

What a bag gives fleetwatch, and how:

- **frames**: ``sensor_msgs/msg/Image`` (rgb8, bgr8, mono8, rgba8, ... converted to BGR by
  ``rosbags-image``; depth encodings such as 16UC1 / 32FC1 are depth, not a camera to compare, and are
  refused with a message) or ``sensor_msgs/msg/CompressedImage`` (jpeg, png: the bytes are passed on
  untouched, so a JPEG bag costs no re-encoding).
- **intrinsics**: ``sensor_msgs/msg/CameraInfo`` (K; the distortion model and coefficients are kept in
  ``RosbagSource.distortion`` and logged: fleetwatch's pinhole model assumes rectified images).
- **poses**: ``nav_msgs/msg/Odometry``, ``geometry_msgs/msg/PoseStamped`` or ``PoseWithCovarianceStamped``.
  fleetwatch wants the robot *base* in the *map*: a pose topic in another frame (``odom``) is chained
  through ``/tf`` / ``/tf_static`` (map → odom, interpolated at each stamp), and a pose of another child
  frame through the static chain to the base frame.
- **extrinsics**: base frame → the camera's optical frame (the images' ``header.frame_id``), composed
  along ``/tf_static`` (then ``/tf``), e.g. ``base_link → camera_link → camera_optical_frame``.
- **stamps** are the messages' header stamps, not the bag's receive times; events are re-ordered by header
  stamp within ``reorder_s`` (an image is usually logged after the odometry of later instants).

Topics are chosen with options (``image_topic``, ``pose_topic``, ``camera_info_topic``, ``base_frame``,
``map_frame``) or detected when a bag has exactly one candidate of each; otherwise ``BagError`` lists the
candidates with their types and counts (the same table ``fleetwatch bag info PATH`` prints,
``fleetwatch.commands.bag``). Messages are
streamed from the bag (nothing is loaded whole except ``/tf``), with an optional progress bar.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import sys
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fleet.geometry import CameraModel, Pose, StampedPose, interpolate
from fleet.ros import is_bag as is_bag  # re-exported: where a bag is told from a fleetwatch run (fleet/ros.py)
from fleet.ros import mcap_profile
from fleet.source import Event, ImageEvent, PoseEvent, Source, SourceError

log = logging.getLogger(__name__)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"
TF = "tf2_msgs/msg/TFMessage"
IMAGE_TYPES = (IMAGE, COMPRESSED)
POSE_TYPES = (ODOMETRY, POSE_STAMPED, POSE_COV)
TF_TOPICS = ("/tf_static", "/tf")
DEPTH_ENCODINGS = ("16UC1", "32FC1", "16SC1", "mono16", "64FC1")
# image_transport suffixes and usual leaf names, stripped to name a camera after its topic
_CAMERA_LEAVES = {"compressed", "image_raw", "image_rect_color", "image_rect", "image_color", "image_mono",
                  "image", "color", "rgb"}


class BagError(SourceError):
    """A bag that cannot be used as asked; the message names the bag, topic or frame, and what is valid."""


@dataclass(frozen=True)
class TopicInfo:
    """A topic of a bag: name, message type, message count."""

    name: str
    msgtype: str
    count: int


def default_typestore() -> Any:
    """The message definitions used when a bag embeds none (ROS 2 sqlite3 bags before Iron)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def open_reader(path: str | Path) -> Any:
    """An open ``rosbags`` ``AnyReader`` on ``path``; ``BagError`` (naming the path) when it cannot be read."""
    from rosbags.highlevel import AnyReader

    p = Path(path)
    if not p.exists():
        raise BagError(f"bag {p} does not exist")
    if p.suffix == ".mcap" and p.is_file() and mcap_profile(p) not in ("ros2", None):
        raise BagError(f"bag {p}: an MCAP file of profile {mcap_profile(p)!r}, not a ROS 2 bag (a fleetwatch "
                       f"recording is read as mcap:{p}, or replayed as it is)")
    try:
        reader = AnyReader([p], default_typestore=default_typestore())
        reader.open()
    except Exception as e:  # AnyReaderError, and the storage plugins' own errors on damaged files
        raise BagError(f"bag {p}: cannot be read ({type(e).__name__}: {e}); is it damaged or truncated?") from e
    return reader


def topics(reader: Any) -> list[TopicInfo]:
    """Every topic of an open reader, by name."""
    return sorted((TopicInfo(name, info.msgtype or "?", info.msgcount) for name, info in reader.topics.items()),
                  key=lambda t: t.name)


def format_topics(infos: Sequence[TopicInfo]) -> str:
    """The topic table of ``fleetwatch bag info`` and of ambiguity errors."""
    if not infos:
        return "  (no topics)"
    w = max(len(t.name) for t in infos)
    wt = max(len(t.msgtype) for t in infos)
    return "\n".join(f"  {t.name:<{w}}  {t.msgtype:<{wt}}  {t.count:>7}" for t in infos)


def camera_name(topic: str) -> str:
    """A camera name from an image topic: ``/front/image_raw/compressed`` → ``front``, ``/cam0/image`` →
    ``cam0``; ``camera`` when nothing is left. Only letters, digits, ``_``, ``-`` and ``.`` are kept."""
    parts = [p for p in topic.strip("/").split("/") if p]
    while parts and parts[-1] in _CAMERA_LEAVES:
        parts.pop()
    name = "".join(c for c in (parts[-1] if parts else "camera") if c.isalnum() or c in "_-.")
    return name or "camera"


def camera_namespace(topic: str) -> str:
    """The namespace of a camera's topics: ``/front/image_raw/compressed`` → ``/front`` (where
    image_transport puts ``camera_info``)."""
    parts = [p for p in topic.strip("/").split("/") if p]
    while parts and parts[-1] in _CAMERA_LEAVES:
        parts.pop()
    return "/" + "/".join(parts)


def _first(reader: Any, topic: str) -> Any | None:
    """The first message of ``topic``, deserialized (None when the topic is empty)."""
    conns = [c for c in reader.connections if c.topic == topic]
    for conn, _t, raw in reader.messages(connections=conns):
        return reader.deserialize(raw, conn.msgtype)
    return None


def _is_depth(reader: Any, t: TopicInfo) -> bool:
    """Depth streams are not cameras to compare: by name (``compressedDepth``) or the first message's encoding."""
    if t.name.endswith("compressedDepth"):
        return True
    try:
        msg = _first(reader, t.name)
    except Exception:  # undecodable: let the chosen-topic path report it
        return False
    if msg is None:
        return False
    if t.msgtype == IMAGE:
        return msg.encoding in DEPTH_ENCODINGS
    return "compresseddepth" in str(msg.format).lower().replace(" ", "")


@dataclass
class Selection:
    """The topics a source reads: one camera, one pose stream, optional camera info."""

    image: TopicInfo
    pose: TopicInfo
    camera_info: TopicInfo | None


def _pick(path: Path, infos: list[TopicInfo], what: str, types: Sequence[str], chosen: str | None, flag: str,
          candidates: list[TopicInfo]) -> TopicInfo:
    by_name = {t.name: t for t in infos}
    if chosen is not None:
        t = by_name.get(chosen)
        if t is None:
            raise BagError(f"bag {path}: no topic {chosen!r} ({flag}); topics:\n{format_topics(infos)}")
        if t.msgtype not in types:
            raise BagError(f"bag {path}: topic {chosen} has message type {t.msgtype}, which fleetwatch cannot use "
                           f"as {what} (expected {' or '.join(types)})")
        return t
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        raise BagError(f"bag {path}: no {what} topic ({' or '.join(types)}); topics:\n{format_topics(infos)}")
    raise BagError(f"bag {path}: {len(candidates)} {what} topics, choose one with {flag}:\n"
                   f"{format_topics(candidates)}")


def select_topics(reader: Any, path: str | Path, image_topic: str | None = None, pose_topic: str | None = None,
                  camera_info_topic: str | None = None) -> Selection:
    """The image, pose and camera-info topics: as named, or the only candidate of each (else ``BagError``)."""
    path = Path(path)
    infos = topics(reader)
    imgs = [t for t in infos if t.msgtype in IMAGE_TYPES and t.count > 0] if image_topic is None else []
    imgs = [t for t in imgs if not _is_depth(reader, t)]
    image = _pick(path, infos, "image", IMAGE_TYPES, image_topic, "--image-topic", imgs)
    poses = [t for t in infos if t.msgtype in POSE_TYPES and t.count > 0]
    pose = _pick(path, infos, "pose", POSE_TYPES, pose_topic, "--pose-topic", poses)
    infos_ci = [t for t in infos if t.msgtype == CAMERA_INFO and t.count > 0]
    if camera_info_topic is not None:
        ci: TopicInfo | None = _pick(path, infos, "camera info", (CAMERA_INFO,), camera_info_topic,
                                     "--camera-info-topic", infos_ci)
    elif len(infos_ci) <= 1:
        ci = infos_ci[0] if infos_ci else None
    else:  # image_transport's convention: <namespace>/camera_info beside <namespace>/image_raw
        sibling = [t for t in infos_ci if t.name == camera_namespace(image.name).rstrip("/") + "/camera_info"]
        if len(sibling) != 1:
            raise BagError(f"bag {path}: {len(infos_ci)} camera info topics and none is beside {image.name}; "
                           f"choose one with --camera-info-topic:\n{format_topics(infos_ci)}")
        ci = sibling[0]
    if ci is not None and ci.count == 0:
        raise BagError(f"bag {path}: camera info topic {ci.name} holds no message")
    if image.count == 0:
        raise BagError(f"bag {path}: image topic {image.name} holds no message")
    if pose.count == 0:
        raise BagError(f"bag {path}: pose topic {pose.name} holds no message")
    return Selection(image, pose, ci)


# --- transforms ------------------------------------------------------------------------------------------
def header_stamp(header: Any) -> float:
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def ros_pose(p: Any) -> Pose:
    """A ROS ``geometry_msgs/Pose`` (position, orientation) → ``Pose``, quaternion normalised."""
    q = np.array([p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w], dtype=np.float64)
    n = float(np.linalg.norm(q))
    if not np.isfinite(q).all() or n < 1e-9:
        raise ValueError("zero or non-finite quaternion")
    return Pose((float(p.position.x), float(p.position.y), float(p.position.z)), tuple(float(v) for v in q / n))


def ros_transform(t: Any) -> Pose:
    """A ROS ``geometry_msgs/Transform`` (translation, rotation) → ``Pose``."""
    q = np.array([t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w], dtype=np.float64)
    n = float(np.linalg.norm(q))
    if not np.isfinite(q).all() or n < 1e-9:
        raise ValueError("zero or non-finite quaternion")
    return Pose((float(t.translation.x), float(t.translation.y), float(t.translation.z)),
                tuple(float(v) for v in q / n))


@dataclass
class TfTree:
    """The bag's transforms: static edges (``/tf_static``) and time series (``/tf``), parent → child.

    ``lookup(parent, child, stamp)`` composes the chain between two frames over the tree in either
    direction. A time series is interpolated at the stamp (lerp + slerp) and held at its first/last value
    outside its span: ``map → odom`` is published when localisation updates, not at every instant.
    """

    static: dict[tuple[str, str], Pose] = field(default_factory=dict)
    dynamic: dict[tuple[str, str], list[StampedPose]] = field(default_factory=dict)

    def add(self, msg: Any, static: bool, keep: int | None = None) -> None:
        """Add a ``TFMessage``; ``keep`` bounds each time series (a live stream), kept sorted as it grows."""
        for t in msg.transforms:
            parent, child = t.header.frame_id.lstrip("/"), t.child_frame_id.lstrip("/")
            try:
                pose = ros_transform(t.transform)
            except ValueError as e:
                log.warning("transform %s → %s skipped: %s", parent, child, e)
                continue
            if static:
                self.static[(parent, child)] = pose
                continue
            series = self.dynamic.setdefault((parent, child), [])
            series.append(StampedPose(header_stamp(t.header), pose))
            if keep is not None:
                if len(series) > 1 and series[-1].stamp < series[-2].stamp:
                    series.sort(key=lambda p: p.stamp)
                del series[:-keep]

    def finish(self) -> None:
        for k, v in self.dynamic.items():
            v.sort(key=lambda p: p.stamp)
            if k in self.static:  # published on both: the static one is the mounting
                log.debug("transform %s → %s on /tf and /tf_static; using /tf_static", *k)

    @property
    def frames(self) -> list[str]:
        return sorted({f for k in (*self.static, *self.dynamic) for f in k})

    def _edge(self, parent: str, child: str, stamp: float | None) -> Pose:
        if (parent, child) in self.static:
            return self.static[(parent, child)]
        series = self.dynamic[(parent, child)]
        if stamp is None or stamp <= series[0].stamp:
            return series[0].pose
        if stamp >= series[-1].stamp:
            return series[-1].pose
        p = interpolate(series, stamp, max_gap=float("inf"))
        return p if p is not None else series[-1].pose

    def path(self, parent: str, child: str, static_only: bool = False) -> list[tuple[str, str, bool]] | None:
        """Edges from ``parent`` down to ``child`` as (a, b, forward); None when the frames are not connected."""
        if parent == child:
            return []
        edges = list(self.static) + ([] if static_only else [k for k in self.dynamic if k not in self.static])
        nbrs: dict[str, list[tuple[str, tuple[str, str, bool]]]] = {}
        for a, b in edges:
            nbrs.setdefault(a, []).append((b, (a, b, True)))
            nbrs.setdefault(b, []).append((a, (a, b, False)))
        prev: dict[str, tuple[str, tuple[str, str, bool]] | None] = {parent: None}
        todo = deque([parent])
        while todo:
            f = todo.popleft()
            if f == child:
                break
            for g, e in nbrs.get(f, []):
                if g not in prev:
                    prev[g] = (f, e)
                    todo.append(g)
        if child not in prev:
            return None
        out = []
        f = child
        while prev[f] is not None:
            g, e = prev[f]  # type: ignore[misc]
            out.append(e)
            f = g
        return out[::-1]

    def compose(self, chain: list[tuple[str, str, bool]], stamp: float | None) -> Pose:
        """The transform along ``chain`` (from ``path``) at ``stamp``: maps child points into the parent."""
        m = np.eye(4)
        for a, b, forward in chain:
            e = self._edge(a, b, stamp)
            m = m @ (e.matrix() if forward else e.inverse().matrix())
        return Pose.from_matrix(m)


def read_tf(reader: Any) -> TfTree:
    """Every transform on ``/tf_static`` and ``/tf`` (a full pass over those two topics only)."""
    tree = TfTree()
    conns = [c for c in reader.connections if c.topic in TF_TOPICS and c.msgtype == TF]
    for conn, _t, raw in reader.messages(connections=conns):
        tree.add(reader.deserialize(raw, conn.msgtype), static=conn.topic == "/tf_static")
    tree.finish()
    return tree


def camera_model(msg: Any) -> tuple[CameraModel, dict[str, Any]]:
    """``sensor_msgs/CameraInfo`` → (pinhole model, distortion {model, coefficients}); ROS 1 spells K and D."""
    k = np.asarray(getattr(msg, "k", None) if hasattr(msg, "k") else msg.K, dtype=np.float64).reshape(-1)
    d = np.asarray(getattr(msg, "d", None) if hasattr(msg, "d") else msg.D, dtype=np.float64).reshape(-1)
    if k.size != 9 or not (k[0] > 0 and k[4] > 0) or not (msg.width > 0 and msg.height > 0):
        raise ValueError(f"K {k.tolist()} with size {msg.width}x{msg.height} is not a calibrated pinhole camera")
    model = CameraModel(int(msg.width), int(msg.height), float(k[0]), float(k[4]), float(k[2]), float(k[5]))
    return model, {"model": str(msg.distortion_model), "coefficients": [float(v) for v in d]}


# --- the source ------------------------------------------------------------------------------------------
class RosbagSource(Source):
    """A ROS 1 or ROS 2 bag as a fleetwatch source (see the module docstring).

    Opening reads the camera info, the first image and pose, and ``/tf``; every problem (no image topic,
    an ambiguous choice, a type fleetwatch cannot use, a missing transform, a damaged file) is a
    ``BagError`` here, before anything is published or written.
    """

    def __init__(self, spec: str, path: str | Path, *, image_topic: str | None = None,
                 pose_topic: str | None = None, camera_info_topic: str | None = None,
                 base_frame: str | None = None, map_frame: str = "map", camera: str | None = None,
                 reorder_s: float = 0.5, progress: bool = False,
                 cameras: dict[str, tuple[CameraModel, Pose, float]] | None = None) -> None:
        super().__init__(spec)
        self.path = Path(path)
        self.reorder_s = float(reorder_s)
        self.progress = progress
        reader = open_reader(self.path)
        try:
            self._setup(reader, image_topic, pose_topic, camera_info_topic, base_frame, map_frame, camera)
        except BagError:
            raise
        except Exception as e:  # a damaged message or storage error while reading the first messages
            raise BagError(f"bag {self.path}: cannot be read ({type(e).__name__}: {e}); "
                           "is it damaged or truncated?") from e
        finally:
            reader.close()
        # the camera of fleet.toml this one publishes as (same name, or the robot's only camera)
        conf_cam = self.camera if cameras and self.camera in cameras else \
            next(iter(cameras)) if cameras and len(cameras) == 1 else None
        if conf_cam is not None:  # where fleet.toml says otherwise, the detector uses fleet.toml's
            model, ext, _rate = cameras[conf_cam]
            bag_model = self.model
            bag_ext = self.extrinsics
            if bag_model is not None and bag_model != model:
                log.warning("%s: camera %s intrinsics in the bag %s differ from fleet.toml %s; the detector "
                            "uses fleet.toml's", spec, self.camera, bag_model, model)
            if np.abs(bag_ext.matrix() - ext.matrix()).max() > 1e-3:
                log.warning("%s: camera %s extrinsics in the bag %s differ from fleet.toml %s; the detector "
                            "uses fleet.toml's", spec, self.camera, bag_ext, ext)

    def _setup(self, reader: Any, image_topic: str | None, pose_topic: str | None, camera_info_topic: str | None,
               base_frame: str | None, map_frame: str, camera: str | None) -> None:
        sel = select_topics(reader, self.path, image_topic, pose_topic, camera_info_topic)
        self.selection = sel
        self.camera = camera or camera_name(sel.image.name)
        self.map_frame = map_frame.lstrip("/")
        first_img = _first(reader, sel.image.name)
        self._check_image(first_img, sel.image)
        self.camera_frame = first_img.header.frame_id.lstrip("/")
        if not self.camera_frame:
            raise BagError(f"bag {self.path}: images on {sel.image.name} have no header.frame_id; fleetwatch "
                           "needs the camera's optical frame to place them")
        self.distortion: dict[str, Any] = {}
        model: CameraModel | None = None
        if sel.camera_info is not None:
            info = _first(reader, sel.camera_info.name)
            try:
                model, self.distortion = camera_model(info)
            except ValueError as e:
                raise BagError(f"bag {self.path}: camera info on {sel.camera_info.name}: {e}") from e
            if any(abs(c) > 1e-9 for c in self.distortion["coefficients"]):
                log.warning("%s: camera %s has %s distortion %s; fleetwatch assumes rectified images",
                            self.spec, self.camera, self.distortion["model"], self.distortion["coefficients"])
        first_pose = _first(reader, sel.pose.name)
        pose_frame = first_pose.header.frame_id.lstrip("/")
        child = first_pose.child_frame_id.lstrip("/") if sel.pose.msgtype == ODOMETRY else None
        self.base_frame = (base_frame or child or "base_link").lstrip("/")
        self.pose_frame, self.pose_child = pose_frame, child or self.base_frame
        self.tf = read_tf(reader)
        have = [t for t in TF_TOPICS if t in {c.topic for c in reader.connections}]
        where = f"on {' or '.join(have)}" if have else "(the bag has no /tf or /tf_static)"
        seen = f"(frames with transforms: {', '.join(self.tf.frames) or 'none'})"
        ext_chain = self.tf.path(self.base_frame, self.camera_frame, static_only=True)
        if ext_chain is None:
            ext_chain = self.tf.path(self.base_frame, self.camera_frame)
            if ext_chain is not None:
                log.warning("%s: %s → %s is not on /tf_static; using /tf's first value as the camera mounting",
                            self.spec, self.base_frame, self.camera_frame)
        if ext_chain is None:
            raise BagError(f"bag {self.path}: no transform from base frame {self.base_frame!r} to camera frame "
                           f"{self.camera_frame!r} (of {sel.image.name}) {where} {seen}; record /tf_static with "
                           "the camera mounting, or name the base frame with --base-frame")
        self.extrinsics = self.tf.compose(ext_chain, None)
        self._map_chain = self.tf.path(self.map_frame, pose_frame)
        if self._map_chain is None:
            raise BagError(f"bag {self.path}: poses on {sel.pose.name} are in frame {pose_frame!r} and there is no "
                           f"transform from {self.map_frame!r} to {pose_frame!r} {where} {seen}; pass "
                           f"--map-frame {pose_frame} to take {pose_frame!r} as the map")
        self._child_chain = self.tf.path(self.pose_child, self.base_frame, static_only=True)
        if self._child_chain is None:
            raise BagError(f"bag {self.path}: poses on {sel.pose.name} are of frame {self.pose_child!r} and there "
                           f"is no static transform from it to the base frame {self.base_frame!r} {seen}")
        # per-pose work kept to one matrix product: static chains are composed once, identities skipped
        self._post = self.tf.compose(self._child_chain, None).matrix()
        self._pre = None if any((a, b) not in self.tf.static for a, b, _f in self._map_chain) else \
            self.tf.compose(self._map_chain, None).matrix()
        eye = np.eye(4)
        self._identity = self._pre is not None and np.allclose(self._pre, eye, atol=1e-12) and \
            np.allclose(self._post, eye, atol=1e-12)
        if model is None:
            log.warning("%s: no camera info topic; intrinsics of camera %s come from fleet.toml", self.spec,
                        self.camera)
        else:
            self.cameras = {self.camera: (model, self.extrinsics)}
        self.model = model
        log.info("%s: camera %s from %s (%s, frame %s), poses from %s (%s in %s), base %s, map %s", self.spec,
                 self.camera, sel.image.name, sel.image.msgtype, self.camera_frame, sel.pose.name,
                 self.pose_child, pose_frame, self.base_frame, self.map_frame)

    def _check_image(self, msg: Any, t: TopicInfo) -> None:
        if t.msgtype == IMAGE and msg.encoding in DEPTH_ENCODINGS:
            raise BagError(f"bag {self.path}: topic {t.name} carries depth images ({msg.encoding}); fleetwatch "
                           "compares colour or grey images: choose another --image-topic")
        if t.msgtype == COMPRESSED and compressed_encoding(msg) is None:
            raise BagError(f"bag {self.path}: topic {t.name} carries CompressedImage format {msg.format!r}; "
                           "fleetwatch reads jpeg and png")

    # -- streaming
    def _map_base(self, stamp: float, pose: Pose) -> Pose:
        """Base in the map: map → pose frame (tf at ``stamp``) ∘ pose ∘ pose child → base (static)."""
        if self._identity:
            return pose
        pre = self._pre if self._pre is not None else self.tf.compose(self._map_chain, stamp).matrix()
        return Pose.from_matrix(pre @ pose.matrix() @ self._post)

    def _convert(self, msgtype: str, msg: Any) -> Event | None:
        stamp = header_stamp(msg.header)
        if msgtype in POSE_TYPES:
            p = msg.pose if msgtype == POSE_STAMPED else msg.pose.pose
            try:
                return PoseEvent(stamp, self._map_base(stamp, ros_pose(p)))
            except ValueError as e:
                log.warning("%s: pose at %.3f on %s skipped: %s", self.spec, stamp, self.selection.pose.name, e)
                return None
        if msgtype == COMPRESSED:
            enc = compressed_encoding(msg)
            data = bytes(msg.data)
            if self._size is None:
                img = ImageEvent(stamp, self.camera, encoding=enc, data=data).bgr()
                self._size = (int(img.shape[1]), int(img.shape[0]))
            return ImageEvent(stamp, self.camera, encoding=enc, data=data, width=self._size[0], height=self._size[1])
        from rosbags.image import ImageError, image_to_cvimage

        try:
            img = image_to_cvimage(msg, "bgr8")
        except (ImageError, ValueError) as e:
            log.warning("%s: image at %.3f on %s (%s) skipped: %s", self.spec, stamp, self.selection.image.name,
                        msg.encoding, e)
            return None
        return ImageEvent(stamp, self.camera, image=np.ascontiguousarray(img))

    def events(self) -> Iterator[Event]:
        """One pass, in header-stamp order: an event is released once a header stamp ``reorder_s`` newer has
        been read (bounded memory, and poses logged before an older image still come before it)."""
        sel = self.selection
        reader = open_reader(self.path)
        self._size: tuple[int, int] | None = None
        tick = itertools.count()
        heap: list[tuple[float, int, int, Event]] = []
        newest = float("-inf")  # the latest header stamp seen: what is older than it by reorder_s is final
        bar = None
        try:
            conns = [c for c in reader.connections if c.topic in (sel.image.name, sel.pose.name)]
            if self.progress:
                from tqdm import tqdm

                bar = tqdm(total=sel.image.count + sel.pose.count, unit="msg", desc=self.path.name,
                           file=sys.stderr, leave=False)
            try:
                for conn, t_ns, raw in reader.messages(connections=conns):
                    try:
                        msg = reader.deserialize(raw, conn.msgtype)
                    except Exception as e:
                        raise BagError(f"bag {self.path}: message on {conn.topic} at {t_ns} does not decode as "
                                       f"{conn.msgtype} ({e})") from e
                    if bar is not None:
                        bar.update()
                    ev = self._convert(conn.msgtype, msg)
                    if ev is None:
                        continue
                    # poses first at equal stamps, as in the other sources
                    heapq.heappush(heap, (ev.stamp, 0 if isinstance(ev, PoseEvent) else 1, next(tick), ev))
                    newest = max(newest, ev.stamp)
                    while heap and heap[0][0] < newest - self.reorder_s:
                        yield heapq.heappop(heap)[3]
            except SourceError:
                raise
            except Exception as e:
                raise BagError(f"bag {self.path}: reading stopped ({type(e).__name__}: {e}); "
                               "is it damaged or truncated?") from e
            while heap:
                yield heapq.heappop(heap)[3]
        finally:
            if bar is not None:
                bar.close()
            reader.close()


def compressed_encoding(msg: Any) -> str | None:
    """jpeg | png from a CompressedImage's ``format`` (``jpeg``, ``rgb8; jpeg compressed bgr8``) or magic bytes."""
    fmt = str(msg.format).lower()
    if "compresseddepth" in fmt.replace(" ", ""):
        return None
    if "jpeg" in fmt or "jpg" in fmt:
        return "jpeg"
    if "png" in fmt:
        return "png"
    head = bytes(msg.data[:8])
    if head[:2] == b"\xff\xd8":
        return "jpeg"
    if head == b"\x89PNG\r\n\x1a\n":
        return "png"
    return None


# --- source strings -------------------------------------------------------------------------------------
OPTIONS = ("image_topic", "pose_topic", "camera_info_topic", "base_frame", "map_frame", "camera", "domain")
"""The topic/frame options of ``rosbag:`` and ``ros2:`` sources (the command-line flags are
``fleetwatch.args.add_ros_arguments``)."""


def source_kwargs(options: dict[str, str]) -> dict[str, Any]:
    """Keyword arguments of ``RosbagSource`` from ``rosbag:PATH:k=v`` options (names as ``OPTIONS``)."""
    return {k: v for k, v in options.items() if k in OPTIONS and k != "domain" and v}
