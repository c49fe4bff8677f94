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
    parser.add_argument("--add-operator", metavar="NAME",
                        help="add (or replace) operator NAME in the [monitor] accounts file and exit; the password "
                             "is asked twice, or read from the first line of stdin when it is not a terminal")


def add_operator(conf, name: str) -> int:
    """``--add-operator NAME``: hash a password into the accounts file named by ``[monitor] accounts``."""
    import getpass

    from monitor.auth import add_account

    if not conf.monitor.accounts:
        raise ConfigError("--add-operator needs [monitor] accounts = \"FILE\" in fleet.toml (where operators live)")
    path = conf.path(conf.monitor.accounts)
    if sys.stdin.isatty():
        pw = getpass.getpass(f"password for {name}: ")
        if pw != getpass.getpass("again: "):
            raise ConfigError("the two passwords differ")
    else:
        pw = sys.stdin.readline().rstrip("\r\n")
    add_account(path, name, pw)
    print(f"operator {name!r} saved in {path}")
    return 0


def run(args: argparse.Namespace) -> int:
    conf = common.load_config(args)
    if args.add_operator:
        return add_operator(conf, args.add_operator)
    conf = roles.as_member(conf, roles.MONITOR)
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
