"""The arguments every fleet command shares, declared once: ``--config``, and ``--connect`` / ``--listen``
for the commands that join the bus (their meaning is ``fleet.bus``'s); and the ROS topic/frame flags of
the commands that read a ROS bag or a live ROS 2 robot (``agents.rosbag``, ``agents.ros2_live``)."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from fleet import config

if TYPE_CHECKING:
    import zenoh

    from fleet.config import FleetConfig


def add_config_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="fleet.toml", help="fleet.toml (default: %(default)s)")


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config``, ``--connect EP`` and ``--listen EP`` (both repeatable) for a command that joins the bus."""
    add_config_argument(parser)
    parser.add_argument("--connect", action="append", default=None, metavar="EP",
                        help="join the bus at this endpoint, e.g. tcp/10.0.0.10:7447 (repeatable; default: "
                             "[bus] connect, else [bus] listen)")
    parser.add_argument("--listen", action="append", default=None, metavar="EP",
                        help="listen at this endpoint too, so others reach this process directly (repeatable)")


ROS_OPTIONS = ("image_topic", "pose_topic", "camera_info_topic", "base_frame", "map_frame", "domain")
"""The ROS flags' destinations, named as the ``rosbag:`` / ``ros2:`` source options (``fleet.source``)."""


def add_ros_arguments(parser: argparse.ArgumentParser, domain: bool = False) -> None:
    """The bag topic/frame flags, shared by ``agent``, ``replay``, ``store import`` and ``bag info``
    (``--ros-domain`` too with ``domain``: a live ``ros2:`` source)."""
    g = parser.add_argument_group("ROS topics and frames (rosbag: and ros2: sources)")
    g.add_argument("--image-topic", default=None, help="image topic (Image or CompressedImage)")
    g.add_argument("--pose-topic", default=None, help="pose topic (Odometry, PoseStamped, PoseWithCovariance…)")
    g.add_argument("--camera-info-topic", default=None, help="CameraInfo topic")
    g.add_argument("--base-frame", default=None, help="robot base frame (default: odometry child frame or base_link)")
    g.add_argument("--map-frame", default=None, help="map frame the poses are wanted in (default: map)")
    if domain:
        g.add_argument("--ros-domain", dest="domain", default=None,
                       help="ROS_DOMAIN_ID of a ros2: source (default: $ROS_DOMAIN_ID or 0)")


def ros_options(args: argparse.Namespace) -> dict[str, str]:
    """The ROS flags given on the command line, as source options."""
    return {k: getattr(args, k) for k in ROS_OPTIONS if getattr(args, k, None) is not None}


def with_options(spec: str, options: dict[str, str]) -> str:
    """``rosbag:PATH`` with the flags' options appended (``:image_topic=/cam/image``), for a source string."""
    return spec + "".join(f":{k}={v}" for k, v in options.items())


def load_config(args: argparse.Namespace) -> FleetConfig:
    """The fleet.toml named by ``--config`` (a ``ConfigError`` names the file, key and value)."""
    return config.load(args.config)


def bus_overrides(args: argparse.Namespace) -> dict[str, list[str] | None]:
    """``connect=`` / ``listen=`` keywords for a ``main`` that joins the bus (``fleet.bus.join``)."""
    return {"connect": args.connect, "listen": args.listen}


def join(conf: FleetConfig, args: argparse.Namespace) -> zenoh.Session:
    """Join the bus as the command line says (``bus.BusError`` when that is not possible)."""
    from fleet import bus

    return bus.join(conf.bus, **bus_overrides(args))
