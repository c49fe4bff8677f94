"""ROS bags into fleetwatch runs: ``fleetwatch store import BAG --robot R --out RUN.mcap`` and ``fleetwatch
replay BAG`` (the commands: ``fleetwatch.commands.store``, ``fleetwatch.commands.replay``).

Why at the composition root: a bag is read by the agents' side (``agents.rosbag``), written into a run
by the store's (``store.mcap_io``) and replayed through the agent's loop — neither package imports the other.

- **import** converts a bag (``agents.rosbag``) into a fleetwatch run file (``store.mcap_io``): the frames
  as the agent would publish them (JPEG bags pass through byte-identical), the base poses in the map, and
  the camera's intrinsics (CameraInfo) and extrinsics (``/tf_static``) as its ``camera_info``. The store
  then serves it like any clean run (``fleetwatch store serve --run RUN.mcap``). The file is written to
  ``RUN.mcap.partial`` and renamed when complete: a bag that fails half-way (truncated) leaves nothing.
- **replay** publishes a bag as a robot of ``fleet.toml`` through the agent's publishing loop (keys,
  attachment, liveliness), with replay's quality of service: congestion BLOCK, header stamps kept.
  Why not a bag → MCAP → replay: the bag is streamed once, and the agent already maps a source's
  camera onto the robot's and throttles it to the configured rate (a 30 Hz camera feeds a 5 Hz robot).
"""

from __future__ import annotations

import logging
import math
import os
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents import agent
from agents.rosbag import RosbagSource
from fleet.conf import ConfigError
from fleet.config import FleetConfig
from fleet.messages import PoseMsg
from fleet.source import ImageEvent, PoseEvent, SourceError, make_frame
from store.mcap_io import RunWriter

log = logging.getLogger(__name__)


@dataclass
class ImportCounts:
    frames: int = 0
    poses: int = 0
    skipped: int = 0  # frames that did not decode or convert


def import_bag(conf: FleetConfig, bag: str | Path, robot_id: str, out: str | Path, *,
               options: dict[str, str] | None = None, encoding: str = "jpeg", views: bool = True,
               progress: bool = False) -> ImportCounts:
    """Convert ``bag`` into the run file ``out`` as robot ``robot_id`` (see the module docstring).

    Raises ``agents.rosbag.BagError`` (bad bag, topic or frame) or ``SourceError`` (a camera the robot
    does not have); nothing is left at ``out`` (nor its ``.partial``) then.
    """
    robot = conf.robot(robot_id)
    src = RosbagSource(f"rosbag:{bag}", bag, cameras=agent.robot_cameras(robot), progress=progress,
                       **(options or {}))
    cam = agent.camera_map(src, robot, src.camera)
    cam_conf = next(c for c in robot.cameras if c.name == cam)
    model, ext = src.cameras.get(src.camera, (cam_conf.intrinsics, None))
    if ext is None:
        ext = src.extrinsics
    out = Path(out)
    partial = out.with_name(out.name + ".partial")
    meta = {"robot_id": robot_id, "kind": "rosbag-import", "bag": str(bag), "image_topic": src.selection.image.name,
            "pose_topic": src.selection.pose.name, "camera_frame": src.camera_frame, "base_frame": src.base_frame,
            "map_frame": src.map_frame, "distortion_model": str(src.distortion.get("model", "")),
            "distortion": " ".join(f"{v:.9g}" for v in src.distortion.get("coefficients", []))}
    counts = ImportCounts()
    seq = pose_seq = 0
    try:
        with RunWriter(partial, metadata=meta, views=views) as w:
            started = False
            for ev in src.events():
                if not started:
                    w.write_camera_info(robot_id, cam, model, ext, stamp=ev.stamp)
                    started = True
                if isinstance(ev, PoseEvent):
                    w.write_pose(PoseMsg(robot_id, ev.stamp, pose_seq, ev.pose))
                    pose_seq += 1
                elif isinstance(ev, ImageEvent):
                    try:
                        frame = make_frame(ev, robot_id, cam, seq, ev.stamp, encoding=encoding)
                    except (ValueError, SourceError) as e:
                        log.warning("%s: skipping frame at %.3f: %s", bag, ev.stamp, e)
                        counts.skipped += 1
                        continue
                    w.write_frame(frame)
                    seq += 1
        counts.frames, counts.poses = seq, pose_seq
        if not counts.frames or not counts.poses:
            raise SourceError(f"bag {bag}: {counts.frames} frames and {counts.poses} poses converted; a run needs both")
        os.replace(partial, out)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    log.info("imported %s as %s/%s: %d frames, %d poses → %s", bag, robot_id, cam, counts.frames, counts.poses, out)
    return counts


def replay_robot(conf: FleetConfig, bag: str | Path, as_robot: str | None) -> str:
    """The robot a bag is published as: ``--as``, else the only robot of ``fleet.toml``."""
    if as_robot is not None:
        conf.robot(as_robot)
        return as_robot
    ids = [r.robot_id for r in conf.robots]
    if len(ids) != 1:
        raise ConfigError(f"a bag carries no robot id: replay {bag} as one of {ids} with --as ROBOT")
    return ids[0]


def replay_bag(conf: FleetConfig, bag: str | Path, robot_id: str, *, rate: float | None = 1.0,
               loop: bool = False, options: dict[str, str] | None = None, connect: Sequence[str] | None = None,
               listen: Sequence[str] | None = None, stop_event: threading.Event | Any = None,
               wait_subscribers_s: float = 0.0, progress: bool = False) -> agent.AgentCounts:
    """Publish ``bag`` as robot ``robot_id`` (``rate`` None = as fast as possible); returns ``AgentCounts``.

    Header stamps are published as they are; a looped replay maps them onto the wall clock instead, so
    stamps keep increasing across passes.
    """
    robot = conf.robot(robot_id)
    src = RosbagSource(f"rosbag:{bag}", bag, cameras=agent.robot_cameras(robot), progress=progress,
                       **(options or {}))
    aconf = {"frame_congestion": "block", "pose_congestion": "block", "restamp": loop, "loop": loop,
             "rate_scale": math.inf if rate is None else float(rate), "wait_subscribers_s": wait_subscribers_s}
    return agent.main(conf, robot_id, src, agent_conf=aconf, connect=connect, listen=listen,
                      stop_event=stop_event)
