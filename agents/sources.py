"""The robot-side sources: the simulator, a run directory, a camera or video file, a ROS bag
(``agents.rosbag``) and a live ROS 2 robot on rmw_zenoh (``agents.ros2_live``).

Each implements ``fleet.source.Source`` (one time-ordered stream of ``PoseEvent`` and ``ImageEvent``);
the source-string grammar is in ``fleet.source``. ``mcap:`` recordings are read by the store
(``store.mcap_source``); ``fleetwatch.sources.open_source`` opens every kind.
"""

from __future__ import annotations

import heapq
import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from fleet.geometry import StampedPose
from fleet.source import CameraSpec, Event, ImageEvent, PoseEvent, Source, SourceError, parse_source

# the interface's names are re-exported for one release (they lived here before ``fleet.source``)
__all__ = ["CameraSource", "Event", "FolderSource", "ImageEvent", "PoseEvent", "SimSource", "Source",
           "SourceError", "open_source", "prefetched"]

log = logging.getLogger(__name__)


def _merge(poses: list[StampedPose], frames: Iterator[ImageEvent]) -> Iterator[Event]:
    """Interleave poses and frames by stamp; at equal stamps the pose comes first."""
    pose_events = ((p.stamp, 0, PoseEvent(p.stamp, p.pose)) for p in poses)
    frame_events = ((f.stamp, 1, f) for f in frames)
    for _, _, ev in heapq.merge(pose_events, frame_events, key=lambda t: (t[0], t[1])):
        yield ev


