"""Record a robot's run from the bus to MCAP, export a simulated run, serve reference keyframes.

    fleetwatch store record --robot r1 --out runs/r1_clean.mcap [--duration S]
    fleetwatch store export --site office --seed 1 --robot r1 --out runs/r1_clean.mcap [--kind reference]
    fleetwatch store import BAG --robot r1 --out runs/r1_clean.mcap   (a ROS bag, ``store/rosbag_run.py``)
    fleetwatch store serve  (the reference store service, ``store/serve.py``)
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

log = logging.getLogger(__name__)


def _configure_record(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", required=True, help="robot id (as in fleet.toml)")
    p.add_argument("--out", required=True, help="MCAP file to write")
    p.add_argument("--config", default="fleet.toml", help="fleet config (default: fleet.toml)")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds (default: Ctrl-C)")
    p.add_argument("--connect", action="append", default=None, metavar="EP", help="router endpoint")
    p.add_argument("--wire-only", action="store_true", help="leave out the Foxglove views (half the size)")


def _run_record(args: argparse.Namespace) -> int:
    from fleet import config, procs
    from store.record import record

    conf = config.load(args.config)
    conf.robot(args.robot)  # a ConfigError before anything is opened
    try:
        with procs.stop_on_signals() as stop:
            counts = record(conf, args.robot, args.out, connect=args.connect, duration=args.duration,
                            stop_event=stop, views=not args.wire_only)
    except OSError as e:
        print(f"fleetwatch store record: cannot write {args.out}: {e}", file=sys.stderr)
        return 1
    except Exception as e:
        if type(e).__name__ == "ZError":
            print(f"fleetwatch store record: cannot join the bus: {e}", file=sys.stderr)
            return 1
        raise
    print(f"{args.out}: {counts.frames} frames, {counts.poses} poses, {counts.bad} bad messages skipped")
    return 0


def _configure_export(p: argparse.ArgumentParser) -> None:
    p.add_argument("--site", required=True, help="simulated site name (agents.sim), e.g. office")
    p.add_argument("--seed", type=int, default=0, help="site seed (the site's layout)")
    p.add_argument("--run-seed", type=int, default=0, help="run seed (noise, changes of a query run)")
    p.add_argument("--path", default="main", help="route through the site: main or second (default main)")
    p.add_argument("--frames", type=int, default=None, help="frames per camera (default: the whole route)")
    p.add_argument("--nuisances", default=None, help="none | mild | hard (default: per kind)")
    p.add_argument("--robot", required=True, help="robot id whose cameras (fleet.toml) render the run")
    p.add_argument("--kind", choices=("reference", "query"), default="reference")
    p.add_argument("--out", required=True, help="MCAP file to write (a ROS 2 bag directory with --format ros2-*)")
    p.add_argument("--config", default="fleet.toml", help="fleet config (default: fleet.toml)")
    p.add_argument("--encoding", choices=("jpeg", "png", "raw"), default="jpeg")
    p.add_argument("--wire-only", action="store_true", help="leave out the Foxglove views (half the size)")
    p.add_argument("--format", choices=("mcap", "ros2-mcap", "ros2-sqlite3"), default="mcap",
                   help="a fleetwatch run file (default), or a ROS 2 bag in mcap or sqlite3 storage "
                        "(agents/rosbag_write.py: the layout a ROS robot logs)")


def _run_export(args: argparse.Namespace) -> int:
    from agents.sources import SourceError
    from fleet import config
    from store.record import write_sim_run

    conf = config.load(args.config)
    robot = conf.robot(args.robot)
    if args.format != "mcap":
        from agents.rosbag_write import write_sim_bag

        try:
            c = write_sim_bag(args.out, args.site, args.seed, robot.cameras, args.kind, run_seed=args.run_seed,
                              sim_path=args.path, n_frames=args.frames, pose_rate_hz=robot.pose_rate_hz,
                              nuisances=args.nuisances, storage=args.format.removeprefix("ros2-"),
                              encoding=args.encoding)
        except (SourceError, FileExistsError) as e:
            print(f"fleetwatch store export: {e}", file=sys.stderr)
            return 2
        print(f"{args.out}: {c['frames']} frames, {c['poses']} poses (ROS 2 bag, {args.format.removeprefix('ros2-')})")
        return 0
    try:
        counts = write_sim_run(args.out, args.site, args.seed, args.robot, robot.cameras, args.kind,
                               run_seed=args.run_seed, sim_path=args.path, n_frames=args.frames,
                               pose_rate_hz=robot.pose_rate_hz, nuisances=args.nuisances, encoding=args.encoding,
                               views=not args.wire_only)
    except SourceError as e:
        print(f"fleetwatch store export: {e}", file=sys.stderr)
        return 2
    print(f"{args.out}: {counts.frames} frames, {counts.poses} poses")
    return 0


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="store_command", metavar="ACTION")
    p = sub.add_parser("record", help="record a robot's frames and poses from the bus to MCAP")
    _configure_record(p)
    p.set_defaults(_store_run=_run_record)
    p = sub.add_parser("export", help="write a simulated run straight to MCAP (no bus)")
    _configure_export(p)
    p.set_defaults(_store_run=_run_export)
    from store import rosbag_run

    p = sub.add_parser("import", help="convert a ROS 1 / ROS 2 bag into a clean run (MCAP) for the store")
    rosbag_run.configure_import(p)
    p.set_defaults(_store_run=rosbag_run.run_import)
    try:
        serve = importlib.import_module("store.serve")
    except ModuleNotFoundError as e:
        if e.name != "store.serve":
            raise
        return
    p = sub.add_parser("serve", help="serve reference keyframes and calibration on the bus")
    serve.configure_serve(p)
    p.set_defaults(_store_run=serve.run_serve)


def run(args: argparse.Namespace) -> int:
    fn = getattr(args, "_store_run", None)
    if fn is None:
        print("fleetwatch store: choose an action: record, export, import, serve", file=sys.stderr)
        return 2
    return int(fn(args) or 0)
