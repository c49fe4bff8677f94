"""``fleetwatch ros2-out``: anomaly reports as ROS 2 topics on rmw_zenoh (vision_msgs/msg/Detection2DArray).
The command is ``fleetwatch.commands.ros2_out``.

For ROS 2 nodes (RViz, a mission planner) on rmw_zenoh, with no bridge.

Each ``AnomalyReport`` heard on ``fleet/@v1/{site}/{robot_id}/anomalies/{camera}`` is published as a
``vision_msgs/msg/Detection2DArray`` on ``<namespace>/<robot_id>/<camera>/anomalies`` (default namespace
``/fleetwatch``; ids not valid as ROS names have other characters replaced by ``_``), in rmw_zenoh's
format (``fleet/ros.py``: key with the RIHS01 type hash, CDR payload, attachment with sequence number,
source timestamp and publisher GID), and announced with rmw_zenoh liveliness tokens (a node
``fleetwatch``, one ``MP`` publisher per topic), so ``ros2 topic list`` shows them.

Message contents (the documented choice):

- ``header.stamp`` = the frame's stamp (the robot's clock), ``header.frame_id`` = the camera name;
- one ``Detection2D`` per region: ``bbox`` centre and size in query-image pixels (theta 0), ``id`` =
  ``<seq>/<index>``, one hypothesis with ``class_id`` = the region kind (``added`` or ``missing``; a
  schema-1 report's ``segment`` / ``cluster`` arrive upgraded to ``added``) and ``score`` = its score;
  ``pose`` = the camera's pose in the map at the frame (identity when unknown) — a 2-D detection has no
  depth, so the pose locates the view, not the object;
- every report is published, a change-free frame as an empty ``detections`` list (a heartbeat a planner
  can wait on); reports with status other than ``ok`` are not published.

Reliable, congestion control BLOCK: reports are rare and each one matters.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleet import keys, messages, ros
from fleet.config import FleetConfig
from fleet.messages import AnomalyReport

log = logging.getLogger(__name__)

DETECTIONS = "vision_msgs/msg/Detection2DArray"
NODE = "fleetwatch"


def anomalies_topic(robot_id: str, camera: str, namespace: str = "/fleetwatch") -> str:
    """The ROS 2 topic of a robot camera's anomalies."""
    return ros.check_topic(f"{namespace.rstrip('/')}/{ros.ros_name(robot_id)}/{ros.ros_name(camera)}/anomalies")


def detection_array(report: AnomalyReport) -> Any:
    """An ``AnomalyReport`` as a ``vision_msgs/msg/Detection2DArray`` message object (rosbags types)."""
    T = ros.typestore().types
    sec = int(np.floor(report.stamp))
    nsec = min(int(round((report.stamp - sec) * 1e9)), 999_999_999)
    header = T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](sec, nsec), report.camera)
    pose = report.camera_pose
    p = T["geometry_msgs/msg/Pose"](
        T["geometry_msgs/msg/Point"](*(pose.position if pose else (0.0, 0.0, 0.0))),
        T["geometry_msgs/msg/Quaternion"](*(pose.orientation if pose else (0.0, 0.0, 0.0, 1.0))))
    dets = []
    for i, r in enumerate(report.report.regions):
        x0, y0, x1, y1 = (float(v) for v in r.bbox)
        bbox = T["vision_msgs/msg/BoundingBox2D"](
            T["vision_msgs/msg/Pose2D"](T["vision_msgs/msg/Point2D"]((x0 + x1) / 2, (y0 + y1) / 2), 0.0),
            x1 - x0, y1 - y0)
        hyp = T["vision_msgs/msg/ObjectHypothesisWithPose"](
            T["vision_msgs/msg/ObjectHypothesis"](str(r.kind), float(r.score)),
            T["geometry_msgs/msg/PoseWithCovariance"](p, np.zeros(36, dtype=np.float64)))
        dets.append(T["vision_msgs/msg/Detection2D"](header, [hyp], bbox, f"{report.seq}/{i}"))
    return T[DETECTIONS](header, dets)


@dataclass
class _Pub:
    publisher: Any
    token: Any
    gid: bytes
    seq: int = 0


