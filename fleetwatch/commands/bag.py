"""``fleetwatch bag info BAG``: a ROS bag's topics (type, count), and what fleetwatch would read from it.

Prints the topic table, then the selection (image, pose and camera-info topics, camera frame, base and
map frames, intrinsics, extrinsics) with the flags given, or why there is none (an ambiguous choice lists
the candidates). Exit 0 when the bag can be read (even if a choice is needed), 2 when it cannot or when
the flags given name topics or frames that do not work. (The bag reading is ``agents.rosbag``'s.)
"""

from __future__ import annotations

import argparse
import sys

from agents.rosbag import BagError, RosbagSource, format_topics, open_reader, topics
from fleetwatch import args as common


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bag_command", metavar="ACTION")
    p = sub.add_parser("info", help="list a bag's topics and the ones fleetwatch would read")
    p.add_argument("bag", help="ROS 2 bag directory, .mcap or .db3 file, or ROS 1 .bag file")
    common.add_ros_arguments(p)


def info(path: str, options: dict[str, str]) -> tuple[str, bool]:
    """(report text, usable as asked); ``BagError`` when the bag cannot be read at all."""
    reader = open_reader(path)
    try:
        infos = topics(reader)
        head = [f"bag {path}: {'ROS 2' if reader.is2 else 'ROS 1'}, {reader.message_count} messages, "
                f"{reader.duration / 1e9:.1f} s", format_topics(infos)]
    finally:
        reader.close()
    try:
        src = RosbagSource(f"rosbag:{path}", path, **options)
    except BagError as e:
        return "\n".join([*head, "", f"fleetwatch cannot read it as is: {e}"]), not options
    sel = src.selection
    lines = [*head, "", "fleetwatch reads:",
             f"  camera {src.camera}: {sel.image.name} ({sel.image.msgtype}, {sel.image.count} frames), "
             f"frame {src.camera_frame}",
             f"  poses: {sel.pose.name} ({sel.pose.msgtype}, {sel.pose.count}) of {src.pose_child} in "
             f"{src.pose_frame} → base {src.base_frame} in {src.map_frame}",
             f"  intrinsics: {src.model if src.model is not None else 'none in the bag (fleet.toml)'}"
             + (f" from {sel.camera_info.name}" if sel.camera_info else ""),
             f"  distortion: {src.distortion.get('model', '-')} {src.distortion.get('coefficients', [])}",
             f"  extrinsics {src.base_frame} → {src.camera_frame}: position "
             f"{tuple(round(v, 4) for v in src.extrinsics.position)} orientation "
             f"{tuple(round(v, 4) for v in src.extrinsics.orientation)}"]
    return "\n".join(lines), True


def run(args: argparse.Namespace) -> int:
    if getattr(args, "bag_command", None) != "info":
        print("fleetwatch bag: choose an action: info", file=sys.stderr)
        return 2
    try:
        text, ok = info(args.bag, common.ros_options(args))
    except BagError as e:
        print(f"fleetwatch bag info: {e}", file=sys.stderr)
        return 2
    print(text)
    return 0 if ok else 2
