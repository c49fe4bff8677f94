"""Shared fixtures for bus tests: a router on a free loopback port, a fleet.toml writer, spawned children.

Every session opened here is closed in teardown and every child is stopped (stop event → SIGTERM →
SIGKILL): a session left open hangs pytest at exit (NOTES: Zenoh pitfalls).
"""

from __future__ import annotations

import contextlib
import functools
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest


@dataclass
class Router:
    """A router-mode session on ``endpoint``; clients join with ``bus.client_of(conf.bus)``."""

    endpoint: str
    port: int
    session: Any


@contextlib.contextmanager
def open_router() -> Iterator[Router]:
    """A router on a port the system picks (bound, never probed: no other process can take it between a
    check and the bind), read back from the router itself."""
    from fleet import bus
    from fleet.config import BusConf

    with bus.open_router(BusConf(mode="router", listen=["tcp/127.0.0.1:0"])) as s:
        ep = bus.bound_endpoints(s)[0]
        yield Router(ep, int(ep.rsplit(":", 1)[1]), s)


@pytest.fixture
def router() -> Iterator[Router]:
    with open_router() as r:
        yield r


@pytest.fixture
def dead_endpoint() -> Iterator[str]:
    """An endpoint where nobody listens: a port bound here for the test (so nobody else gets it), never
    listening, so a client that connects there is refused at once."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        yield f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def alive(pid: int) -> bool:
    """``pid`` is a running process (not gone, not a zombie), from /proc."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except (OSError, IndexError):
        return False


def descendants(pid: int) -> set[int]:
    """Every process below ``pid`` (children of children too), from /proc."""
    out: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                continue
            todo += [k for k in kids if k not in out]
            out.update(kids)
    return out


def wait_until(pred: Callable[[], Any], timeout: float, what: str = "condition", poll: float = 0.02) -> Any:
    """Poll ``pred`` until it returns something true (returned) or ``timeout`` passes (AssertionError)."""
    end = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() >= end:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)


CAMERA_TOML = """
  [[robots.cameras]]
  name = "{name}"
  rate_hz = {rate}
  intrinsics = {{ width = {w}, height = {h}, fx = {f}, fy = {f}, cx = {cx}, cy = {cy} }}
  extrinsics = {{ position = [0.2, 0.0, 1.2], orientation = [-0.5, 0.5, -0.5, 0.5] }}
"""


def fleet_toml(endpoint: str, robots: list[str], *, site: str = "test", size: tuple[int, int] = (320, 240),
               rate_hz: float = 5.0, cameras: tuple[str, ...] = ("front",), extra: str = "",
               detector: str = "", store: str = "") -> str:
    """The text of a small fleet.toml: router at ``endpoint``, robots with ``cameras`` of ``size``."""
    w, h = size
    lines = [f'site = "{site}"', "", "[bus]", 'mode = "router"', f'listen = ["{endpoint}"]', "",
             "[store]", 'root = "runs"', store, "", "[detector]", detector, extra]
    for r in robots:
        lines += ["", "[[robots]]", f'robot_id = "{r}"', "pose_rate_hz = 20.0"]
        for c in cameras:
            lines.append(CAMERA_TOML.format(name=c, rate=rate_hz, w=w, h=h, f=w * 500 / 640, cx=w / 2, cy=h / 2))
    return "\n".join(lines) + "\n"


@pytest.fixture
def write_fleet(tmp_path: Path) -> Callable[..., Any]:
    """``write_fleet(endpoint, robots, **kw)`` → FleetConfig loaded from a tmp fleet.toml (see ``fleet_toml``)."""
    from fleet import config

    def make(endpoint: str, robots: list[str], **kw: Any) -> Any:
        p = tmp_path / "fleet.toml"
        p.write_text(fleet_toml(endpoint, robots, **kw))
        return config.load(p)

    return make


@dataclass
class Children:
    """Spawned children of one test, stopped in teardown whatever the test did."""

    procs: list[tuple[Any, Any]] = field(default_factory=list)

    def spawn(self, target: Callable[..., Any], *args: Any, name: str, **kwargs: Any) -> tuple[Any, Any]:
        from fleetwatch import procs

        pe = procs.spawn(target, *args, name=name, **kwargs)
        self.procs.append(pe)
        return pe

    def stop(self, pe: tuple[Any, Any], timeout: float = 10.0) -> int | None:
        from fleetwatch import procs

        return procs.stop([pe], timeout)[0]


