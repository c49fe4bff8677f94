"""``fleetwatch detect-service [--id D] [--robots r1,r2]``: the detector service on the bus."""

from __future__ import annotations

import argparse

from detector import service
from fleet import roles
from fleet.conf import ConfigError
from fleetwatch import args as common
from fleetwatch.procs import stop_on_signals


def configure(parser: argparse.ArgumentParser) -> None:
    common.add_bus_arguments(parser)
    parser.add_argument("--id", default="d1", help="this detector's id (unique on the bus; default: %(default)s)")
    parser.add_argument("--robots", default="",
                        help="comma-separated robot ids to serve (default: detector.robots, else share all "
                             "robots with the other live detectors)")


def run(args: argparse.Namespace) -> int:
    conf = roles.as_member(common.load_config(args), roles.detector(args.id))
    robots = [r.strip() for r in args.robots.split(",") if r.strip()]
    if args.robots and not robots:
        raise ConfigError(f"--robots {args.robots!r} names no robot")
    with stop_on_signals() as stop:
        return service.main(conf, args.id, robots or None, stop, **common.bus_overrides(args))