def prefetched(items: Iterator[Any], depth: int = 2) -> Iterator[Any]:
    """Produce ``items`` in a worker thread, ``depth`` ahead, so a slow producer (the renderer) overlaps
    with the agent's waiting instead of delaying the poses due meanwhile. The worker stops when the
    consumer does (generator closed)."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def work() -> None:
        try:
            for item in items:
                while not stop.is_set():
                    try:
                        q.put((True, item), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put((True, done))
        except BaseException as e:  # re-raised in the consumer
            q.put((False, e))

    worker = threading.Thread(target=work, name="source-prefetch", daemon=True)
    worker.start()
    try:
        while True:
            ok, item = q.get()
            if not ok:
                raise item
            if item is done:
                return
            yield item
    finally:
        stop.set()
        while worker.is_alive():
            try:
                q.get(timeout=0.1)
            except queue.Empty:
                pass
        worker.join()


class FolderSource(Source):
    """A run directory (``camera.toml``, ``frames.txt``, ``poses.txt``): images load one at a time."""

    def __init__(self, spec: str, run_dir: str, camera: str | None = None) -> None:
        super().__init__(spec)
        from fleet.dataset import DatasetError, read_run

        try:
            self.run, problems = read_run(run_dir)
        except DatasetError as e:
            raise SourceError(f"source {spec!r}: {e}") from e
        for p in problems:
            log.warning("%s: %s", spec, p)
        if not self.run.frames:
            raise SourceError(f"source {spec!r}: {run_dir}/frames.txt lists no frames")
        self.camera = camera or self.run.camera_name
        self.cameras = {self.camera: (self.run.camera, self.run.extrinsics)}

    def _frames(self) -> Iterator[ImageEvent]:
        for i, (stamp, path) in enumerate(self.run.frames):
            if i in self.run.missing:
                continue
            data = path.read_bytes()
            suffix = path.suffix.lower()
            if suffix in (".jpg", ".jpeg"):
                yield ImageEvent(stamp, self.camera, encoding="jpeg", data=data,
                                 width=self.run.camera.width, height=self.run.camera.height)
            else:  # decode anything else (PNG, ...) and let the agent encode
                try:
                    yield ImageEvent(stamp, self.camera, image=self.run.image(i))
                except ValueError as e:
                    log.warning("%s: skipping frame %s: %s", self.spec, path, e)

    def events(self) -> Iterator[Event]:
        return _merge(self.run.poses, self._frames())


class CameraSource(Source):
    """A live camera (device index or stream URL), or a video file; poses from an optional TUM file.

    Live: frames are stamped at capture (``time.time()``) and the TUM poses are shifted so the first lands
    at the start (a pose file recorded with the camera). A video file is played on its own clock
    (frame ``i`` at ``first pose stamp + i / fps``), so it can be looped and scaled like a recording.
    """

    def __init__(self, spec: str, device: str, poses: str | None = None, camera: str | None = None) -> None:
        super().__init__(spec)
        from fleet.geometry import TumFormatError, read_tum

        self.device: int | str = int(device) if device.isdigit() else device
        self.live = not (isinstance(self.device, str) and Path(self.device).is_file())
        self.camera = camera or "front"
        try:
            self.poses = read_tum(poses) if poses else []
        except TumFormatError as e:
            raise SourceError(f"source {spec!r}: {e}") from e
        self._cap = self._open()

    def _open(self) -> Any:
        import cv2

        cap = cv2.VideoCapture(self.device)
        if not cap.isOpened():
            cap.release()
            raise SourceError(f"source {self.spec!r}: cannot open camera or video {self.device!r}")
        return cap

    def events(self) -> Iterator[Event]:
        if self.live:
            return self._live_events()
        return _merge(self.poses, self._file_frames())

    def _file_frames(self) -> Iterator[ImageEvent]:
        import cv2

        if self._cap is None:
            self._cap = self._open()
        fps = self._cap.get(cv2.CAP_PROP_FPS) or 0.0
        if not fps > 0:
            raise SourceError(f"source {self.spec!r}: video {self.device} does not state its frame rate")
        base = self.poses[0].stamp if self.poses else 0.0
        i = 0
        try:
            while True:
                ok, img = self._cap.read()
                if not ok:
                    return
                yield ImageEvent(base + i / fps, self.camera, image=img)
                i += 1
        finally:
            self._cap.release()
            self._cap = None  # reopened by the next pass (loop)

    def _live_events(self) -> Iterator[Event]:
        t0 = time.time()
        shift = t0 - self.poses[0].stamp if self.poses else 0.0
        i = 0
        while True:
            ok, img = self._cap.read()
            now = time.time()
            if not ok:
                log.warning("%s: camera stopped delivering frames", self.spec)
                return
            while i < len(self.poses) and self.poses[i].stamp + shift <= now:
                yield PoseEvent(self.poses[i].stamp + shift, self.poses[i].pose)
                i += 1
            yield ImageEvent(now, self.camera, image=img)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class SimSource(Source):
    """The simulated site of ``agents.sim``: a clean (``reference``) or changed (``query``) pass.

    Each configured camera renders its own pass along the same route (same site, path and run seed); the
    reported poses come from the first camera's pass. Frames are rendered when they are due.
    """

    def __init__(self, spec: str, site: str, seed: int = 0, kind: str = "query", *, run_seed: int = 0,
                 path: str = "main", n_frames: int | None = None, duration: float | None = None,
                 nuisances: str | None = None, changes: str | None = None,
                 cameras: dict[str, CameraSpec] | None = None, pose_rate_hz: float = 20.0,
                 render_workers: int = 1) -> None:
        super().__init__(spec)
        # > 1: frames rendered ahead in that many processes, for writing a whole pass offline (the first
        # start's clean run); a live agent keeps 1 and renders each frame when it is due
        self.render_workers = max(1, int(render_workers))
        if kind not in ("reference", "query"):
            raise SourceError(f"source {spec!r}: kind {kind!r}; expected reference or query")
        from agents import sim

        if site not in sim.SITES:
            raise SourceError(f"source {spec!r}: unknown site {site!r} (valid: {', '.join(sorted(sim.SITES))})")
        self.site = sim.make_site(site, seed)
        cams = cameras or {"front": (sim.DEFAULT_CAMERA, sim.DEFAULT_EXTRINSICS, 5.0)}
        self.runs: dict[str, Any] = {}
        for name, (model, ext, rate) in cams.items():
            kw: dict[str, Any] = {"seed": run_seed, "camera": model, "extrinsics": ext, "cam_rate_hz": rate,
                                  "pose_rate_hz": pose_rate_hz, "path": path}
            if n_frames is not None or duration is not None:
                kw["n_frames"] = n_frames if n_frames is not None else max(1, int(duration * rate))
            if nuisances is not None:
                kw["nuisances"] = nuisances
            if changes is not None:
                kw["changes"] = changes
            try:
                self.runs[name] = self.site.run(kind, **kw)
            except (ValueError, KeyError) as e:
                raise SourceError(f"source {spec!r}: {e}") from e
        self.cameras = {name: (model, ext) for name, (model, ext, _rate) in cams.items()}

    @property
    def poses(self) -> list[StampedPose]:
        return list(next(iter(self.runs.values())).poses)

    def events(self) -> Iterator[Event]:
        w = self.render_workers
        streams = [((f.stamp, name, ImageEvent(f.stamp, name, image=f.image))
                    for f in (run.frames() if w <= 1 else render_parallel(run, w)))
                   for name, run in self.runs.items()]
        frames = (ev for _, _, ev in heapq.merge(*streams, key=lambda t: (t[0], t[1])))
        return _merge(self.poses, prefetched(frames))


_RUN: Any = None  # the pass a rendering worker process renders frames of (set once by its initializer)


def _init_render(run: Any, parent_pid: int) -> None:
    """A rendering worker: dies with the process that renders the pass (even a ``kill -9`` of it), and
    leaves Ctrl-C to it (the terminal's SIGINT reaches the whole group; the parent stops the pool)."""
    import os
    import signal

    from fleet.lifecycle import set_parent_death_signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    set_parent_death_signal(signal.SIGKILL)
    if os.getppid() != parent_pid:  # it died before the signal was set
        os._exit(1)
    global _RUN
    _RUN = run


def _render(i: int) -> Any:
    return _RUN.frame(i)


def render_parallel(run: Any, workers: int, ahead: int = 4) -> Iterator[Any]:
    """``run.frames()`` rendered by ``workers`` spawned processes, in order, identical frame for frame
    (each frame's noise is seeded by its index). At most ``ahead`` frames per worker are in flight, so a
    long pass never piles up in memory, and a consumer that stops early leaves nothing rendering.
    Spawned, not forked: the caller may hold a Zenoh session, whose threads a fork would copy mid-lock."""
    import multiprocessing as mp
    import os
    from collections import deque
    from concurrent.futures import ProcessPoolExecutor

    _ = run.scene  # prepared once here, so each worker gets it with the pass
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_render,
                             initargs=(run, os.getpid())) as pool:
        pending: deque = deque()
        nxt = 0
        try:
            while nxt < len(run) or pending:
                while nxt < len(run) and len(pending) < ahead * workers:
                    pending.append(pool.submit(_render, nxt))
                    nxt += 1
                yield pending.popleft().result()
        finally:
            for f in pending:
                f.cancel()


