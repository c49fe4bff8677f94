"""``fleetwatch monitor``: subscribe to every robot's reports, poses, liveliness and stats; serve the page.

One process: Zenoh callbacks hand payloads to a bounded queue (callbacks stay fast; a flood drops and
counts instead of growing memory), one ingest thread turns reports into incidents in SQLite, a ticker
pushes batched pose updates, and a ``ThreadingHTTPServer`` serves the JSON API, the Server-Sent-Events
stream and the static page (``monitor/static``). The API is documented in ``docs/monitor-api.md``.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import io
import json
import logging
import math
import queue
import selectors
import socket
import threading
import time
from collections.abc import Sequence
from datetime import datetime
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlsplit

from fleet import images, origin
from fleet.conf import ConfigError, check_number, merge_conf
from monitor import incidents as inc_mod
from monitor.db import ACTIONS, KINDS, STATES, Conflict, Database, NotFound

if TYPE_CHECKING:
    import zenoh

    from fleet.config import FleetConfig

log = logging.getLogger(__name__)

STATIC = Path(__file__).parent / "static"

default_conf: dict[str, Any] = {
    "host": "127.0.0.1",  # [monitor] host: loopback unless you mean to expose the page
    "port": 8765,  # [monitor] port
    "database": "monitor.sqlite",  # [monitor] database (relative to fleet.toml)
    **inc_mod.default_conf,  # merge_radius_m ([monitor]), ranges, triangulation limits, thumbnails
    "ingest_queue": 512,  # reports waiting for the ingest thread; beyond this they are dropped and counted
    "trajectory_points": 600,  # per robot, in memory (the map's recent trajectory)
    "trajectory_step_m": 0.2,  # a trajectory point every this many metres (or every 5 s)
    "pose_push_hz": 4.0,  # batched pose updates on the event stream
    "sse_queue": 2000,  # events buffered per page; a page that falls further behind is disconnected
    "sse_heartbeat_s": 15.0,  # comment lines keep proxies from closing an idle stream
    "sse_max_clients": 64,
    "accounts": "",  # [monitor] accounts: operator accounts file (relative to fleet.toml); "" = token mode
    "allowed_hosts": [],  # [monitor] allowed_hosts: Host header names accepted besides loopback ones
    "http_workers": 16,  # threads serving requests (event streams get sse_max_clients more)
    "request_timeout_s": 10.0,  # a request must arrive (and a kept-alive connection be reused) within this
    "max_pending_connections": 512,  # connected but silent sockets waited on; beyond this the oldest is closed
    "session_ttl_s": 43200.0,  # operator sessions last this long (a restart ends them too)
    "cookie_secure": False,  # set with a TLS reverse proxy in front: the session cookie then needs HTTPS
}

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")

# key → (integer?, minimum, exclusive minimum?, maximum): every number checked at start (issue 11)
_NUMBERS: dict[str, tuple[bool, float, bool, float | None]] = {
    "port": (True, 0, False, 65535), "merge_radius_m": (False, 0, True, None), "max_range_m": (False, 0, True, None),
    "min_baseline_m": (False, 0, False, None), "min_angle_deg": (False, 0, False, 180),
    "max_rays": (True, 2, False, None), "unlocated_window_s": (False, 0, False, None),
    "unlocated_iou": (False, 0, False, 1), "keep_images": (True, 1, False, None),
    "keep_sightings": (True, 1, False, None), "crop_px": (True, 16, False, 4096),
    "crop_margin": (False, 0, False, 10), "jpeg_quality": (True, 1, False, 100),
    "ingest_queue": (True, 1, False, None), "trajectory_points": (True, 1, False, None),
    "trajectory_step_m": (False, 0, False, None), "pose_push_hz": (False, 0, True, 100),
    "sse_queue": (True, 1, False, None), "sse_heartbeat_s": (False, 0, True, None),
    "sse_max_clients": (True, 1, False, 10_000), "http_workers": (True, 1, False, 1024),
    "request_timeout_s": (False, 0, True, 3600), "max_pending_connections": (True, 1, False, 100_000),
    "session_ttl_s": (False, 0, True, None),
}


def check_settings(merged: dict[str, Any], where: str = "[monitor]") -> dict[str, Any]:
    """Range-check every monitor setting; a ``ConfigError`` names the key (``ingest_queue = "abc"``, ...)."""
    for key, (integer, lo, excl, hi) in _NUMBERS.items():
        check_number(f"{where} {key}", merged[key], integer=integer, minimum=lo, exclusive_min=excl, maximum=hi)
    for key in ("host", "database", "accounts"):
        if not isinstance(merged[key], str):
            raise ConfigError(f"{where} {key} = {merged[key]!r}; expected a string")
    if not isinstance(merged["cookie_secure"], bool):
        raise ConfigError(f"{where} cookie_secure = {merged['cookie_secure']!r}; expected true or false")
    hosts = merged["allowed_hosts"]
    if not isinstance(hosts, list) or not all(isinstance(h, str) and h and "/" not in h for h in hosts):
        raise ConfigError(f"{where} allowed_hosts = {hosts!r}; expected a list of host names like [\"hub.site\"]")
    return merged

_CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                  ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml", ".png": "image/png",
                  ".ico": "image/x-icon"}


class MonitorError(RuntimeError):
    """The monitor cannot start (bus unreachable, port taken); the message says what to do."""


# ------------------------------------------------------------------------------------------ live state
class Broker:
    """Fan-out of events to the pages connected to ``/api/events`` (bounded queue per page)."""

    def __init__(self, maxsize: int, max_clients: int):
        self._clients: list[queue.Queue] = []
        self._lock = threading.Lock()
        self.maxsize = maxsize
        self.max_clients = max_clients

    def subscribe(self) -> queue.Queue | None:
        with self._lock:
            if len(self._clients) >= self.max_clients:
                return None
            q: queue.Queue = queue.Queue(self.maxsize)
            self._clients.append(q)
            return q

    def unsubscribe(self, q: queue.Queue) -> None:
        with self._lock:
            if q in self._clients:
                self._clients.remove(q)

    def publish(self, event: str, data: Any) -> None:
        text = f"event: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode()
        with self._lock:
            clients = list(self._clients)
        for q in clients:
            try:
                q.put_nowait(text)
            except queue.Full:
                log.warning("an event-stream client fell %d events behind; disconnecting it", self.maxsize)
                self.unsubscribe(q)  # its handler sees this and closes the stream; the page reconnects

    @property
    def n_clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def is_subscribed(self, q: queue.Queue) -> bool:
        with self._lock:
            return q in self._clients


def _yaw(orientation: tuple[float, float, float, float]) -> float:
    """Heading of the base x axis in the map (radians), from a quaternion xyzw."""
    x, y, z, w = orientation
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class RobotState:
    """What the page shows about one robot; bounded (the trajectory is a fixed-length deque)."""

    def __init__(self, robot_id: str, cameras: list[str], traj_points: int):
        self.robot_id = robot_id
        self.configured = bool(cameras)
        self.cameras = list(cameras)
        self.status = "unknown"  # alive | lost | unknown (never seen a liveliness token)
        self.alive_since: float | None = None
        self.lost_at: float | None = None
        self.pose: dict[str, float] | None = None
        self.trajectory: collections.deque = collections.deque(maxlen=traj_points)
        self.last_traj_t = 0.0
        self.traj_total = 0  # points ever appended; the ticker sends the ones pages have not seen
        self.traj_sent = 0
        self.poses: collections.deque = collections.deque(maxlen=400)  # StampedPose, for locating reports
        self.stats: dict[str, Any] | None = None
        self.last_report_at: float | None = None
        self.counts = {"reports": 0, "cannot_compare": 0, "malformed": 0, "last_reason": "", "sightings": 0}

    def to_dict(self, trajectory: bool = False) -> dict[str, Any]:
        d = {"robot_id": self.robot_id, "configured": self.configured, "cameras": self.cameras,
             "status": self.status, "alive_since": self.alive_since, "lost_at": self.lost_at, "pose": self.pose,
             "stats": self.stats, "last_report_at": self.last_report_at, "counts": dict(self.counts)}
        if trajectory:
            d["trajectory"] = [list(p) for p in self.trajectory]
        return d


class Monitor:
    """The monitor's state and behaviour, independent of the bus and HTTP plumbing (testable alone)."""

    def __init__(self, db: Database, conf: dict[str, Any], robots: dict[str, list[str]] | None = None,
                 site: str = "", cameras: dict[tuple[str, str], tuple[Any, Any]] | None = None):
        self.db = db
        self.site = site
        # (robot, camera) -> (CameraModel, extrinsics base→camera) from fleet.toml: locates reports that
        # carry no camera pose, from the robot's own pose stream
        self.cameras = dict(cameras or {})
        self.conf = conf
        self.builder = inc_mod.IncidentBuilder(db, conf)
        self.broker = Broker(int(conf["sse_queue"]), int(conf["sse_max_clients"]))
        self.lock = threading.Lock()
        self.robots: dict[str, RobotState] = {}
        for rid, cams in (robots or {}).items():
            self.robots[rid] = RobotState(rid, cams, int(conf["trajectory_points"]))
        for rid, c in db.robot_counts().items():
            self._robot(rid).counts.update(c)
        self.counters = {"reports": 0, "sightings": 0, "cannot_compare": 0, "malformed": 0, "dropped": 0,
                         "errors": 0}
        self.store: dict[str, Any] | None = None  # the store's last StoreStats (recorder alarm)
        self.started_at = time.time()
        self._queue: queue.Queue = queue.Queue(int(conf["ingest_queue"]))
        self._stop = threading.Event()
        self._dirty_poses: set[str] = set()
        self._dirty_robots: set[str] = set()
        self._threads: list[threading.Thread] = []
        self._last_warn: dict[str, float] = {}
        # what ``fleetwatch up`` says the fleet is doing (``FleetStatus``): the page's "preparing" banner
        self.fleet: dict[str, Any] | None = None

    # -------------------------------------------------------------- lifecycle
    def start(self) -> None:
        for name, target in (("monitor-ingest", self._ingest_loop), ("monitor-ticker", self._ticker_loop)):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()
        try:
            self._queue.put_nowait(None)
        except queue.Full:
            pass
        for t in self._threads:
            t.join(timeout=5)

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def _robot(self, robot_id: str) -> RobotState:
        r = self.robots.get(robot_id)
        if r is None:
            r = self.robots[robot_id] = RobotState(robot_id, [], int(self.conf["trajectory_points"]))
        return r

    def _warn(self, what: str, msg: str, *args: Any) -> None:
        """Log a warning at most every 5 s per kind of problem (a bad publisher must not flood the log)."""
        now = time.monotonic()
        if now - self._last_warn.get(what, -1e9) >= 5.0:
            self._last_warn[what] = now
            log.warning(msg, *args)

    # -------------------------------------------------------------- bus callbacks (fast; never raise)
    def on_anomaly(self, key: str, payload: bytes) -> None:
        try:
            self._queue.put_nowait((key, payload, time.time()))
        except queue.Full:
            with self.lock:
                self.counters["dropped"] += 1
            self._warn("dropped", "ingest queue full (%d): dropping anomaly reports", self._queue.maxsize)

    def on_pose(self, key: str, payload: bytes) -> None:
        from fleet.geometry import StampedPose
        from fleet.messages import MessageError, PoseMsg, decode

        try:
            msg = origin.check(key, decode(payload, PoseMsg))  # a pose of r2 on r1's key is dropped
            p = msg.pose
            pose = {"x": float(p.position[0]), "y": float(p.position[1]), "z": float(p.position[2]),
                    "yaw": _yaw(p.orientation), "stamp": float(msg.stamp)}
            if not all(math.isfinite(v) for v in pose.values()):
                raise MessageError(f"pose with a non-finite value: {p}")
        except Exception as e:  # noqa: BLE001 — MessageError or worse: a bad message never kills a callback
            self._malformed(key, "pose", e)
            return
        with self.lock:
            r = self._robot(msg.robot_id)
            r.pose = pose
            if not r.poses or msg.stamp > r.poses[-1].stamp:
                r.poses.append(StampedPose(float(msg.stamp), p))
            last = r.trajectory[-1] if r.trajectory else None
            now = time.monotonic()
            if (last is None or math.hypot(pose["x"] - last[0], pose["y"] - last[1]) >= self.conf["trajectory_step_m"]
                    or now - r.last_traj_t >= 5.0):
                r.trajectory.append((round(pose["x"], 3), round(pose["y"], 3)))
                r.traj_total += 1
                r.last_traj_t = now
            self._dirty_poses.add(msg.robot_id)

    def on_stats(self, key: str, payload: bytes) -> None:
        from fleet.messages import Stats, decode

        try:
            msg = origin.check(key, decode(payload, Stats))
        except Exception as e:  # noqa: BLE001
            self._malformed(key, "stats", e)
            return
        with self.lock:
            r = self._robot(msg.robot_id)
            r.stats = {"detector_id": msg.detector_id, "stamp": msg.stamp, "fps": msg.fps,
                       "latency_ms_p50": msg.latency_ms_p50, "latency_ms_p95": msg.latency_ms_p95,
                       "frames": msg.frames, "reports": msg.reports, "drops": msg.drops, "errors": msg.errors,
                       "cannot_compare": msg.cannot_compare, "deltas": dict(msg.deltas),
                       "received_at": time.time()}
            for cam in msg.deltas:
                if cam not in r.cameras:
                    r.cameras.append(cam)
            self._dirty_robots.add(msg.robot_id)

    def on_store(self, key: str, payload: bytes) -> None:
        """The store's ``StoreStats``: a recorder alarm (full disk) goes to the pages at once."""
        import msgspec

        from fleet.messages import StoreStats, decode

        try:
            msg = decode(payload, StoreStats)
        except Exception as e:  # noqa: BLE001 — counted, not attributed to a robot (the key names none)
            self._warn("malformed-store", "malformed store status on %s: %s", key, e)
            with self.lock:
                self.counters["malformed"] += 1
            return
        d = {**msgspec.structs.asdict(msg), "received_at": time.time()}
        d.pop("schema", None)
        with self.lock:
            changed = (self.store or {}).get("alarm") != d["alarm"]
            self.store = d
        if changed:
            (log.warning if d["alarm"] else log.info)("store recorder: %s", d["alarm"] or "writing again")
            self.broker.publish("status", self.status())

    def on_fleet_status(self, key: str, payload: bytes) -> None:
        """``FleetStatus`` from ``fleetwatch up``: "preparing" (step, progress) until the fleet runs."""
        from fleet.messages import FleetStatus, MessageError, decode

        try:
            msg = decode(payload, FleetStatus)
        except MessageError as e:
            self._malformed(key, "fleet status", e)
            return
        with self.lock:
            self.fleet = {"state": msg.state, "step": msg.step, "done": msg.done, "total": msg.total,
                          "stamp": msg.stamp}
        self.broker.publish("status", self.status())

    def on_alive(self, key: str, alive: bool) -> None:
        from fleet import keys

        try:
            rid = keys.parse(key).robot_id
        except ValueError as e:
            self._warn("alive-key", "ignoring liveliness token on an unexpected key: %s", e)
            return
        now = time.time()
        with self.lock:
            r = self._robot(rid)
            if alive:
                r.status, r.alive_since, r.lost_at = "alive", now, None
            else:
                r.status, r.lost_at = "lost", now
            d = r.to_dict()
        log.info("robot %s is %s", rid, d["status"])
        self.broker.publish("robot", d)

    def _malformed(self, key: str, what: str, err: Exception) -> None:
        from fleet import keys

        try:
            rid = keys.parse(key).robot_id
        except ValueError:
            rid = "?"
        self._warn(f"malformed-{what}", "malformed %s message on %s: %s", what, key, err)
        with self.lock:
            self.counters["malformed"] += 1
            self._robot(rid).counts["malformed"] += 1
            self._dirty_robots.add(rid)
        try:
            self.db.bump_counts(rid, malformed=1)
        except Exception:  # noqa: BLE001 — counting must not raise into a callback
            log.exception("cannot count a malformed message")

    # -------------------------------------------------------------- ingest thread
    def _ingest_loop(self) -> None:
        while not self._stop.is_set():
            item = self._queue.get()
            if item is None:
                break
            key, payload, received = item
            try:
                self.ingest(key, payload, received)
            except Exception:  # noqa: BLE001 — one bad report never stops the monitor
                with self.lock:
                    self.counters["errors"] += 1
                log.exception("failed to ingest a report from %s", key)

    def ingest(self, key: str, payload: bytes, received_at: float | None = None) -> list[dict[str, Any]]:
        """Decode one ``AnomalyReport`` payload and merge its regions; returns the incident events sent."""
        from fleet.messages import AnomalyReport, MessageError, decode

        try:
            msg = origin.check(key, decode(payload, AnomalyReport))
        except MessageError as e:
            self._malformed(key, "anomalies", e)
            return []
        rid = msg.robot_id
        rep = msg.report
        cannot = rep.status == "cannot_compare"
        if not cannot and rep.regions and (msg.camera_pose is None or msg.intrinsics is None):
            msg = self._locate(msg)
        try:
            events = [] if cannot or not rep.regions else self.builder.add_report(msg, received_at)
        except inc_mod.ReportError as e:
            self._malformed(key, "anomalies", e)
            return []
        self.db.bump_counts(rid, reports=1, cannot_compare=int(cannot), reason=rep.reason if cannot else None)
        with self.lock:
            r = self._robot(rid)
            if msg.camera not in r.cameras:
                r.cameras.append(msg.camera)
            r.counts["reports"] += 1
            r.counts["sightings"] += len(events)
            r.last_report_at = time.time()
            if cannot:
                r.counts["cannot_compare"] += 1
                r.counts["last_reason"] = rep.reason
            self.counters["reports"] += 1
            self.counters["cannot_compare"] += int(cannot)
            self.counters["sightings"] += len(events)
            self._dirty_robots.add(rid)
        for e in events:
            self.broker.publish("incident", {**e["incident"], "sighting": e["sighting"]})
        return events

    def _locate(self, msg):
        """Fill a report's missing camera pose / intrinsics from fleet.toml and the robot's pose stream."""
        import msgspec

        from fleet.geometry import interpolate

        cam = self.cameras.get((msg.robot_id, msg.camera))
        if cam is None:
            return msg
        model, extrinsics = cam
        changes: dict[str, Any] = {}
        if msg.intrinsics is None:
            changes["intrinsics"] = model
        if msg.camera_pose is None:
            with self.lock:
                r = self.robots.get(msg.robot_id)
                buf = list(r.poses) if r else []
            base = interpolate(buf, msg.stamp, max_gap=1.0)
            if base is None:
                return msg  # no pose around the frame's stamp: the report stays unlocated
            changes["camera_pose"] = base.compose(extrinsics)
        return msgspec.structs.replace(msg, **changes)

    # -------------------------------------------------------------- ticker
    def _ticker_loop(self) -> None:
        period = 1.0 / max(0.1, float(self.conf["pose_push_hz"]))
        last_beat = time.monotonic()
        while not self._stop.wait(period):
            with self.lock:
                poses = {}
                for rid in self._dirty_poses:
                    r = self.robots[rid]
                    new = min(r.traj_total - r.traj_sent, len(r.trajectory))
                    poses[rid] = {**r.pose, "trail": [list(p) for p in list(r.trajectory)[len(r.trajectory) - new:]]}
                    r.traj_sent = r.traj_total
                robots = [self.robots[rid].to_dict() for rid in self._dirty_robots]
                self._dirty_poses.clear()
                self._dirty_robots.clear()
            if poses:
                self.broker.publish("poses", poses)
            for d in robots:
                self.broker.publish("robot", d)
            if time.monotonic() - last_beat >= 5.0:
                last_beat = time.monotonic()
                self.broker.publish("status", self.status())

    # -------------------------------------------------------------- reads for the API
    def robots_list(self) -> list[dict[str, Any]]:
        with self.lock:
            return [self.robots[k].to_dict(trajectory=True) for k in sorted(self.robots)]

    def status(self) -> dict[str, Any]:
        with self.lock:
            counters = dict(self.counters)
        counters["rejected_images"] = self.builder.rejected_images
        with self.lock:
            store = dict(self.store) if self.store else None
            fleet = None if self.fleet is None else dict(self.fleet)
        return {"site": self.site, "fleet": fleet, "counters": counters, "store": store,
                "incidents": self.db.count_incidents(),
                "database": self.db.path,
                "started_at": self.started_at, "now": time.time(), "queue": self._queue.qsize(),
                "clients": self.broker.n_clients}