@pytest.fixture
def children() -> Iterator[Children]:
    from fleetwatch import procs

    c = Children()
    yield c
    procs.stop([pe for pe in c.procs if pe[0].is_alive() or pe[0].exitcode is None], timeout=10.0)


class Collector:
    """Decoded messages heard on a key expression (thread-safe list + wait helpers)."""

    def __init__(self, session: Any, key: str, typ: type) -> None:
        from fleet import messages

        self.items: list[Any] = []
        self.bad = 0
        self._cv = threading.Condition()

        def cb(sample: Any) -> None:
            try:
                m = messages.decode(sample.payload.to_bytes(), typ)
            except messages.MessageError:
                with self._cv:
                    self.bad += 1
                return
            with self._cv:
                self.items.append(m)
                self._cv.notify_all()

        self.sub = session.declare_subscriber(key, cb)

    def wait_for(self, pred: Callable[[list[Any]], bool], timeout: float) -> bool:
        end = time.monotonic() + timeout
        with self._cv:
            while not pred(self.items):
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
            return True

    def snapshot(self) -> list[Any]:
        with self._cv:
            return list(self.items)

    def close(self) -> None:
        self.sub.undeclare()


@pytest.fixture
def collect() -> Iterator[Callable[[Any, str, type], Collector]]:
    """``collect(session, key, Type)`` → a ``Collector``; undeclared in teardown."""
    made: list[Collector] = []

    def make(session: Any, key: str, typ: type) -> Collector:
        c = Collector(session, key, typ)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


# --- a tiny synthetic corridor for plumbing tests (a camera sliding sideways along a textured wall) -------
PX_PER_M = 100.0  # image shift per metre of sideways motion


@functools.lru_cache(maxsize=4)
def wall(seed: int = 0, size: tuple[int, int] = (1400, 240)) -> Any:
    """A deterministic textured wall (BGR): blurred noise at several scales plus shapes, so ORB finds corners."""
    import cv2
    import numpy as np

    rng = np.random.default_rng(seed)
    w, h = size
    img = np.zeros((h, w), np.float32)
    for s in (3, 9, 25):
        n = rng.standard_normal((h, w)).astype(np.float32)
        img += cv2.GaussianBlur(n, (0, 0), s) * s
    img = (img - img.min()) / (img.max() - img.min()) * 200 + 20
    out = cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_GRAY2BGR)
    for _ in range(120):
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        col = tuple(int(c) for c in rng.integers(0, 255, 3))
        if rng.random() < 0.5:
            cv2.rectangle(out, (x, y), (x + int(rng.integers(5, 30)), y + int(rng.integers(5, 30))), col, -1)
        else:
            cv2.circle(out, (x, y), int(rng.integers(3, 15)), col, -1)
    return out


def view(y: float, size: tuple[int, int] = (320, 240), seed: int = 0) -> Any:
    """What the camera sees at sideways position ``y`` metres: a crop of the wall."""
    w, h = size
    x0 = int(round(y * PX_PER_M))
    return wall(seed, (1400, h))[:, x0:x0 + w].copy()