def open_source(spec: str, cameras: dict[str, CameraSpec] | None = None, pose_rate_hz: float = 20.0,
                progress: bool = False) -> Source:
    """Open a ``sim:``, ``folder:``, ``camera:``, ``rosbag:`` or ``ros2:`` source string. ``cameras`` (name →
    intrinsics, extrinsics, rate) is the robot's config, used by the simulator to render what the real
    robot's cameras would see (and by a bag or ROS 2 source to compare with its own calibration).
    ``progress``: a file source that supports it (a bag) shows a progress bar on stderr."""
    s = parse_source(spec)
    o = s.options
    if s.kind == "folder":
        return FolderSource(spec, s.arg, camera=o.get("camera"))
    if s.kind == "mcap":
        raise SourceError(f"source {spec!r}: recordings are read by the store (store.mcap_source); open it "
                          "with fleetwatch.sources.open_source, as `fleetwatch agent` does")
    if s.kind == "rosbag":
        from agents.rosbag import RosbagSource, source_kwargs

        return RosbagSource(spec, s.arg, cameras=cameras, progress=progress, **source_kwargs(o))
    if s.kind == "ros2":
        from agents import ros2_live

        return ros2_live.Ros2Source(spec, s.arg, cameras=cameras, **ros2_live.source_kwargs(o))
    if s.kind == "camera":
        if "poses" in o and not Path(o["poses"]).is_file():
            raise SourceError(f"source {spec!r}: pose file {o['poses']} does not exist")
        return CameraSource(spec, s.arg, poses=o.get("poses"), camera=o.get("camera"))
    try:
        seed, run_seed = int(o.get("seed", "0")), int(o.get("run", "0"))
        n_frames = int(o["frames"]) if "frames" in o else None
        duration = float(o["duration"]) if "duration" in o else None
    except ValueError as e:
        raise SourceError(f"source {spec!r}: seed, run and frames must be integers, duration a number ({e})") from e
    return SimSource(spec, s.arg, seed=seed, kind=o.get("kind", "query"), run_seed=run_seed,
                     path=o.get("path", "main"), n_frames=n_frames, duration=duration, nuisances=o.get("nuisances"),
                     changes=o.get("changes"), cameras=cameras, pose_rate_hz=pose_rate_hz)