class Ros2Out:
    """Publishers and liveliness tokens on one session; ``publish(report)`` from one thread."""

    def __init__(self, session: Any, domain: int, namespace: str = "/fleetwatch",
                 cameras: list[tuple[str, str]] = ()) -> None:
        """``cameras``: (robot_id, camera) pairs whose topics are declared now (``ros2 topic list`` shows
        them at once, and a ROS node already listening is matched before the first report)."""
        self.session, self.domain, self.namespace = session, domain, namespace
        self.zid = str(session.info.zid())
        self.node_token = session.liveliness().declare_token(ros.node_token(domain, self.zid, 0, NODE))
        self.pubs: dict[str, _Pub] = {}
        self.sent = 0
        for robot_id, camera in cameras:
            self._pub(anomalies_topic(robot_id, camera, namespace))
        end = time.monotonic() + 0.5  # a put before its publisher knows a subscriber is not sent
        while self.pubs and time.monotonic() < end and \
                not all(p.publisher.matching_status.matching for p in self.pubs.values()):
            time.sleep(0.02)

    def _pub(self, topic: str) -> _Pub:
        p = self.pubs.get(topic)
        if p is None:
            import zenoh

            pub = self.session.declare_publisher(
                ros.topic_key(self.domain, topic, DETECTIONS), congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE)
            token = self.session.liveliness().declare_token(ros.entity_token(
                self.domain, self.zid, 0, len(self.pubs) + 1, "MP", NODE, topic, DETECTIONS))
            p = self.pubs[topic] = _Pub(pub, token, ros.new_gid())
            log.info("ros2-out: publishing %s on %s", topic, ros.topic_key(self.domain, topic, DETECTIONS))
        return p

    def publish(self, report: AnomalyReport) -> bool:
        """Publish one report (False: not ``ok``, not published)."""
        if report.report.status != "ok":
            return False
        p = self._pub(anomalies_topic(report.robot_id, report.camera, self.namespace))
        data = ros.serialize(detection_array(report), DETECTIONS)
        p.publisher.put(data, attachment=ros.encode_attachment(p.seq, time.time_ns(), p.gid))
        p.seq += 1
        self.sent += 1
        return True

    def close(self) -> None:
        for p in self.pubs.values():
            p.publisher.undeclare()
            p.token.undeclare()
        self.pubs.clear()
        self.node_token.undeclare()


def main(conf: FleetConfig, stop_event: threading.Event | Any = None, *, domain: int | None = None,
         namespace: str = "/fleetwatch", connect: Sequence[str] | None = None,
         listen: Sequence[str] | None = None, ready_event: threading.Event | Any = None) -> int:
    """Republish the site's anomaly reports until ``stop_event``; returns how many were published.

    Joins the bus as every fleet member does (``fleet.bus.join``: ``BusError`` when it cannot)."""
    from fleet import bus

    d = ros.domain_id(domain)
    ros.check_topic(namespace)
    stop = stop_event if stop_event is not None else threading.Event()
    q: queue.Queue = queue.Queue(maxsize=1000)

    def cb(sample: Any) -> None:
        try:
            q.put_nowait(sample.payload.to_bytes())
        except queue.Full:
            log.warning("ros2-out: queue full, a report dropped")

    with bus.join(conf.bus, connect=connect, listen=listen) as session:
        out = Ros2Out(session, d, namespace, [(r.robot_id, c.name) for r in conf.robots for c in r.cameras])
        sub = session.declare_subscriber(keys.all_anomalies(conf.site), cb)
        log.info("ros2-out: site %s anomalies → ROS 2 domain %d under %s", conf.site, d, namespace)
        if ready_event is not None:
            ready_event.set()
        try:
            while not stop.is_set():
                try:
                    data = q.get(timeout=0.1)
                except queue.Empty:
                    continue
                try:
                    out.publish(messages.decode(data, AnomalyReport))
                except messages.MessageError as e:
                    log.warning("ros2-out: skipping a bad report: %s", e)
        finally:
            sub.undeclare()
            out.close()
    return out.sent
