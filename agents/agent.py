"""Robot agent: publish a robot's camera frames and base poses on the Zenoh bus, from any source.

``fleetwatch agent --robot r1 --source sim:office:seed=1:kind=query`` (or ``folder:RUN``, ``camera:0``,
``mcap:FILE``, ``rosbag:BAG``, ``ros2:IMAGE_TOPIC``; ``fleetwatch.commands.agent``). ``main`` publishes
any ``fleet.source.Source``; a bus source (``ros2:``, ``agents.ros2_live``) is ``attach``-ed to the agent's
own session. Frames go to ``keys.image``, poses to ``keys.pose``, each put with
``messages.attachment(seq, robot_id)``; the agent holds the liveliness token ``keys.robot_alive`` while it
runs, so detectors and the monitor see robots come and go.

Quality of service, and why:
- frames: reliable, ``express`` (no batching delay), congestion **DROP** by default — a robot must never
  stall its capture loop because a detector or a Wi-Fi link is slow; a dropped frame is replaced by the
  next one 200 ms later. ``frame_congestion = "block"`` for recording-grade runs (nothing lost).
- poses: reliable, congestion **BLOCK** — 200-byte messages that cannot congest a link, and a gap in the
  pose stream makes frames un-locatable (the camera pose is interpolated between bracketing poses).
- stamps: a source's own clock is mapped onto the wall clock (``restamp``), so latency measured from a
  frame's stamp is real, and a looped run keeps time increasing.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from agents.sources import open_source
from fleet import bus, images, keys, messages
from fleet.conf import ConfigError, merge_conf
from fleet.config import FleetConfig, RobotConf
from fleet.messages import PoseMsg
from fleet.source import CameraSpec, PoseEvent, Source, SourceError, make_frame

SourceOpener = Callable[[str, dict[str, CameraSpec], float], Source]
"""Opens a source string with the robot's cameras and pose rate (``agents.sources.open_source`` knows the
robot-side kinds; ``fleetwatch.sources.open_source`` every kind)."""

log = logging.getLogger(__name__)

default_conf: dict[str, Any] = {
    "encoding": "jpeg",  # jpeg | png | raw (BGR8): what frames carry on the wire
    "jpeg_quality": 90,  # 1..100
    "png_compression": 1,  # 0..9; 1 is ~4x faster than the default 3 and barely larger
    "rate_scale": 1.0,  # > 1 plays a recorded/simulated source faster than real time
    "loop": False,  # restart a non-live source at its end
    "restamp": True,  # map source stamps onto the wall clock
    "frame_congestion": "drop",  # drop | block (see module docstring)
    "pose_congestion": "block",
    "wait_subscribers_s": 0.0,  # wait up to this long for someone to subscribe to the robot's keys
    "loop_gap_s": 0.2,  # source time inserted between two passes of a looped source
}


@dataclass
class AgentCounts:
    frames: int = 0
    poses: int = 0
    skipped: int = 0  # frames not sent: throttled to the camera's rate, or undecodable
    errors: int = 0  # puts that raised
    rejected: int = 0  # frames refused from their header (over the pixel cap, mislabelled): also in skipped
    bad_poses: int = 0  # poses with a non-finite value or a non-unit quaternion: also in skipped


def check_conf(conf: dict[str, Any]) -> dict[str, Any]:
    """Validate the agent settings (after ``merge_conf``); errors name the setting and the valid values."""
    if conf["encoding"] not in ("jpeg", "png", "raw"):
        raise ConfigError(f"agent: encoding {conf['encoding']!r}; expected jpeg, png or raw")
    for k in ("frame_congestion", "pose_congestion"):
        if conf[k] not in ("drop", "block"):
            raise ConfigError(f"agent: {k} {conf[k]!r}; expected drop or block")
    if not 1 <= int(conf["jpeg_quality"]) <= 100:
        raise ConfigError(f"agent: jpeg_quality {conf['jpeg_quality']!r}; expected 1..100")
    if not float(conf["rate_scale"]) > 0:
        raise ConfigError(f"agent: rate_scale {conf['rate_scale']!r}; expected a positive number")
    return conf


class _Throttle:
    """Keep a camera at its configured rate (in source time): a 30 Hz camera feeds a 5 Hz robot."""

    def __init__(self, rate_hz: float) -> None:
        self.period = 1.0 / rate_hz if rate_hz > 0 else 0.0
        self.due: float | None = None

    def keep(self, stamp: float) -> bool:
        if self.period <= 0:
            return True
        if self.due is not None and stamp < self.due - 0.25 * self.period:
            return False
        self.due = (self.due + self.period) if self.due is not None and stamp - self.due < self.period \
            else stamp + self.period
        return True


def camera_map(source: Source, robot: RobotConf, seen: str) -> str:
    """The configured camera a source camera publishes as: same name, or the robot's only camera."""
    names = [c.name for c in robot.cameras]
    if seen in names:
        return seen
    if len(names) == 1:
        return names[0]
    raise SourceError(f"source {source.spec!r} has camera {seen!r}, which robot {robot.robot_id!r} does not "
                      f"have (cameras: {names}); name it with :camera=NAME")


