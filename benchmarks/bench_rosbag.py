"""Read speed of ROS 2 bags against fleetwatch's native MCAP: image frames per second, 640×480.

Usage: ``python benchmarks/bench_rosbag.py [--frames N] [--rounds R] [--dir DIR]`` (needs
``pip install mcap-ros2-support``, which fleetwatch itself does not depend on).

Writes one simulated run (``agents.sim``, 640×480, frames at 5 Hz cycled from 30 rendered ones, odometry
at 20 Hz) in each layout — a ROS 2 bag in mcap and in sqlite3 storage (rosbags' writer,
``agents/rosbag_write.py``), and fleetwatch's own run file (``store.mcap_io``, wire channels only) — once
with JPEG frames (``CompressedImage``, q90) and once raw (``Image`` bgr8, 921,600 B). Then times, in one
process, round-robin so each sees the same load:

- **rosbags**: ``AnyReader.messages`` on the image topic + ``deserialize`` (CDR → message object);
- **mcap-ros2-support**: ``make_reader(..., decoder_factories=[DecoderFactory()])`` and
  ``iter_decoded_messages`` on the image topic (the mcap storage's file; it reads no sqlite3);
- **native**: ``mcap_io.read_messages`` (msgpack → ``Frame``) of the fleetwatch run file;
- **source**: what an agent gets — ``RosbagSource.events()`` (frames + poses in header-stamp order, raw
  images converted to BGR) against ``McapSource.events()`` for the native file.

Frames per second = frames / the lowest wall time of ``--rounds`` passes. Prints a markdown table.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from importlib.metadata import version  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # this checkout's code, not the fleetwatch the venv has installed

TOPIC = {"jpeg": "/front/image_raw/compressed", "raw": "/front/image_raw"}


def _events(n_frames: int):
    """A 640×480 simulated pass: 30 rendered frames cycled to ``n_frames`` at 5 Hz, poses at 20 Hz."""
    from agents.sim import make_site
    from agents.sources import ImageEvent, PoseEvent

    run = make_site("office", 1).run("reference", n_frames=30)
    images = [run.frame(i).image for i in range(len(run))]
    t0 = 1.7e9
    for i in range(n_frames * 4):
        t = t0 + i / 20.0
        yield PoseEvent(t, run.poses[i % len(run.poses)].pose)
        if i % 4 == 0:
            yield ImageEvent(t, "front", image=images[(i // 4) % len(images)])


def write_files(d: Path, n_frames: int, encoding: str) -> dict[str, Path]:
    from agents.rosbag_write import write_events
    from agents.sim import DEFAULT_CAMERA, DEFAULT_EXTRINSICS
    from fleet.messages import PoseMsg
    from fleet.source import ImageEvent, make_frame
    from store.mcap_io import RunWriter

    out = {}
    for storage in ("mcap", "sqlite3"):
        p = d / f"bag_{encoding}_{storage}"
        write_events(p, _events(n_frames), "front", DEFAULT_CAMERA, DEFAULT_EXTRINSICS, storage=storage,
                     encoding=encoding)
        out[storage] = p
    native = d / f"native_{encoding}.mcap"
    seq = pose_seq = 0
    with RunWriter(native, views=False) as w:
        w.write_camera_info("r1", "front", DEFAULT_CAMERA, DEFAULT_EXTRINSICS)
        for ev in _events(n_frames):
            if isinstance(ev, ImageEvent):
                w.write_frame(make_frame(ev, "r1", "front", seq, ev.stamp, encoding=encoding))
                seq += 1
            else:
                w.write_pose(PoseMsg("r1", ev.stamp, pose_seq, ev.pose))
                pose_seq += 1
    out["native"] = native
    return out


def read_rosbags(path: Path, topic: str) -> int:
    from rosbags.highlevel import AnyReader

    from agents.rosbag import default_typestore

    n = 0
    with AnyReader([path], default_typestore=default_typestore()) as r:
        conns = [c for c in r.connections if c.topic == topic]
        for conn, _t, raw in r.messages(connections=conns):
            msg = r.deserialize(raw, conn.msgtype)
            n += len(msg.data) > 0
    return n


def read_mcap_ros2(path: Path, topic: str) -> int:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    f = next(path.glob("*.mcap"))
    n = 0
    with f.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _s, _c, _m, msg in reader.iter_decoded_messages(topics=[topic]):
            n += len(msg.data) > 0
    return n


def read_native(path: Path) -> int:
    from fleet.messages import Frame
    from store import mcap_io

    return sum(isinstance(m, Frame) and len(m.data) > 0 for m in mcap_io.read_messages(path))


def source_bag(path: Path, topic: str) -> int:
    from agents.rosbag import RosbagSource
    from agents.sources import ImageEvent

    n = 0
    for ev in RosbagSource("bench", path, image_topic=topic).events():
        if isinstance(ev, ImageEvent):
            n += (ev.image if ev.image is not None else ev.data) is not None
    return n


def source_native(path: Path) -> int:
    from agents.sources import ImageEvent, McapSource

    return sum(isinstance(ev, ImageEvent) for ev in McapSource("bench", str(path)).events())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200, help="frames per file (default 200)")
    ap.add_argument("--rounds", type=int, default=3, help="passes per reader; the fastest counts (default 3)")
    ap.add_argument("--dir", default=None, help="where to write the files (default: a temporary directory)")
    args = ap.parse_args()
    import cv2

    cv2.setNumThreads(1)
    d = Path(args.dir or tempfile.mkdtemp(prefix="bench_rosbag_"))
    d.mkdir(parents=True, exist_ok=True)
    rows = []
    try:
        for enc in ("jpeg", "raw"):
            files = write_files(d, args.frames, enc)
            topic = TOPIC[enc]
            size = {k: sum(f.stat().st_size for f in (p.rglob("*") if p.is_dir() else [p]))
                    for k, p in files.items()}
            bag, sql, native = files["mcap"], files["sqlite3"], files["native"]
            cases: list[tuple[str, str, Callable[[], int]]] = [
                ("ROS 2 bag, mcap", "rosbags", lambda p=bag, t=topic: read_rosbags(p, t)),
                ("ROS 2 bag, mcap", "mcap-ros2-support", lambda p=bag, t=topic: read_mcap_ros2(p, t)),
                ("ROS 2 bag, sqlite3", "rosbags", lambda p=sql, t=topic: read_rosbags(p, t)),
                ("fleetwatch MCAP", "native (mcap_io.read_messages)", lambda p=native: read_native(p)),
                ("ROS 2 bag, mcap", "RosbagSource.events()", lambda p=bag, t=topic: source_bag(p, t)),
                ("fleetwatch MCAP", "McapSource.events()", lambda p=native: source_native(p)),
            ]
            best = [float("inf")] * len(cases)
            counts = [0] * len(cases)
            for _ in range(args.rounds):
                for i, (_f, _r, fn) in enumerate(cases):
                    t = time.perf_counter()
                    counts[i] = fn()
                    best[i] = min(best[i], time.perf_counter() - t)
            for (fmt, reader, _fn), t, n in zip(cases, best, counts, strict=True):
                key = "native" if fmt.startswith("fleetwatch") else ("sqlite3" if "sqlite3" in fmt else "mcap")
                rows.append((enc, fmt, reader, n, size[key] / 2**20, n / t))
    finally:
        if args.dir is None:
            shutil.rmtree(d, ignore_errors=True)
    print(f"# bench_rosbag: {args.frames} frames 640×480 per file, lowest of {args.rounds} rounds; rosbags "
          f"{version('rosbags')}, mcap-ros2-support {version('mcap-ros2-support')}, mcap {version('mcap')}; "
          f"{platform.machine()}, {os.cpu_count()} CPUs; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    print()
    print("| frames | file | reader | frames read | file MB | frames/s |")
    print("|---|---|---|---|---|---|")
    for enc, fmt, reader, n, mb, fps in rows:
        print(f"| {'JPEG (CompressedImage)' if enc == 'jpeg' else 'raw bgr8 (Image)'} | {fmt} | {reader} | {n} | "
              f"{mb:.1f} | {fps:.0f} |")


if __name__ == "__main__":
    main()
