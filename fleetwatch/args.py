"""The arguments every fleet command shares, declared once: ``--config``, and ``--connect`` / ``--listen``
for the commands that join the bus (their meaning is ``fleet.bus``'s)."""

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