# ------------------------------------------------------------------------------------------ HTTP
class ApiError(Exception):
    def __init__(self, status: HTTPStatus, message: str):
        super().__init__(message)
        self.status = status


def _parse_time(name: str, value: str) -> float:
    try:
        return float(value)
    except ValueError:
        pass
    try:
        dt = datetime.fromisoformat(value.replace("Z", "+00:00"))
    except ValueError:
        raise ApiError(HTTPStatus.BAD_REQUEST,
                       f"{name}={value!r} is neither seconds since the epoch nor an ISO 8601 time") from None
    if dt.tzinfo is None:
        dt = dt.astimezone()
    return dt.timestamp()


class _DeadlineReader(io.RawIOBase):
    """A socket reader that gives up once ``deadline`` passes, however the bytes trickle in."""

    def __init__(self, raw: Any, sock: socket.socket, deadline: float) -> None:
        super().__init__()
        self._raw, self._sock, self._deadline = raw, sock, deadline

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        left = self._deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("the request did not arrive within request_timeout_s")
        self._sock.settimeout(left)
        return self._raw.readinto(b)

    def close(self) -> None:
        self._raw.close()
        super().close()


MAX_ID = 2 ** 63 - 1  # SQLite's INTEGER: a larger id cannot exist (and would overflow the driver)
COOKIE = "fw_session"


