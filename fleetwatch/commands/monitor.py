"""``fleetwatch monitor [--host H] [--port P] [--db FILE]``: the incident page (``monitor.server``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import msgspec

from fleet import roles
from fleet.conf import ConfigError
from fleetwatch import args as common
from fleetwatch.procs import stop_on_signals
from monitor import server
from monitor.db import DatabaseError


def configure(parser: argparse.ArgumentParser) -> None:
    common.add_bus_arguments(parser)
    parser.add_argument("--host", help="address to serve on (default: [monitor] host)")
    parser.add_argument("--port", type=int, help="port to serve on, 0 = any free one (default: [monitor] port)")
    parser.add_argument("--db", help="SQLite database file (default: [monitor] database)")


def run(args: argparse.Namespace) -> int:
    conf = roles.as_member(common.load_config(args), roles.MONITOR)
    m = conf.monitor
    if args.port is not None and not 0 <= args.port < 65536:
        raise ConfigError(f"--port {args.port}; expected 1..65535 (0: any free port)")
    m = msgspec.structs.replace(
        m, host=args.host or m.host, port=args.port if args.port is not None else m.port,
        database=str(Path(args.db).resolve()) if args.db else m.database)
    conf = msgspec.structs.replace(conf, monitor=m)
    try:
        with stop_on_signals() as stop:
            server.main(conf, stop, **common.bus_overrides(args))
    except (DatabaseError, server.MonitorError) as e:
        print(f"fleetwatch monitor: {e}", file=sys.stderr)
        return 1
    return 0
