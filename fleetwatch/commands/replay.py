"""``fleetwatch replay FILE.mcap [--rate R|max] [--loop] [--as ROBOT]``: a recording into the bus."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from fleet.bus import BusError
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
    parser.add_argument("file", help="MCAP recording (fleetwatch store record / store export)")
    parser.add_argument("--rate", type=_rate, default=1.0, help="speed factor, or 'max' (default 1)")
    parser.add_argument("--loop", action="store_true", help="start again at the end")
    parser.add_argument("--as", dest="as_robot", default=None, metavar="ROBOT", help="publish as this robot id")
    parser.add_argument("--robot", action="append", default=None, help="only this robot of the file (repeatable)")
    common.add_bus_arguments(parser)
    parser.add_argument("--wait-subscribers", type=float, default=0.0, metavar="S",
                        help="wait up to S seconds for subscribers before publishing")


def run(args: argparse.Namespace) -> int:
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
