"""``fleetwatch agent --robot R --source SOURCE``: publish a robot's frames and poses (``agents.agent``)."""

from __future__ import annotations

import argparse
import sys

from agents import agent
from fleet.bus import BusError
from fleet.source import SourceError
from fleetwatch import args as common
from fleetwatch.procs import stop_on_signals
from fleetwatch.sources import open_source


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", required=True, help="robot id (as in fleet.toml)")
    parser.add_argument("--source", required=True,
                        help="sim:SITE[:seed=N][:kind=reference|query] | folder:RUN_DIR | camera:INDEX|URL"
                             "[:poses=TUM] | mcap:FILE")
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


def run(args: argparse.Namespace) -> int:
    conf = common.load_config(args)
    user = {k: v for k, v in {
        "rate_scale": args.rate_scale, "encoding": args.encoding, "jpeg_quality": args.jpeg_quality,
        "frame_congestion": args.frame_congestion, "wait_subscribers_s": args.wait_subscribers,
        "loop": args.loop or None,
    }.items() if v is not None}
    try:
        with stop_on_signals() as stop:
            agent.main(conf, args.robot, args.source, agent_conf=user, connect=args.connect, listen=args.listen,
                       opener=open_source, duration=args.duration, stop_event=stop)
    except SourceError as e:
        print(f"fleetwatch agent: {e}", file=sys.stderr)
        return 2
    except BusError as e:  # a runtime failure (1), not bad input (2)
        print(f"fleetwatch agent: {e}", file=sys.stderr)
        return 1
    return 0