def robot_cameras(robot: RobotConf) -> dict[str, CameraSpec]:
    return {c.name: (c.intrinsics, c.extrinsics, c.rate_hz) for c in robot.cameras}


def main(conf: FleetConfig, robot_id: str, source: str | Source, *, agent_conf: dict[str, Any] | None = None,
         connect: Sequence[str] | None = None, listen: Sequence[str] | None = None,
         opener: SourceOpener | None = None, duration: float | None = None,
         stop_event: threading.Event | Any = None) -> AgentCounts:
    """Publish ``source`` as robot ``robot_id`` until it ends, ``duration`` passes or ``stop_event`` is set.

    A source string is opened with ``opener`` (default ``agents.sources.open_source``); the source is
    checked against the robot's cameras *before* the bus is joined (``bus.join`` with ``connect`` /
    ``listen``), so a bad source is a ``SourceError`` even with no router running; it is closed at the end.
    """
    import zenoh

    aconf = check_conf(merge_conf(default_conf, agent_conf, "agent"))
    robot = conf.robot(robot_id)
    stop = stop_event if stop_event is not None else threading.Event()
    src = source if isinstance(source, Source) else (opener or open_source)(
        source, robot_cameras(robot), robot.pose_rate_hz)
    try:
        if aconf["loop"] and src.live:
            raise SourceError(f"source {src.spec!r} is live and cannot be looped")
        for name in src.cameras:  # a camera the robot does not have is an error before joining the bus
            camera_map(src, robot, name)
    except SourceError:
        src.close()
        raise
    log.info("agent %s: source %s, settings %s", robot_id, src.spec, aconf)
    cc = {"drop": zenoh.CongestionControl.DROP, "block": zenoh.CongestionControl.BLOCK}
    counts = AgentCounts()
    enc = zenoh.Encoding(bus.MSGPACK)
    with src, bus.join(conf.bus, connect=connect, listen=listen) as session:
        token = session.liveliness().declare_token(keys.robot_alive(conf.site, robot_id))
        attach = getattr(src, "attach", None)  # a bus source (ros2:) subscribes on the agent's own session
        if attach is not None:
            attach(session, stop)
        pose_pub = session.declare_publisher(
            keys.pose(conf.site, robot_id), encoding=enc, congestion_control=cc[aconf["pose_congestion"]],
            reliability=zenoh.Reliability.RELIABLE)
        image_pubs = {c.name: session.declare_publisher(
            keys.image(conf.site, robot_id, c.name), encoding=enc, congestion_control=cc[aconf["frame_congestion"]],
            reliability=zenoh.Reliability.RELIABLE, express=True) for c in robot.cameras}
        try:
            _wait_subscribers([pose_pub, *image_pubs.values()], float(aconf["wait_subscribers_s"]), stop)
            _publish(src, robot, aconf, pose_pub, image_pubs, counts, stop, duration)
        finally:
            for p in (pose_pub, *image_pubs.values()):
                p.undeclare()
            token.undeclare()
    log.info("agent %s: published %d frames, %d poses (%d skipped, %d errors)", robot_id, counts.frames,
             counts.poses, counts.skipped, counts.errors)
    return counts


def _wait_subscribers(pubs: list[Any], timeout: float, stop: Any) -> None:
    """Wait until anyone subscribes to one of the robot's keys (or the timeout): a detector or recorder.

    Once one key has a subscriber, the others get up to 0.5 s more: a subscription to the whole robot
    reaches each publisher separately, and a frame put before its publisher knows is not sent.
    """
    end = time.monotonic() + timeout
    grace_end: float | None = None
    while timeout > 0 and time.monotonic() < end and not stop.is_set():
        matched = [p.matching_status.matching for p in pubs]
        if all(matched):
            return
        if any(matched):
            grace_end = grace_end if grace_end is not None else time.monotonic() + 0.5
            if time.monotonic() >= grace_end:
                return
        stop.wait(0.05)
    if timeout > 0 and not stop.is_set():
        log.warning("no subscriber after %.1f s; publishing anyway", timeout)