def host_name(host: str) -> str:
    """The name part of a ``Host`` header (``[::1]:8765`` → ``::1``, ``Hub.Site:80`` → ``hub.site``)."""
    h = host.strip().lower()
    if h.startswith("["):
        return h[1:h.find("]")] if "]" in h else h
    return h.rsplit(":", 1)[0] if h.count(":") == 1 else h


def allowed_hosts(conf: dict[str, Any]) -> set[str]:
    """Host names the page answers to: the loopback names, the address it serves on, ``allowed_hosts``."""
    out = {*LOOPBACK_HOSTS, *(h.lower() for h in conf["allowed_hosts"])}
    if conf["host"] not in ("0.0.0.0", "::", ""):
        out.add(host_name(conf["host"]))
    return out


def make_handler(mon: Monitor, auth: Any = None) -> type[BaseHTTPRequestHandler]:
    """The request handler class bound to one ``Monitor`` and its ``monitor.auth.Auth``.

    Every request: the ``Host`` header must be an allowed name (DNS rebinding). Every POST: same origin
    (``Origin`` equal to ``Host``, no ``Sec-Fetch-Site: cross-site``) and ``Content-Type: application/json``
    (a cross-site form cannot send it without a preflight, which is never granted). A state change also
    needs a session cookie and its CSRF token in ``X-CSRF-Token``; the operator recorded is the session's.
    """
    from monitor.auth import Auth

    auth = auth if auth is not None else Auth(None)
    hosts = allowed_hosts(mon.conf)
    secure = "; Secure" if mon.conf["cookie_secure"] else ""

    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"
        server_version = "fleetwatch-monitor"
        timeout = float(mon.conf["request_timeout_s"])  # a silent or slow client frees its thread after this
        rbufsize = 0  # unbuffered: a kept-alive connection can go back to the server's waiting set between requests

        def log_message(self, fmt: str, *args: Any) -> None:  # route http.server's chatter to logging
            log.debug("%s %s", self.address_string(), fmt % args)

        def handle(self) -> None:
            """One request per turn: a kept-alive connection then waits in the server's selector, not in a thread.

            The whole request (line, headers, body) must arrive within ``request_timeout_s``, so a client that
            trickles a byte at a time (slowloris) holds a worker no longer than a silent one.
            """
            self.close_connection = True
            self.rfile = _DeadlineReader(self.rfile, self.connection, time.monotonic() + self.timeout)
            self.handle_one_request()

        # ---------------------------------------------------------- responses
        def _send(self, status: int, body: bytes, ctype: str, cache: str = "no-cache",
                  headers: dict[str, str] | None = None) -> None:
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", cache)
            self.send_header("X-Content-Type-Options", "nosniff")  # a body is only ever its stated type
            self.send_header("X-Frame-Options", "DENY")  # no clickjacking of the action buttons
            self.send_header("Referrer-Policy", "no-referrer")
            for k, v in (headers or {}).items():
                self.send_header(k, v)
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(body)

        def _json(self, obj: Any, status: int = 200, headers: dict[str, str] | None = None) -> None:
            self._send(status, json.dumps(obj, separators=(",", ":")).encode(), "application/json", headers=headers)

        # ---------------------------------------------------------- checks
        def _check_host(self) -> None:
            host = self.headers.get("Host")
            if not host:
                raise ApiError(HTTPStatus.BAD_REQUEST, "missing Host header")
            if host_name(host) not in hosts:
                raise ApiError(HTTPStatus.MISDIRECTED_REQUEST,
                               f"Host {host[:100]!r} is not a name this monitor answers to; add it to "
                               "[monitor] allowed_hosts if it is yours")

        def _check_same_origin(self) -> None:
            if (self.headers.get("Sec-Fetch-Site") or "").lower() == "cross-site":
                raise ApiError(HTTPStatus.FORBIDDEN, "cross-site request refused")
            origin = self.headers.get("Origin")
            if origin is not None and (origin == "null" or
                                       urlsplit(origin).netloc.lower() != (self.headers.get("Host") or "").lower()):
                raise ApiError(HTTPStatus.FORBIDDEN, f"cross-origin request refused (Origin {origin[:100]!r})")
            ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
            if ctype != "application/json":
                raise ApiError(HTTPStatus.UNSUPPORTED_MEDIA_TYPE,
                               f"POST needs Content-Type: application/json, not {ctype or 'none'!r}")

        def _sid(self) -> str | None:
            from http.cookies import CookieError, SimpleCookie

            try:
                c = SimpleCookie(self.headers.get("Cookie") or "")
            except CookieError:
                return None
            m = c.get(COOKIE)
            return m.value if m else None

        def _operator_session(self) -> Any:
            s = auth.session(self._sid())
            if s is None:
                raise ApiError(HTTPStatus.UNAUTHORIZED, "log in as an operator first (POST /api/login)")
            import hmac

            if not hmac.compare_digest((self.headers.get("X-CSRF-Token") or "").encode(), s.csrf.encode()):
                raise ApiError(HTTPStatus.FORBIDDEN, "missing or wrong X-CSRF-Token (GET /api/session gives it)")
            return s

        def _error(self, status: HTTPStatus, message: str) -> None:
            self._json({"error": message, "status": int(status)}, int(status))

        def _dispatch(self, method: str) -> None:
            try:
                url = urlsplit(self.path)
                parts = [p for p in url.path.split("/") if p]
                q = {k: v[-1] for k, v in parse_qs(url.query, keep_blank_values=True).items()}
                self._check_host()
                if method == "GET":
                    self._get(parts, q)
                else:
                    self._post(parts)
            except ApiError as e:
                self._error(e.status, str(e))
            except NotFound as e:
                self._error(HTTPStatus.NOT_FOUND, str(e))
            except Conflict as e:
                self._error(HTTPStatus.CONFLICT, str(e))
            except (BrokenPipeError, ConnectionResetError):
                pass
            except Exception as e:  # noqa: BLE001 — a request never takes the server down
                log.exception("error serving %s %s", method, self.path)
                try:
                    self._error(HTTPStatus.INTERNAL_SERVER_ERROR, f"internal error: {e}")
                except OSError:
                    pass

        def do_GET(self) -> None:  # noqa: N802 — http.server's naming
            self._dispatch("GET")

        def do_HEAD(self) -> None:  # noqa: N802
            self._dispatch("GET")

        def do_POST(self) -> None:  # noqa: N802
            self._dispatch("POST")

        # ---------------------------------------------------------- routes
        def _get(self, parts: list[str], q: dict[str, str]) -> None:
            if not parts:
                return self._static("index.html")
            if parts[0] == "static" and len(parts) == 2:
                return self._static(parts[1])
            if parts[0] != "api":
                raise ApiError(HTTPStatus.NOT_FOUND, f"no page {self.path!r}")
            rest = parts[1:]
            if rest == ["incidents"]:
                return self._json({"incidents": mon.db.incidents(**self._filters(q))})
            if len(rest) == 2 and rest[0] == "incidents":
                iid = self._id(rest[1], "incident")
                d = mon.db.incident(iid)
                d["sightings"] = mon.db.sightings(iid)
                d["actions"] = mon.db.actions(iid)
                return self._json(d)
            if rest == ["robots"]:
                return self._json({"robots": mon.robots_list()})
            if rest == ["status"]:
                return self._json(mon.status())
            if rest == ["session"]:
                s = auth.session(self._sid())
                return self._json({"mode": auth.mode, "operator": s.operator if s else None,
                                   "csrf": s.csrf if s else None})
            if rest == ["events"]:
                if self.command == "HEAD":
                    raise ApiError(HTTPStatus.METHOD_NOT_ALLOWED, "the event stream needs GET")
                return self._events()
            if len(rest) == 3 and rest[0] == "sightings" and rest[2].endswith(".jpg"):
                sid = self._id(rest[1], "sighting")
                body = mon.db.image(sid, rest[2][:-4])
                if not images.is_jpeg(body):  # never serve anything as a type it is not (older databases)
                    raise ApiError(HTTPStatus.NOT_FOUND, f"sighting {sid}'s {rest[2][:-4]} image is not a JPEG")
                return self._send(200, body, "image/jpeg", cache="max-age=86400, immutable")
            if len(rest) == 3 and rest[0] == "incidents":
                raise ApiError(HTTPStatus.METHOD_NOT_ALLOWED, f"use POST for /api/incidents/{rest[1]}/{rest[2]}")
            raise ApiError(HTTPStatus.NOT_FOUND, f"no API endpoint {self.path!r}")

        def _post(self, parts: list[str]) -> None:
            try:
                length = int(self.headers.get("Content-Length") or 0)
            except ValueError:
                raise ApiError(HTTPStatus.BAD_REQUEST, "Content-Length is not a number") from None
            if length < 0:
                raise ApiError(HTTPStatus.BAD_REQUEST, f"Content-Length {length} is negative")
            if length > 65536:
                raise ApiError(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, "request body over 64 KiB")
            raw = self.rfile.read(length) if length else b""
            self._check_same_origin()
            body: dict[str, Any] = {}
            if raw.strip():
                try:
                    body = json.loads(raw)
                except ValueError as e:
                    raise ApiError(HTTPStatus.BAD_REQUEST, f"request body is not JSON: {e}") from None
                if not isinstance(body, dict):
                    raise ApiError(HTTPStatus.BAD_REQUEST, "request body must be a JSON object")
            if parts == ["api", "login"]:
                return self._login(body)
            if parts == ["api", "logout"]:
                self._operator_session()
                auth.logout(self._sid())
                return self._json({"operator": None}, headers={
                    "Set-Cookie": f"{COOKIE}=; Path=/; Max-Age=0; HttpOnly; SameSite=Strict{secure}"})
            if len(parts) == 4 and parts[:2] == ["api", "incidents"]:
                iid = self._id(parts[2], "incident")
                action = parts[3]
                if action not in ACTIONS:
                    raise ApiError(HTTPStatus.BAD_REQUEST,
                                   f"unknown action {action!r} (valid: {', '.join(ACTIONS)})")
                session = self._operator_session()  # 401 / 403 before anything is looked up or changed
                note = body.get("note", "")
                if not isinstance(note, str):
                    raise ApiError(HTTPStatus.BAD_REQUEST, "note must be a string")
                # the operator is the session's: a body's "operator" field is ignored
                d = mon.db.apply_action(iid, action, session.operator, note[:2000])
                log.info("incident %d: %s by %s", iid, action, session.operator)
                mon.broker.publish("incident", d)
                return self._json(d)
            raise ApiError(HTTPStatus.NOT_FOUND, f"no API endpoint {self.path!r} for POST")

        def _login(self, body: dict[str, Any]) -> None:
            client = self.client_address[0] if self.client_address else ""
            if auth.throttled(client):
                raise ApiError(HTTPStatus.TOO_MANY_REQUESTS, "too many failed logins; wait a minute")
            operator = body.get("operator") or ("local" if auth.mode == "token" else "")
            secret = body.get("password", body.get("token", ""))
            got = auth.login(operator, secret, client)
            if got is None:
                what = "token" if auth.mode == "token" else "operator name or password"
                raise ApiError(HTTPStatus.UNAUTHORIZED, f"wrong {what}")
            sid, s = got
            cookie = f"{COOKIE}={sid}; Path=/; Max-Age={int(auth.ttl_s)}; HttpOnly; SameSite=Strict{secure}"
            self._json({"mode": auth.mode, "operator": s.operator, "csrf": s.csrf}, headers={"Set-Cookie": cookie})

        @staticmethod
        def _id(text: str, what: str) -> int:
            if not (text.isascii() and text.isdigit()) or int(text) > MAX_ID:
                raise ApiError(HTTPStatus.NOT_FOUND, f"no {what} {text[:40]!r} (ids are integers from 1 to 2^63-1)")
            return int(text)

        @staticmethod
        def _filters(q: dict[str, str]) -> dict[str, Any]:
            known = {"state", "robot", "kind", "camera", "since", "until", "limit"}
            unknown = set(q) - known
            if unknown:
                raise ApiError(HTTPStatus.BAD_REQUEST,
                               f"unknown filter(s) {sorted(unknown)} (valid: {', '.join(sorted(known))})")
            f: dict[str, Any] = {k: q.get(k) or None for k in ("state", "robot", "kind", "camera")}
            if f["state"] and f["state"] not in STATES:
                raise ApiError(HTTPStatus.BAD_REQUEST, f"state={f['state']!r} (valid: {', '.join(STATES)})")
            if f["kind"] and f["kind"] not in KINDS:
                raise ApiError(HTTPStatus.BAD_REQUEST, f"kind={f['kind']!r} (valid: {', '.join(KINDS)})")
            cam = f.pop("camera")
            f["camera"] = cam.split("/", 1)[1] if cam and "/" in cam else cam
            if cam and "/" in cam and not f["robot"]:
                f["robot"] = cam.split("/", 1)[0]
            for k in ("since", "until"):
                f[k] = _parse_time(k, q[k]) if q.get(k) else None
            if q.get("limit"):
                if not q["limit"].isdigit() or not 1 <= int(q["limit"]) <= 1000:
                    raise ApiError(HTTPStatus.BAD_REQUEST, f"limit={q['limit']!r}; expected 1..1000")
                f["limit"] = int(q["limit"])
            return f

        def _static(self, name: str) -> None:
            path = STATIC / name
            if "/" in name or name.startswith(".") or not path.is_file():
                raise ApiError(HTTPStatus.NOT_FOUND, f"no file {name!r}")
            self._send(200, path.read_bytes(), _CONTENT_TYPES.get(path.suffix, "application/octet-stream"))

        def _events(self) -> None:
            qu = mon.broker.subscribe()
            if qu is None:
                raise ApiError(HTTPStatus.SERVICE_UNAVAILABLE, "too many event-stream clients")
            try:
                self.send_response(200)
                self.send_header("Content-Type", "text/event-stream")
                self.send_header("Cache-Control", "no-cache")
                self.send_header("Connection", "close")
                self.send_header("X-Accel-Buffering", "no")
                self.end_headers()
                self.close_connection = True
                self.wfile.write(b"retry: 2000\n\n")
                self.wfile.write(f"event: hello\ndata: {json.dumps(mon.status())}\n\n".encode())
                self.wfile.flush()
                beat = float(mon.conf["sse_heartbeat_s"])
                last = time.monotonic()
                while not mon.stopping and mon.broker.is_subscribed(qu):
                    try:
                        item = qu.get(timeout=0.5)
                    except queue.Empty:
                        if time.monotonic() - last >= beat:
                            self.wfile.write(b": keep-alive\n\n")
                            self.wfile.flush()
                            last = time.monotonic()
                        continue
                    chunks = [item]
                    while len(chunks) < 64:  # write what is queued in one go
                        try:
                            chunks.append(qu.get_nowait())
                        except queue.Empty:
                            break
                    self.wfile.write(b"".join(chunks))
                    self.wfile.flush()
                    last = time.monotonic()
            except (BrokenPipeError, ConnectionResetError, OSError):
                pass
            finally:
                mon.broker.unsubscribe(qu)

    return Handler


