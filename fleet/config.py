"""``fleet.toml``: decoded and validated with msgspec into typed structs.

An error names the key, the value and what was expected (msgspec's path, e.g. ``$.robots[0].cameras``).
Component settings that are free-form dicts (``detector.backend_conf``, ``detector.pipeline``) are
checked by the component's own ``default_conf`` merge, which lists the valid keys.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal

import msgspec
import tomllib
from msgspec import field

from fleet import keys
from fleet.conf import ConfigError
from fleet.geometry import CameraModel, Pose


class CameraConf(msgspec.Struct, forbid_unknown_fields=True):
    name: str
    intrinsics: CameraModel
    extrinsics: Pose = Pose()  # base → camera: the camera's pose in the robot base frame
    calibration: str | None = None  # a calibration file (Δ*) for this camera; else the store calibrates
    rate_hz: float = 5.0


class RobotConf(msgspec.Struct, forbid_unknown_fields=True):
    robot_id: str
    cameras: list[CameraConf]
    pose_rate_hz: float = 20.0


class TlsConf(msgspec.Struct, forbid_unknown_fields=True):
    root_ca_certificate: str | None = None
    listen_certificate: str | None = None
    listen_private_key: str | None = None
    connect_certificate: str | None = None
    connect_private_key: str | None = None
    enable_mtls: bool = False


class BusConf(msgspec.Struct, forbid_unknown_fields=True):
    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = []
    connect: list[str] = []
    multicast_scouting: bool = False
    tls: TlsConf | None = None
    user: str | None = None  # usrpwd authentication
    password: str | None = None


class StoreConf(msgspec.Struct, forbid_unknown_fields=True):
    root: str = "runs"  # where clean runs and recordings live (relative to fleet.toml)
    runs: list[str] = []  # MCAP files of clean runs to serve (relative to root)
    record_anomalies: bool = True
    top_k: int = 3


class DetectorConf(msgspec.Struct, forbid_unknown_fields=True):
    backend: str = "xfeat-lighterglue"
    backend_conf: dict[str, Any] = {}
    preset: str = "default"
    pipeline: dict[str, Any] = {}
    delta: Literal["store", "config"] | float = "store"  # Δ source: store calibration, camera file, or a value
    max_distance: float = 1.0  # reference selection limits (the paper's d and o)
    max_angle_deg: float = 30.0
    robots: list[str] = []  # robots served; empty = share all robots with the other detectors
    weights_dir: str | None = None  # SuperPoint/SuperGlue weight files
    # where the learned backends run: "auto" = CUDA when torch sees a GPU, else the CPU (detector.runtime)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    # comparison workers of one detector service: "auto" = one process per usable core (one torch thread
    # each); 1 = in the service's own process with the backend's threads (detector.pool)
    workers: Literal["auto"] | int = "auto"


class MonitorConf(msgspec.Struct, forbid_unknown_fields=True):
    host: str = "127.0.0.1"
    port: int = 8765  # 0: any free port (the monitor logs the URL it serves)
    database: str = "monitor.sqlite"
    merge_radius_m: float = 1.0
    settings: dict[str, Any] = {}  # monitor.server.default_conf overrides (keep_images, max_range_m, ...)


class FleetConfig(msgspec.Struct, forbid_unknown_fields=True):
    site: str
    robots: list[RobotConf]
    bus: BusConf = field(default_factory=BusConf)
    store: StoreConf = field(default_factory=StoreConf)
    detector: DetectorConf = field(default_factory=DetectorConf)
    monitor: MonitorConf = field(default_factory=MonitorConf)
    base_dir: str = "."  # filled in by ``load`` with the directory of the file

    def robot(self, robot_id: str) -> RobotConf:
        for r in self.robots:
            if r.robot_id == robot_id:
                return r
        raise ConfigError(f"robot {robot_id!r} is not in the config (robots: {[r.robot_id for r in self.robots]})")

    def backend_conf(self) -> dict[str, Any]:
        """``[detector.backend_conf]`` with ``detector.weights_dir`` filled in and resolved from this file's folder.

        Only the paper stack (``superpoint-superglue``) reads weight files from a folder the user names.
        """
        bc = dict(self.detector.backend_conf)
        wd = bc.get("weights_dir") or self.detector.weights_dir
        if self.detector.backend == "superpoint-superglue" and wd:
            bc["weights_dir"] = str(self.path(wd))
        return bc

    def path(self, p: str) -> Path:
        """Resolve a path from the config relative to the config file's directory."""
        q = Path(p)
        return q if q.is_absolute() else Path(self.base_dir) / q


