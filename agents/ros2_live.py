"""A live ROS 2 robot on rmw_zenoh as a fleetwatch source: ``fleetwatch agent --robot r1 --source
ros2:/front/image_raw/compressed --pose-topic /odom``.

An rmw_zenoh robot already publishes on a Zenoh router; the agent's own session (a client of the fleet's
router) subscribes to the topics' rmw_zenoh keys (``fleet/ros.py``: ``<domain>/<topic>/<type>/<hash>``,
CDR payloads, rmw_zenoh's attachment) and publishes them as fleetwatch frames and poses — no ROS
installation and no bridge on the robot.

- The type of each topic is read from each sample's key, so one subscription takes ``Image`` or
  ``CompressedImage`` (``Odometry``, ``PoseStamped`` or ``PoseWithCovarianceStamped`` for poses); a
  sample of another type is refused once with a message naming the topic and its type. A type hash
  other than fleetwatch's (Jazzy definitions) is reported once and decoded anyway.
- Poses in another frame than ``map_frame`` (``odom``) are chained through ``/tf`` and ``/tf_static``
  (subscribed with history, so a late joiner still gets rmw_zenoh's TRANSIENT_LOCAL ``/tf_static``);
  poses that arrive before their transform are dropped, with one warning naming the frames.
- The attachment's sequence numbers are tracked per publisher GID: ``counts.lost`` counts gaps.
- Stamps are header stamps (the robot's clock); frames keep their JPEG/PNG bytes.
- ``keys=bridge``: a DDS robot routed by zenoh-bridge-ros2dds instead (topic keys without types, CDR, no
  attachment; types learnt from the bridge's liveliness tokens, ``fleet/ros.py``). Give topics with the
  bridge's namespace (``ros2:/bot1/front/image_raw/compressed:keys=bridge``). ``/tf_static`` is received
  only while subscribed (no history through the bridge): prefer a pose topic in the map frame.

Zenoh callbacks only enqueue (images into a small queue where the newest wins: a robot's camera must
not build a backlog); ``events()`` decodes on the agent's thread.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.rosbag import (
    CAMERA_INFO,
    COMPRESSED,
    IMAGE_TYPES,
    ODOMETRY,
    POSE_STAMPED,
    POSE_TYPES,
    TF,
    TfTree,
    camera_model,
    camera_name,
    camera_namespace,
    compressed_encoding,
    header_stamp,
    ros_pose,
)
from agents.sources import Event, ImageEvent, PoseEvent, Source, SourceError
from fleet import ros
from fleet.geometry import CameraModel, Pose

log = logging.getLogger(__name__)

OPTIONS = ("pose_topic", "camera_info_topic", "base_frame", "map_frame", "camera", "domain", "keys")
KEY_FORMATS = ("rmw_zenoh", "bridge")
TF_KEEP = 2000  # samples kept per /tf edge (~100 s at 20 Hz)
IMAGE_QUEUE = 4
SMALL_QUEUE = 4096  # poses, camera info and transforms waiting for ``events()`` (~3 min of 20 Hz odometry)


@dataclass
class LiveCounts:
    images: int = 0
    poses: int = 0
    lost: int = 0  # sequence-number gaps in rmw_zenoh attachments
    no_attachment: int = 0
    dropped: int = 0  # images replaced by newer ones before taken, poses without a transform, or queue full
    bad: int = 0  # samples that did not decode or had a type fleetwatch does not read


class Ros2Source(Source):
    """Subscribes to an rmw_zenoh robot's topics on the agent's session (``attach``); see the module docstring."""

    live = True

    def __init__(self, spec: str, image_topic: str, *, pose_topic: str | None = None,
                 camera_info_topic: str | None = None, base_frame: str | None = None, map_frame: str = "map",
                 camera: str | None = None, domain: int | str | None = None, keys: str = "rmw_zenoh",
                 cameras: dict[str, tuple[CameraModel, Pose, float]] | None = None) -> None:
        super().__init__(spec)
        if keys not in KEY_FORMATS:
            raise SourceError(f"source {spec!r}: keys={keys!r}; expected one of {', '.join(KEY_FORMATS)}")
        self.bridge = keys == "bridge"
        self._types: dict[str, str] = {}  # bridge mode: topic → ROS type, from the bridges' liveliness tokens
        try:
            self.image_topic = ros.check_topic(image_topic)
            if pose_topic is None:
                raise SourceError(f"source {spec!r}: a ros2 source needs --pose-topic (nav_msgs/msg/Odometry, "
                                  "geometry_msgs/msg/PoseStamped or PoseWithCovarianceStamped)")
            self.pose_topic = ros.check_topic(pose_topic)
            # image_transport's convention: /cam/image_raw[/compressed] beside /cam/camera_info
            default_info = camera_namespace(self.image_topic).rstrip("/") + "/camera_info"
            self.info_topic = ros.check_topic(camera_info_topic or default_info)
            self.domain = ros.domain_id(domain)
        except ros.RosContractError as e:
            raise SourceError(f"source {spec!r}: {e}") from e
        self.camera = camera or camera_name(self.image_topic)
        self.map_frame = map_frame.lstrip("/")
        self.base_frame = base_frame.lstrip("/") if base_frame else None
        self.config_cameras = cameras or {}
        self.counts = LiveCounts()
        self.tf = TfTree()
        self.model: CameraModel | None = None
        self._images: queue.Queue = queue.Queue(maxsize=IMAGE_QUEUE)
        self._small: queue.Queue = queue.Queue(maxsize=SMALL_QUEUE)
        self._subs: list[Any] = []
        self._stop: threading.Event | Any = threading.Event()
        self._last_seq: dict[bytes, int] = {}
        self._warned: set[str] = set()

    # -- subscriptions (Zenoh threads: enqueue only)
    def attach(self, session: Any, stop: threading.Event | Any) -> None:
        """Subscribe on ``session`` (the agent's); ``events()`` ends when ``stop`` is set."""
        from zenoh import ext

        self._stop = stop
        if self.bridge:
            self._attach_bridge(session)
            return
        sel = {role: ros.topic_selector(self.domain, t) for role, t in (
            ("image", self.image_topic), ("pose", self.pose_topic), ("info", self.info_topic), ("tf", "/tf"))}
        self._subs = [session.declare_subscriber(sel["image"], self._on_image),
                      session.declare_subscriber(sel["pose"], self._enqueue("pose")),
                      session.declare_subscriber(sel["info"], self._enqueue("info")),
                      session.declare_subscriber(sel["tf"], self._enqueue("tf"))]
        # /tf_static is TRANSIENT_LOCAL: rmw_zenoh keeps it in an advanced publisher's cache for late joiners
        self._subs.append(ext.declare_advanced_subscriber(
            session, ros.topic_selector(self.domain, "/tf_static"), self._enqueue("tf_static"),
            history=ext.HistoryConfig(detect_late_publishers=True)))
        log.info("%s: subscribed to %s", self.spec, ", ".join([*sel.values(), "/tf_static"]))

    def _attach_bridge(self, session: Any) -> None:
        """zenoh-bridge-ros2dds keys: exact topic keys; types from the bridges' publisher tokens."""

        import zenoh

        def on_token(sample: Any) -> None:
            parsed = ros.parse_bridge_token(str(sample.key_expr))
            if parsed is not None and sample.kind == zenoh.SampleKind.PUT:
                self._types[parsed[0]] = parsed[1]

        self._subs.append(session.liveliness().declare_subscriber(ros.BRIDGE_PUBLISHERS, on_token, history=True))
        roles = (("pose", self.pose_topic), ("info", self.info_topic), ("tf", "/tf"), ("tf_static", "/tf_static"))
        self._subs.append(session.declare_subscriber(ros.bridge_key(self.image_topic), self._on_image))
        self._subs += [session.declare_subscriber(ros.bridge_key(t), self._enqueue(r)) for r, t in roles]
        log.info("%s: subscribed to bridged topics %s", self.spec,
                 ", ".join([self.image_topic, *(t for _r, t in roles)]))

    @staticmethod
    def _sample(sample: Any) -> tuple[str, bytes, bytes | None]:
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        return str(sample.key_expr), sample.payload.to_bytes(), att

    def _on_image(self, sample: Any) -> None:
        item = self._sample(sample)
        while True:
            try:
                self._images.put_nowait(item)
                return
            except queue.Full:
                try:
                    self._images.get_nowait()
                    self.counts.dropped += 1
                except queue.Empty:
                    pass

    def _enqueue(self, role: str) -> Any:
        def cb(sample: Any) -> None:
            try:  # never block a Zenoh callback thread; a consumer that stopped taking loses the newest
                self._small.put_nowait((role, *self._sample(sample)))
            except queue.Full:
                self.counts.dropped += 1
        return cb

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # the session may already be closed (the agent closes it first)
                pass
        self._subs = []

    # -- decoding (the agent's thread)
    def _warn_once(self, what: str, msg: str, *args: Any) -> None:
        if what not in self._warned:
            self._warned.add(what)
            log.warning(msg, *args)

    def _decode(self, key: str, data: bytes, att: bytes | None, types: tuple[str, ...],
                topic: str) -> tuple[str, Any] | None:
        if self.bridge:  # a bridged key is the topic; its type comes from the bridge's token
            msgtype, type_hash = self._types.get("/" + key), None
            if msgtype is None:
                self.counts.dropped += 1
                self._warn_once(f"notype:{topic}", "%s: no zenoh-bridge-ros2dds publisher token for %s yet; "
                                "its samples wait for one", self.spec, topic)
                return None
        else:
            try:
                k = ros.parse_topic_key(key)
            except ros.RosContractError as e:
                self.counts.bad += 1
                self._warn_once(f"key:{key}", "%s: skipping a sample on %s: %s", self.spec, key, e)
                return None
            msgtype, type_hash = k.msgtype, k.type_hash
        if msgtype not in types:
            self.counts.bad += 1
            self._warn_once(f"type:{topic}:{msgtype}", "%s: topic %s has message type %s, which fleetwatch "
                            "cannot read here (expected %s)", self.spec, topic, msgtype, " or ".join(types))
            return None
        if type_hash is not None and type_hash != ros.rihs01(msgtype):
            self._warn_once(f"hash:{topic}", "%s: topic %s type %s has hash %s, fleetwatch's (Jazzy) is %s; "
                            "decoding anyway", self.spec, topic, msgtype, type_hash, ros.rihs01(msgtype))
        a = ros.decode_attachment(att)
        if a is None:
            if not self.bridge:  # the bridge sends none
                self.counts.no_attachment += 1
                self._warn_once(f"att:{topic}", "%s: samples on %s carry no rmw_zenoh attachment", self.spec, topic)
        else:
            last = self._last_seq.get(a.gid)
            if last is not None and a.seq > last + 1:
                self.counts.lost += a.seq - last - 1
            self._last_seq[a.gid] = a.seq
        try:
            return msgtype, ros.deserialize(data, msgtype)
        except Exception as e:
            self.counts.bad += 1
            self._warn_once(f"cdr:{topic}", "%s: a %s on %s does not decode (%s)", self.spec, msgtype, topic, e)
            return None

    def _image(self, key: str, data: bytes, att: bytes | None) -> ImageEvent | None:
        got = self._decode(key, data, att, IMAGE_TYPES, self.image_topic)
        if got is None:
            return None
        msgtype, msg = got
        stamp = header_stamp(msg.header)
        if msgtype == COMPRESSED:
            enc = compressed_encoding(msg)
            if enc is None:
                self.counts.bad += 1
                self._warn_once("fmt", "%s: %s carries CompressedImage format %r; fleetwatch reads jpeg and png",
                                self.spec, self.image_topic, msg.format)
                return None
            w, h = (self.model.width, self.model.height) if self.model is not None else (0, 0)
            return ImageEvent(stamp, self.camera, encoding=enc, data=bytes(msg.data), width=w, height=h)
        from rosbags.image import ImageError, image_to_cvimage

        try:
            img = image_to_cvimage(msg, "bgr8")
        except (ImageError, ValueError) as e:
            self.counts.bad += 1
            self._warn_once("enc", "%s: %s images (%s) are not usable: %s", self.spec, self.image_topic,
                            msg.encoding, e)
            return None
        return ImageEvent(stamp, self.camera, image=np.ascontiguousarray(img))

    def _pose(self, key: str, data: bytes, att: bytes | None) -> PoseEvent | None:
        got = self._decode(key, data, att, POSE_TYPES, self.pose_topic)
        if got is None:
            return None
        msgtype, msg = got
        stamp = header_stamp(msg.header)
        frame = msg.header.frame_id.lstrip("/")
        child = msg.child_frame_id.lstrip("/") if msgtype == ODOMETRY else None
        base = self.base_frame or child or "base_link"
        try:
            pose = ros_pose(msg.pose if msgtype == POSE_STAMPED else msg.pose.pose)
        except ValueError as e:
            self.counts.bad += 1
            self._warn_once("pose", "%s: pose on %s skipped: %s", self.spec, self.pose_topic, e)
            return None
        pre = self.tf.path(self.map_frame, frame)
        post = self.tf.path(child or base, base, static_only=True)
        if pre is None or post is None:
            self.counts.dropped += 1
            a, b = (self.map_frame, frame) if pre is None else (child, base)
            self._warn_once(f"tf:{a}:{b}", "%s: poses on %s wait for a transform %s → %s on /tf or /tf_static "
                            "(or run with --map-frame %s)", self.spec, self.pose_topic, a, b, frame)
            return None
        if pre:
            pose = self.tf.compose(pre, stamp).compose(pose)
        if post:
            pose = pose.compose(self.tf.compose(post, None))
        return PoseEvent(stamp, pose)

    def _other(self, role: str, key: str, data: bytes, att: bytes | None) -> None:
        if role in ("tf", "tf_static"):
            got = self._decode(key, data, att, (TF,), "/" + role)
            if got is not None:
                self.tf.add(got[1], static=role == "tf_static", keep=TF_KEEP)
            return
        got = self._decode(key, data, att, (CAMERA_INFO,), self.info_topic)
        if got is None or self.model is not None:
            return
        try:
            self.model, distortion = camera_model(got[1])
        except ValueError as e:
            self._warn_once("info", "%s: camera info on %s: %s", self.spec, self.info_topic, e)
            return
        conf = self.config_cameras.get(self.camera)
        if conf is not None and conf[0] != self.model:
            log.warning("%s: camera %s intrinsics on %s %s differ from fleet.toml %s; the detector uses fleet.toml's",
                        self.spec, self.camera, self.info_topic, self.model, conf[0])
        if any(abs(c) > 1e-9 for c in distortion["coefficients"]):
            log.warning("%s: camera %s has %s distortion; fleetwatch assumes rectified images", self.spec,
                        self.camera, distortion["model"])

    def events(self) -> Iterator[Event]:
        """Events as they arrive, until the agent's stop event is set."""
        while not self._stop.is_set():
            while True:  # poses, transforms and camera info first: they locate the frames after them
                try:
                    role, key, data, att = self._small.get_nowait()
                except queue.Empty:
                    break
                if role == "pose":
                    ev = self._pose(key, data, att)
                    if ev is not None:
                        self.counts.poses += 1
                        yield ev
                else:
                    self._other(role, key, data, att)
            try:
                key, data, att = self._images.get(timeout=0.05)
            except queue.Empty:
                continue
            img = self._image(key, data, att)
            if img is not None:
                self.counts.images += 1
                yield img
        log.info("%s: %s", self.spec, self.counts)


def source_kwargs(options: dict[str, str]) -> dict[str, Any]:
    """Keyword arguments of ``Ros2Source`` from ``ros2:TOPIC:k=v`` options."""
    return {k: v for k, v in options.items() if k in OPTIONS and v}