class _Server(HTTPServer):
    """An HTTP server with a bounded worker pool, where silent connections cost no thread.

    ``ThreadingHTTPServer`` gave every connection a thread that blocked, without a timeout, until the
    client spoke: 300 half-open connections made the page 503 (issue 11). Here an accepted connection
    waits in a selector until it has bytes to read (at most ``max_pending`` wait, each at most
    ``timeout`` seconds); only then does one of ``workers`` threads serve one request, and a kept-alive
    connection goes back to the selector between requests. When every worker is busy and the backlog
    is full, a request gets a quick 503 instead of waiting without bound.
    """

    allow_reuse_address = True
    request_queue_size = 128

    def __init__(self, addr: tuple[str, int], handler: type, *, workers: int, timeout: float, max_pending: int):
        super().__init__(addr, handler)
        import concurrent.futures

        self.workers, self.timeout_s, self.max_pending = workers, timeout, max_pending
        self.pool = concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="monitor-http")
        self._busy = 0
        self._busy_lock = threading.Lock()
        self._new: queue.SimpleQueue = queue.SimpleQueue()
        self._parked: collections.OrderedDict[Any, tuple[Any, float]] = collections.OrderedDict()
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ)
        self._closed = threading.Event()
        self._parker = threading.Thread(target=self._park_loop, name="monitor-conns", daemon=True)
        self._parker.start()

    # serve_forever's thread accepts; a connection is then parked until it has something to say
    def process_request(self, request: Any, client_address: Any) -> None:
        self._park(request, client_address)

    def _park(self, sock: Any, addr: Any) -> None:
        self._new.put((sock, addr))
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")

    def _park_loop(self) -> None:
        while not self._closed.is_set():
            for key, _ in self._sel.select(0.25):
                if key.fileobj is self._wake_r:
                    with contextlib.suppress(OSError):
                        self._wake_r.recv(4096)
                    continue
                sock = key.fileobj
                self._sel.unregister(sock)
                addr, _ = self._parked.pop(sock, (None, 0.0))
                self._dispatch(sock, addr)
            while True:
                try:
                    sock, addr = self._new.get_nowait()
                except queue.Empty:
                    break
                try:
                    self._sel.register(sock, selectors.EVENT_READ)
                except (ValueError, OSError):  # closed meanwhile
                    continue
                self._parked[sock] = (addr, time.monotonic() + self.timeout_s)
                while len(self._parked) > self.max_pending:  # the oldest silent connection gives way
                    self._drop(next(iter(self._parked)))
            now = time.monotonic()
            for sock, (_, deadline) in list(self._parked.items()):
                if deadline > now:
                    break  # ordered by arrival, so by deadline
                self._drop(sock)

    def _drop(self, sock: Any) -> None:
        self._parked.pop(sock, None)
        with contextlib.suppress(KeyError, ValueError, OSError):
            self._sel.unregister(sock)
        self.shutdown_request(sock)

    def _dispatch(self, sock: Any, addr: Any) -> None:
        with self._busy_lock:
            full = self._busy >= self.workers * 4  # workers busy and a backlog of 3x as many queued
            if not full:
                self._busy += 1
        if full:
            with contextlib.suppress(OSError):
                sock.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                             b"Content-Length: 45\r\nConnection: close\r\n\r\n"
                             b'{"error":"monitor is busy","status":503}     ')
            self.shutdown_request(sock)
            return
        try:
            self.pool.submit(self._work, sock, addr)
        except RuntimeError:  # pool shut down
            with self._busy_lock:
                self._busy -= 1
            self.shutdown_request(sock)

    def _work(self, sock: Any, addr: Any) -> None:
        keep = False
        try:
            handler = self.RequestHandlerClass(sock, addr, self)
            keep = not handler.close_connection and not self._closed.is_set()
        except Exception:  # noqa: BLE001 — one connection never takes the server down
            log.debug("error on a connection from %s", addr, exc_info=True)
        finally:
            with self._busy_lock:
                self._busy -= 1
        if keep:
            self._park(sock, addr)
        else:
            self.shutdown_request(sock)

    def server_close(self) -> None:
        self._closed.set()
        super().server_close()
        self._parker.join(2)
        self.pool.shutdown(wait=False, cancel_futures=True)
        for sock in list(self._parked):
            self._drop(sock)
        with contextlib.suppress(OSError):
            self._wake_r.close()
            self._wake_w.close()
        self._sel.close()


