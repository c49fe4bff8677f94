"""Record a robot's run from the bus to MCAP, export a simulated run, serve reference keyframes.

    fleetwatch store record --robot r1 --out runs/r1_clean.mcap [--duration S]
    fleetwatch store export --site office --seed 1 --robot r1 --out runs/r1_clean.mcap [--kind reference]
    fleetwatch store export ... --format ros2-mcap|ros2-sqlite3       (a ROS 2 bag, ``agents/rosbag_write.py``)
    fleetwatch store import BAG --robot r1 --out runs/r1_clean.mcap   (a ROS bag, ``fleetwatch/rosbag_run.py``)
    fleetwatch store serve  (the reference store service, ``store/serve.py``)
"""

from __future__ import annotations

import argparse
import logging
import sys

from fleet import roles
from fleet.bus import BusError
from fleet.source import SourceError
from fleetwatch import args as common
from fleetwatch.procs import stop_on_signals
from store import record, serve

log = logging.getLogger(__name__)


def _configure_record(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", required=True, help="robot id (as in fleet.toml)")
    p.add_argument("--out", required=True, help="MCAP file to write")
    common.add_bus_arguments(p)
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds (default: Ctrl-C)")
    p.add_argument("--wire-only", action="store_true", help="leave out the Foxglove views (half the size)")


def _run_record(args: argparse.Namespace) -> int:
    conf = roles.as_member(common.load_config(args), roles.STORE)  # the store's role records
    conf.robot(args.robot)  # a ConfigError before anything is opened
    try:
        with stop_on_signals() as stop:
            counts = record.record(conf, args.robot, args.out, duration=args.duration, stop_event=stop,
                                   views=not args.wire_only, **common.bus_overrides(args))
    except BusError as e:
        print(f"fleetwatch store record: {e}", file=sys.stderr)
        return 1
    except OSError as e:
        print(f"fleetwatch store record: cannot write {args.out}: {e}", file=sys.stderr)
        return 1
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
    common.add_config_argument(p)
    p.add_argument("--encoding", choices=("jpeg", "png", "raw"), default="jpeg")
    p.add_argument("--wire-only", action="store_true", help="leave out the Foxglove views (half the size)")
    p.add_argument("--format", choices=("mcap", "ros2-mcap", "ros2-sqlite3"), default="mcap",
                   help="a fleetwatch run file (default), or a ROS 2 bag in mcap or sqlite3 storage "
                        "(agents/rosbag_write.py: the layout a ROS robot logs)")


def _run_export(args: argparse.Namespace) -> int:
    from fleetwatch.sources import write_sim_run

    conf = common.load_config(args)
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


def _configure_import(p: argparse.ArgumentParser) -> None:
    p.add_argument("bag", help="ROS 2 bag directory, .mcap or .db3 file, or ROS 1 .bag file")
    p.add_argument("--robot", required=True, help="robot id (as in fleet.toml) whose clean run this is")
    p.add_argument("--out", required=True, help="fleetwatch run file (MCAP) to write")
    common.add_config_argument(p)
    p.add_argument("--encoding", choices=("jpeg", "png", "raw"), default="jpeg",
                   help="frame encoding for raw bag images (compressed ones pass through when they agree)")
    p.add_argument("--camera", default=None, help="camera name (default: from the image topic)")
    p.add_argument("--wire-only", action="store_true", help="leave out the Foxglove views (half the size)")
    common.add_ros_arguments(p)


def _run_import(args: argparse.Namespace) -> int:
    from fleetwatch.rosbag_run import import_bag

    conf = common.load_config(args)
    conf.robot(args.robot)  # a ConfigError before the bag is opened
    options = common.ros_options(args)
    if args.camera:
        options["camera"] = args.camera
    try:
        counts = import_bag(conf, args.bag, args.robot, args.out, options=options, encoding=args.encoding,
                            views=not args.wire_only, progress=sys.stderr.isatty())
    except SourceError as e:
        print(f"fleetwatch store import: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"fleetwatch store import: cannot write {args.out}: {e}", file=sys.stderr)
        return 1
    print(f"{args.out}: {counts.frames} frames, {counts.poses} poses ({counts.skipped} frames skipped)")
    return 0


def _configure_serve(p: argparse.ArgumentParser) -> None:
    common.add_bus_arguments(p)
    p.add_argument("--run", action="append", default=[], metavar="FILE.mcap",
                   help="a clean run to serve (repeatable; default: store.runs of the config)")
    p.add_argument("--lazy", action="store_true", help="extract features on first query instead of before serving")


def _run_serve(args: argparse.Namespace) -> int:
    conf = roles.as_member(common.load_config(args), roles.STORE)
    try:
        with stop_on_signals() as stop:
            return serve.main(conf, args.run or None, stop, serve_conf={"eager": not args.lazy},
                              **common.bus_overrides(args))
    except serve.StoreError as e:
        print(f"fleetwatch store serve: {e}", file=sys.stderr)
        return 1


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="store_command", metavar="ACTION")
    for name, help_, conf_fn, run_fn in (
        ("record", "record a robot's frames and poses from the bus to MCAP", _configure_record, _run_record),
        ("export", "write a simulated run straight to MCAP (no bus)", _configure_export, _run_export),
        ("import", "convert a ROS 1 / ROS 2 bag into a clean run (MCAP) for the store", _configure_import,
         _run_import),
        ("serve", "serve reference keyframes and calibration on the bus", _configure_serve, _run_serve),
    ):
        p = sub.add_parser(name, help=help_)
        conf_fn(p)
        p.set_defaults(_store_run=run_fn)


def run(args: argparse.Namespace) -> int:
    fn = getattr(args, "_store_run", None)
    if fn is None:
        print("fleetwatch store: choose an action: record, export, import, serve", file=sys.stderr)
        return 2
    return int(fn(args) or 0)
