"""``fleetwatch replay FILE.mcap [--rate R|max] [--loop] [--as ROBOT]``: a recording into the bus.

A ROS 1 / ROS 2 bag given as FILE is published as one robot of ``fleet.toml`` through the agent's loop
(``fleetwatch.rosbag_run.replay_bag``; the ROS topic and frame flags choose what is read)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from fleet import roles
from fleet.bus import BusError
from fleet.ros import is_bag
from fleet.source import SourceError
from fleetwatch import args as common
from fleetwatch.procs import stop_on_signals
from store import mcap_io, replay

log = logging.getLogger(__name__)


def _rate(text: str) -> float | None:
    if text == "max":
        return None
    try:
        r = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"rate {text!r}: expected a number or 'max'") from None
    if not r > 0:
        raise argparse.ArgumentTypeError(f"rate {text!r}: expected a positive number or 'max'")
    return r


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="MCAP recording (fleetwatch store record / store export), or a ROS 1 / ROS 2 bag")
    parser.add_argument("--rate", type=_rate, default=1.0, help="speed factor, or 'max' (default 1)")
    parser.add_argument("--loop", action="store_true", help="start again at the end")
    parser.add_argument("--as", dest="as_robot", default=None, metavar="ROBOT",
                        help="publish as this robot id (a bag: default the only robot of fleet.toml)")
    parser.add_argument("--robot", action="append", default=None, help="only this robot of the file (repeatable)")
    common.add_bus_arguments(parser)
    parser.add_argument("--wait-subscribers", type=float, default=0.0, metavar="S",
                        help="wait up to S seconds for subscribers before publishing")
    common.add_ros_arguments(parser)


def _run_bag(args: argparse.Namespace) -> int:
    """A bag: published through the agent's loop, as one robot (``fleetwatch.rosbag_run``)."""
    from fleetwatch.rosbag_run import replay_bag, replay_robot

    conf = common.load_config(args)
    if args.robot:
        print(f"fleetwatch replay: {args.file} is a bag, which holds one robot: name it with --as, not --robot",
              file=sys.stderr)
        return 2
    robot_id = replay_robot(conf, args.file, args.as_robot)
    conf = roles.as_member(conf, roles.robot(robot_id))  # a bag replays as its one robot
    try:
        with stop_on_signals() as stop:
            counts = replay_bag(conf, args.file, robot_id, rate=args.rate, loop=args.loop,
                                options=common.ros_options(args), stop_event=stop,
                                wait_subscribers_s=args.wait_subscribers, progress=sys.stderr.isatty(),
                                **common.bus_overrides(args))
    except SourceError as e:
        print(f"fleetwatch replay: {e}", file=sys.stderr)
        return 2
    except BusError as e:  # a runtime failure (1), not bad input (2)
        print(f"fleetwatch replay: {e}", file=sys.stderr)
        return 1
    log.info("replayed %s as %s: %d frames, %d poses", args.file, robot_id, counts.frames, counts.poses)
    return 0


def run(args: argparse.Namespace) -> int:
    if is_bag(args.file):
        return _run_bag(args)
    conf = common.load_config(args)
    if not Path(args.file).is_file():
        print(f"fleetwatch replay: {args.file}: recording does not exist", file=sys.stderr)
        return 2
    try:
        channels = mcap_io.wire_channels(args.file)  # a bad file is an error before joining the bus
    except mcap_io.McapFormatError as e:
        print(f"fleetwatch replay: {e}", file=sys.stderr)
        return 2
    if not any(kind != "camera_info" for kind, _, _ in channels):
        print(f"fleetwatch replay: {args.file} holds no frames, poses or reports", file=sys.stderr)
        return 2
    # on the bus the replay is the robot it publishes as (under [bus.acl], one robot per replay)
    robots = {args.as_robot} if args.as_robot else set(args.robot or []) or {r for k, r, _ in channels
                                                                             if k != "camera_info"}
    conf = roles.as_member(conf, roles.robot(next(iter(robots))) if len(robots) == 1 else "replay")
    try:
        with stop_on_signals() as stop, common.join(conf, args) as session:
            n = replay.replay(session, args.file, conf.site, args.rate, args.as_robot, args.loop, stop, args.robot,
                              wait_subscribers_s=args.wait_subscribers)
    except BusError as e:  # a runtime failure (1), not bad input (2)
        print(f"fleetwatch replay: {e}", file=sys.stderr)
        return 1
    except (mcap_io.McapFormatError, ValueError) as e:
        print(f"fleetwatch replay: {e}", file=sys.stderr)
        return 2
    log.info("replay done: %d messages", n)
    return 0