def _publish(src: Source, robot: RobotConf, aconf: dict[str, Any], pose_pub: Any, image_pubs: dict[str, Any],
             counts: AgentCounts, stop: Any, duration: float | None) -> None:
    """The pacing loop: each event waits for its time (source time / rate_scale), then is published."""
    robot_id = robot.robot_id
    scale = float(aconf["rate_scale"])
    restamp = bool(aconf["restamp"]) and not src.live  # a live camera's capture stamps are already real
    rates = {c.name: c.rate_hz for c in robot.cameras}
    sizes = {c.name: (c.intrinsics.width, c.intrinsics.height) for c in robot.cameras}
    throttles: dict[str, _Throttle] = {}
    cams: dict[str, str] = {}
    frame_seq: dict[str, int] = {}
    pose_seq = 0
    wall0 = mono0 = 0.0
    end = None if duration is None else time.monotonic() + duration
    offset = 0.0  # source time of the passes before this one (loop)
    s0: float | None = None
    lagging = False
    while not stop.is_set():
        first = last = None
        for ev in src.events():
            if stop.is_set() or (end is not None and time.monotonic() >= end):
                return
            first = ev.stamp if first is None else first
            last = ev.stamp
            if s0 is None:  # the clock starts at the first event (a source may take a while to start)
                s0 = ev.stamp
                wall0, mono0 = time.time(), time.monotonic()
            t = offset + ev.stamp - s0  # source seconds since the start, increasing across passes
            delay = mono0 + t / scale - time.monotonic()
            if delay > 0 and stop.wait(delay):
                return
            if delay < -1.0 and not lagging and math.isfinite(scale):  # the source (a renderer) cannot keep up
                log.warning("agent %s: source %s is %.1f s behind real time x%g; stamps keep the source's "
                            "timing", robot_id, src.spec, -delay, scale)
            lagging = delay < -1.0
            stamp = wall0 + t / scale if restamp else ev.stamp
            if isinstance(ev, PoseEvent):
                why = messages.pose_problem(ev.pose)
                if why:  # every receiver would refuse it: say so here, once per kind, and skip it
                    counts.skipped += 1
                    if counts.bad_poses == 0:
                        log.warning("agent %s: skipping a pose that %s (source %s; counted)", robot_id, why, src.spec)
                    counts.bad_poses += 1
                    continue
                msg = PoseMsg(robot_id, stamp, pose_seq, ev.pose)
                if _put(pose_pub, messages.encode(msg), pose_seq, robot_id, counts):
                    counts.poses += 1
                pose_seq += 1
                continue
            cam = cams.get(ev.camera) or cams.setdefault(ev.camera, camera_map(src, robot, ev.camera))
            if not throttles.setdefault(cam, _Throttle(rates[cam])).keep(t):
                counts.skipped += 1
                continue
            seq = frame_seq.get(cam, 0)
            try:
                frame = make_frame(ev, robot_id, cam, seq, stamp, encoding=aconf["encoding"],
                                   jpeg_quality=aconf["jpeg_quality"], png_compression=aconf["png_compression"])
            except ValueError as e:  # SourceError and ImageError are ValueErrors
                log.warning("agent %s: skipping frame of %s: %s", robot_id, cam, e)
                counts.skipped += 1
                counts.rejected += isinstance(e, images.ImageRejected)
                continue
            if seq == 0 and (frame.width, frame.height) != sizes[cam]:
                log.warning("agent %s: camera %s frames are %dx%d but fleet.toml says %dx%d", robot_id, cam,
                            frame.width, frame.height, *sizes[cam])
            if _put(image_pubs[cam], messages.encode(frame), seq, robot_id, counts):
                counts.frames += 1
            frame_seq[cam] = seq + 1
        if not aconf["loop"] or first is None or last is None:
            return
        offset += (last - first) + float(aconf["loop_gap_s"])


def _put(pub: Any, data: bytes, seq: int, robot_id: str, counts: AgentCounts) -> bool:
    import zenoh

    try:
        pub.put(data, attachment=messages.attachment(seq, robot_id))
        return True
    except zenoh.ZError as e:
        counts.errors += 1
        log.warning("agent %s: put failed: %s", robot_id, e)
        return False
