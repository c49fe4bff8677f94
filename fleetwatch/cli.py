"""``fleetwatch``: one console script.

Each command module exposes ``configure(parser)`` (adds its arguments) and ``run(args) -> int``, and
keeps heavy imports (torch, zenoh) inside ``run`` so ``fleetwatch --help`` stays fast. The offline tools
(detect, calibrate, eval, sim) live beside the code they drive; the commands that join the bus are in
``fleetwatch.commands`` (they compose several packages: sources, sessions, pipelines).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from fleet.conf import ConfigError

# command -> (module, one-line help). The module owns the command's arguments and behaviour.
COMMANDS: dict[str, tuple[str, str]] = {
    "detect": ("detector.cli_detect", "compare a query image with a reference image"),
    "calibrate": ("detector.cli_calibrate", "self-calibrate the match threshold Δ for a camera"),
    "sim": ("agents.sim.cli", "simulated inspection site: export datasets"),
    "eval": ("detector.evaluate", "score the pipeline on a dataset with ground truth"),
    "agent": ("fleetwatch.commands.agent", "run a robot agent that publishes frames and poses"),
    "store": ("fleetwatch.commands.store", "record clean runs, import ROS bags, serve references"),
    "detect-service": ("fleetwatch.commands.detect_service", "run the detector service on the bus"),
    "replay": ("fleetwatch.commands.replay", "publish an MCAP recording or a ROS bag into the bus"),
    "ros2-out": ("fleetwatch.commands.ros2_out", "publish anomaly reports as ROS 2 topics (rmw_zenoh, vision_msgs)"),
    "bag": ("fleetwatch.commands.bag", "inspect a ROS 1 / ROS 2 bag: topics, and what fleetwatch reads from it"),
    "up": ("fleetwatch.up", "run the whole local fleet demo on this machine"),
    "certs": ("fleetwatch.certs", "make a CA and one certificate per bus identity (mTLS roles)"),
    "monitor": ("fleetwatch.commands.monitor", "serve the anomaly monitor web page"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fleetwatch", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in COMMANDS.items():
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name and e.name.split(".")[0] in ("agents", "detector", "store", "fleet", "monitor", "fleetwatch"):
                continue  # a component not built into this install
            raise
        p = sub.add_parser(name, help=help_, description=(mod.__doc__ or help_).strip().splitlines()[0])
        mod.configure(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)],
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except ConfigError as e:
        print(f"fleetwatch {args.command}: configuration error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