def paste(img: Any, box: tuple[int, int, int, int]) -> Any:
    """A foreign object: a checkerboard patch in ``box`` (x0, y0, x1, y1)."""
    import numpy as np

    x0, y0, x1, y1 = box
    out = img.copy()
    yy, xx = np.mgrid[y0:y1, x0:x1]
    out[y0:y1, x0:x1] = np.where(((xx // 8 + yy // 8) % 2)[..., None] == 0, 250, 10).astype(np.uint8)
    return out


def base_pose(y: float) -> Any:
    from fleet.geometry import Pose

    return Pose((0.0, float(y), 0.0), (0.0, 0.0, 0.0, 1.0))


class DiffPipeline:
    """Test double of ``detector.pipeline.Pipeline`` with the same interface: real ORB features, and a
    change detector that boxes where the two aligned images differ (the synthetic corridor needs no
    registration). ``delay_s`` makes it slow, to create overload."""

    def __init__(self, delay_s: float = 0.0) -> None:
        from detector.features import get_backend

        self.backend = get_backend("orb", {"max_keypoints": 300})
        self.delay_s = delay_s

    def extract(self, img: Any) -> Any:
        return self.backend.extract(img)

    def compare(self, ref_img: Any, query_img: Any, ref_feats: Any, query_feats: Any, delta: float,
                eps: float | None = None) -> Any:
        import cv2
        import numpy as np

        from fleet.report import Region, Report

        if self.delay_s:
            time.sleep(self.delay_s)
        d = cv2.absdiff(cv2.cvtColor(ref_img, cv2.COLOR_BGR2GRAY), cv2.cvtColor(query_img, cv2.COLOR_BGR2GRAY))
        mask = (cv2.GaussianBlur(d, (5, 5), 0) > 60).astype(np.uint8)
        n, _lab, st, _c = cv2.connectedComponentsWithStats(mask)
        regions = [Region(kind="added", source="change", bbox=(int(x), int(y), int(x + w), int(y + h)), score=0.9)
                   for x, y, w, h, a in st[1:] if a >= 150]
        return Report("ok", regions=regions, delta=delta, backend=self.backend.name,
                      image_size=(query_img.shape[1], query_img.shape[0]))

    def compare_traced(self, ref_img: Any, query_img: Any, ref_feats: Any, query_feats: Any, delta: float,
                       eps: float | None = None, regions_needed: Any = None) -> Any:
        return self.compare(ref_img, query_img, ref_feats, query_feats, delta, eps), None  # no keypoint trace


class MethodPipeline(DiffPipeline):
    """``DiffPipeline`` as a parallax-method pipeline, for the per-camera method check
    (``detector.calibrate.check_method``). ``clean_regions`` set: every ``method="homography"`` comparison
    reports that many (false) regions — the store's view of its clean pairs. Unset: it detects as
    ``DiffPipeline`` does and a region the homography method found scores 0.5 (0.9 otherwise), so a patrol
    report shows which method ran. ``methods`` records what each call asked for."""

    conf = {"method": "parallax", "min_pts": 5}

    def __init__(self, clean_regions: int | None = None) -> None:
        super().__init__()
        self.clean_regions = clean_regions
        self.methods: list[str | None] = []

    def compare(self, ref_img: Any, query_img: Any, ref_feats: Any, query_feats: Any, delta: float,
                eps: float | None = None, method: str | None = None) -> Any:
        import msgspec

        from fleet.report import Region

        self.methods.append(method)
        rep = super().compare(ref_img, query_img, ref_feats, query_feats, delta, eps)
        if method != "homography":
            return rep
        if self.clean_regions is not None:
            box = Region(kind="added", source="change", bbox=(0, 0, 20, 20), score=0.5)
            return msgspec.structs.replace(rep, regions=[box] * self.clean_regions)
        return msgspec.structs.replace(rep, regions=[msgspec.structs.replace(r, score=0.5) for r in rep.regions])

    def compare_traced(self, ref_img: Any, query_img: Any, ref_feats: Any, query_feats: Any, delta: float,
                       eps: float | None = None, method: str | None = None, regions_needed: Any = None) -> Any:
        return self.compare(ref_img, query_img, ref_feats, query_feats, delta, eps, method), None


def quiet_method_pipeline(backend: str | None = None) -> MethodPipeline:
    """A store's pipeline whose homography method is silent on the clean run (picklable factory)."""
    return MethodPipeline(clean_regions=0)


def method_pipeline(backend: str | None = None) -> MethodPipeline:
    """A detector's pipeline that marks the homography method's regions (picklable factory)."""
    return MethodPipeline()


def diff_pipeline(backend: str | None = None) -> DiffPipeline:
    """Picklable factory (spawn children import this module by name)."""
    return DiffPipeline()


def slow_pipeline(backend: str | None = None) -> DiffPipeline:
    return DiffPipeline(delay_s=0.2)


def write_clean_run(path: Path, robot_id: str, conf: Any, *, duration: float = 6.0,
                    size: tuple[int, int] = (320, 240), rate_hz: float = 5.0, speed: float = 0.5) -> Path:
    """A clean run of the corridor to MCAP (frames + poses + camera_info), as ``store record`` writes one."""
    import cv2

    from fleet.messages import Frame, PoseMsg
    from store.mcap_io import RunWriter

    cam = conf.robot(robot_id).cameras[0]
    with RunWriter(path) as w:
        w.write_camera_info(robot_id, cam.name, cam.intrinsics, cam.extrinsics)
        t_end = duration
        n_pose = int(t_end * 20) + 2
        for i in range(n_pose):
            t = i / 20.0
            w.write_pose(PoseMsg(robot_id, 100.0 + t, i, base_pose(speed * t)))
            if i % int(20 / rate_hz) == 0 and t <= t_end - 0.1:
                y = speed * t
                ok, buf = cv2.imencode(".jpg", view(y, size), [cv2.IMWRITE_JPEG_QUALITY, 95])
                k = i // int(20 / rate_hz)
                w.write_frame(Frame(robot_id, cam.name, 100.0 + t, k, "jpeg", size[0], size[1], buf.tobytes()))
    return path