# ------------------------------------------------------------------------------------------ main
def monitor_conf(conf, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The merged settings: ``default_conf`` ← ``[monitor]`` of ``fleet.toml`` ← ``overrides``."""
    m = conf.monitor
    section = {"host": m.host, "port": m.port, "database": str(conf.path(m.database)),
               "merge_radius_m": m.merge_radius_m, "accounts": str(conf.path(m.accounts)) if m.accounts else "",
               "allowed_hosts": list(m.allowed_hosts)}
    merged = merge_conf(default_conf, section, "[monitor]")
    # the free-form ``[monitor.settings]`` table tunes the rest of default_conf
    merged = merge_conf(merged, m.settings, "[monitor.settings]")
    merged = merge_conf(merged, overrides, "[monitor]")
    check_settings(merged)
    if not merged["accounts"] and not is_loopback(merged["host"]):
        raise ConfigError(f"[monitor] host = {merged['host']!r} serves beyond this machine, so operators need "
                          "accounts: set [monitor] accounts = \"operators.txt\" and add one with "
                          "`fleetwatch monitor --add-operator NAME` (see README, Monitor accounts)")
    return merged


def is_loopback(host: str) -> bool:
    """``127.0.0.0/8``, ``::1`` or ``localhost``: the page is reachable from this machine only."""
    import ipaddress

    if host in ("localhost",):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def main(conf: FleetConfig, stop_event: Any = None, ready_event: Any = None,
         overrides: dict[str, Any] | None = None, *, session: zenoh.Session | None = None,
         connect: Sequence[str] | None = None, listen: Sequence[str] | None = None, url_out: Any = None) -> None:
    """Run the monitor until ``stop_event`` is set.

    ``ready_event`` (anything with ``.set()``) is set once the page is served and the subscribers are
    declared; before that, ``url_out`` (anything with ``.put()``, e.g. a queue) gets the page's URL — the
    real port when ``[monitor] port`` is 0 (the system picks a free one). A given ``session`` is used as is
    (not closed); otherwise the bus is joined (``bus.join`` with ``connect`` / ``listen``) once the
    database and the port are open, and left at the end. Raises ``DatabaseError`` / ``MonitorError`` when
    it cannot start. Signals are the caller's (``fleetwatch monitor`` turns SIGINT/SIGTERM into the stop event).
    """
    import zenoh

    from fleet import bus, keys

    mconf = monitor_conf(conf, overrides)
    log.info("monitor settings: %s", json.dumps(mconf, sort_keys=True))
    stop = stop_event if stop_event is not None else threading.Event()

    from monitor.auth import Auth, read_accounts

    auth = Auth(read_accounts(mconf["accounts"]) if mconf["accounts"] else None, ttl_s=float(mconf["session_ttl_s"]))
    db = Database.open(mconf["database"])
    try:
        robots = {r.robot_id: [c.name for c in r.cameras] for r in conf.robots}
        cameras = {(r.robot_id, c.name): (c.intrinsics, c.extrinsics) for r in conf.robots for c in r.cameras}
        mon = Monitor(db, mconf, robots, conf.site, cameras)
        try:
            httpd = _Server((mconf["host"], int(mconf["port"])), make_handler(mon, auth),
                            workers=int(mconf["http_workers"]) + int(mconf["sse_max_clients"]),
                            timeout=float(mconf["request_timeout_s"]),
                            max_pending=int(mconf["max_pending_connections"]))
        except OSError as e:
            from fleet import ports

            why = ports.busy_message(int(mconf["port"]), "monitor.port") if e.errno == errno.EADDRINUSE else \
                "is another monitor running? choose another --port"
            raise MonitorError(f"cannot serve on {mconf['host']}:{mconf['port']} ({e.strerror}): {why}") from e
        port = httpd.server_address[1]
        host = mconf["host"]
        url = f"http://{'[' + host + ']' if ':' in host else host}:{port}/"
        login_url = url if auth.token is None else f"{url}#token={auth.token}"
        try:
            with contextlib.ExitStack() as stack:
                try:
                    session = stack.enter_context(bus.joined(conf.bus, session, connect=connect, listen=listen))
                except bus.BusError as e:
                    raise MonitorError(str(e)) from e
                mon.start()
                site = conf.site

                def cb(fn):
                    def inner(sample):
                        try:
                            fn(str(sample.key_expr), sample.payload.to_bytes())
                        except Exception:  # noqa: BLE001
                            log.exception("callback error on %s", sample.key_expr)
                    return inner

                def alive_cb(sample):
                    try:
                        mon.on_alive(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
                    except Exception:  # noqa: BLE001
                        log.exception("liveliness callback error on %s", sample.key_expr)

                subs = [
                    session.declare_subscriber(keys.all_anomalies(site), cb(mon.on_anomaly)),
                    session.declare_subscriber(keys.all_poses(site), cb(mon.on_pose)),
                    session.declare_subscriber(keys.all_stats(site), cb(mon.on_stats)),
                    session.declare_subscriber(keys.store_status(site), cb(mon.on_store)),
                    session.declare_subscriber(keys.fleet_status(site), cb(mon.on_fleet_status)),
                    session.liveliness().declare_subscriber(keys.all_robots_alive(site), alive_cb, history=True),
                ]
                http_thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                               name="monitor-http", daemon=True)
                http_thread.start()
                log.info("monitor at %s (database %s, site %s)", url, mconf["database"], site)
                if auth.token is not None:
                    # no accounts file (loopback only): this link logs an operator in; anyone else may only read
                    (log.info if url_out is not None else log.warning)(
                        "no [monitor] accounts: operators log in with the one-time link %s", login_url)
                if url_out is not None:
                    url_out.put(login_url)
                if ready_event is not None:
                    ready_event.set()
                try:
                    while not stop.wait(0.5):
                        pass
                finally:
                    for s in subs:
                        try:
                            s.undeclare()
                        except Exception:  # noqa: BLE001
                            pass
                    mon.stop()
                    httpd.shutdown()
                    http_thread.join(timeout=5)
        finally:
            httpd.server_close()
    finally:
        db.close()
    log.info("monitor stopped")
