"""``fleetwatch ros2-out``: the site's anomaly reports as ROS 2 topics on rmw_zenoh (``monitor.ros2_out``)."""

from __future__ import annotations

import argparse
import logging
import sys

from fleet import roles, ros
from fleet.bus import BusError
from fleetwatch import args as common
from fleetwatch.procs import stop_on_signals
from monitor import ros2_out

log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    common.add_bus_arguments(parser)
    parser.add_argument("--domain", default=None, help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID or 0)")
    parser.add_argument("--namespace", default="/fleetwatch", help="topic namespace (default /fleetwatch)")


def run(args: argparse.Namespace) -> int:
    conf = roles.as_member(common.load_config(args), roles.MONITOR)  # reads reports like the monitor
    try:
        with stop_on_signals() as stop:
            n = ros2_out.main(conf, stop, domain=args.domain, namespace=args.namespace, **common.bus_overrides(args))
    except ros.RosContractError as e:
        print(f"fleetwatch ros2-out: {e}", file=sys.stderr)
        return 2
    except BusError as e:  # a runtime failure (1), not bad input (2)
        print(f"fleetwatch ros2-out: {e}", file=sys.stderr)
        return 1
    log.info("ros2-out: published %d reports", n)
    return 0