def _validate(cfg: FleetConfig, source: str) -> FleetConfig:
    keys.check_chunk(cfg.site, f"{source}: site")
    seen: set[str] = set()
    for i, r in enumerate(cfg.robots):
        keys.check_chunk(r.robot_id, f"{source}: robots[{i}].robot_id")
        if r.robot_id in seen:
            raise ConfigError(f"{source}: robots[{i}].robot_id {r.robot_id!r} appears twice")
        seen.add(r.robot_id)
        if not r.cameras:
            raise ConfigError(f"{source}: robots[{i}].cameras is empty; expected at least one camera")
        if not r.pose_rate_hz > 0:
            raise ConfigError(f"{source}: robots[{i}].pose_rate_hz = {r.pose_rate_hz!r}; expected > 0")
        names: set[str] = set()
        for j, c in enumerate(r.cameras):
            where = f"{source}: robots[{i}].cameras[{j}]"
            keys.check_chunk(c.name, f"{where}.name")
            if c.name in names:
                raise ConfigError(f"{where}.name {c.name!r} appears twice for robot {r.robot_id!r}")
            names.add(c.name)
            if not c.rate_hz > 0:
                raise ConfigError(f"{where}.rate_hz = {c.rate_hz!r}; expected > 0")
            ext = c.extrinsics
            values = [*ext.position, *ext.orientation]
            if not all(math.isfinite(v) for v in values) or math.hypot(*ext.orientation) < 1e-9:
                raise ConfigError(f"{where}.extrinsics = {ext}: non-finite value or zero quaternion")
            k = c.intrinsics
            if k.width <= 0 or k.height <= 0 or k.fx <= 0 or k.fy <= 0:
                raise ConfigError(
                    f"{source}: robots[{i}].cameras[{j}].intrinsics has non-positive size or focal length {k}"
                )
    for name, v in (("detector.max_distance", cfg.detector.max_distance),
                    ("detector.max_angle_deg", cfg.detector.max_angle_deg)):
        if not v > 0:
            raise ConfigError(f"{source}: {name} = {v!r}; expected a positive number")
    if isinstance(cfg.detector.delta, float) and not 0.0 <= cfg.detector.delta < 1.0:
        raise ConfigError(f"{source}: detector.delta = {cfg.detector.delta!r}; expected 0 ≤ Δ < 1")
    w = cfg.detector.workers
    if w != "auto" and (isinstance(w, bool) or not isinstance(w, int) or w < 1):
        raise ConfigError(f"{source}: detector.workers = {w!r}; expected \"auto\" or an integer ≥ 1")
    if not 0 <= cfg.monitor.port < 65536:
        raise ConfigError(f"{source}: monitor.port = {cfg.monitor.port!r}; expected 1..65535 (0: any free port)")
    for r in cfg.detector.robots:
        if r not in seen:
            raise ConfigError(f"{source}: detector.robots names {r!r}, which is not among robots {sorted(seen)}")
    return cfg


def loads(text: str, source: str = "<string>", base_dir: str = ".") -> FleetConfig:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from e
    raw.setdefault("base_dir", base_dir)
    try:
        cfg = msgspec.convert(raw, FleetConfig)
    except msgspec.ValidationError as e:
        raise ConfigError(f"{source}: {e}") from e
    return _validate(cfg, source)


def load(path: str | Path) -> FleetConfig:
    """Load and validate ``fleet.toml``; every error names the file and the offending key."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read config ({e.strerror})") from e
    return loads(text, str(path), str(path.parent.resolve()))
