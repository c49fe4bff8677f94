"""``fleetwatch agent --robot R --source SOURCE``: publish a robot's frames and poses (``agents.agent``).

``--image-topic`` ... ``--ros-domain`` are appended to a ``rosbag:`` / ``ros2:`` source string as its options."""

from __future__ import annotations

import argparse
import sys

from agents import agent
from fleet import roles
from fleet.bus import BusError
from fleet.source import SourceError
from fleetwatch import args as common
from fleetwatch.procs import stop_on_signals
from fleetwatch.sources import open_source


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", required=True, help="robot id (as in fleet.toml)")
    parser.add_argument("--source", required=True,
                        help="sim:SITE[:seed=N][:kind=reference|query] | folder:RUN_DIR | camera:INDEX|URL"
                             "[:poses=TUM] | mcap:FILE | rosbag:BAG | ros2:IMAGE_TOPIC (with --pose-topic)")
    common.add_bus_arguments(parser)
    parser.add_argument("--rate-scale", type=float, default=None, help="play the source X times real time")
    parser.add_argument("--loop", action="store_true", help="restart the source at its end")
    parser.add_argument("--encoding", choices=("jpeg", "png", "raw"), default=None, help="frame encoding (jpeg)")
    parser.add_argument("--jpeg-quality", type=int, default=None, help="JPEG quality (90)")
    parser.add_argument("--frame-congestion", choices=("drop", "block"), default=None,
                        help="drop (default: never stall the robot) or block (lose nothing)")
    parser.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    parser.add_argument("--wait-subscribers", type=float, default=None, metavar="S",
                        help="wait up to S seconds for a subscriber before publishing")
    common.add_ros_arguments(parser, domain=True)


def run(args: argparse.Namespace) -> int:
    conf = roles.as_member(common.load_config(args), roles.robot(args.robot))
    source, ros_options = args.source, common.ros_options(args)
    if ros_options and not source.startswith(("rosbag:", "ros2:")):
        print(f"fleetwatch agent: --{next(iter(ros_options)).replace('_', '-')} applies to rosbag: and ros2: "
              f"sources, not {source!r}", file=sys.stderr)
        return 2
    if source.startswith("ros2:") and "image_topic" in ros_options:
        print("fleetwatch agent: a ros2: source names its image topic itself (ros2:/front/image_raw)", file=sys.stderr)
        return 2
    user = {k: v for k, v in {
        "rate_scale": args.rate_scale, "encoding": args.encoding, "jpeg_quality": args.jpeg_quality,
        "frame_congestion": args.frame_congestion, "wait_subscribers_s": args.wait_subscribers,
        "loop": args.loop or None,
    }.items() if v is not None}
    try:
        with stop_on_signals() as stop:
            agent.main(conf, args.robot, common.with_options(source, ros_options), agent_conf=user,
                       connect=args.connect, listen=args.listen, opener=open_source, duration=args.duration,
                       stop_event=stop)
    except SourceError as e:
        print(f"fleetwatch agent: {e}", file=sys.stderr)
        return 2
    except BusError as e:  # a runtime failure (1), not bad input (2)
        print(f"fleetwatch agent: {e}", file=sys.stderr)
        return 1
    return 0
