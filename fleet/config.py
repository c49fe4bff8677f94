"""``fleet.toml``: decoded and validated with msgspec into typed structs.

An error names the key, the value and what was expected (msgspec's path, e.g. ``$.robots[0].cameras``).
Component settings that are free-form dicts (``detector.backend_conf``, ``detector.pipeline``) are
checked by the component's own ``default_conf`` merge, which lists the valid keys.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any, Literal

import msgspec
import tomllib
from msgspec import field

from fleet import keys
from fleet.conf import ConfigError, check_number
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
    # a folder of ``<identity>.pem`` / ``<identity>.key`` (``fleetwatch certs``): each process presents the
    # certificate of its identity (``fleet.roles``), the hub's router ``hub.pem``; the explicit
    # ``*_certificate`` / ``*_private_key`` above take precedence (a host with one certificate)
    certificates: str | None = None


class UsrPwdConf(msgspec.Struct, forbid_unknown_fields=True):
    """User/password authentication: the user is the process's identity (``fleet.roles``); the secret is
    never in fleet.toml but in a file of ``user:password`` lines (what the hub's router accepts, and where
    a member looks up its own password) or in an environment variable named here (a member's own)."""

    credentials_file: str | None = None
    password_env: str | None = None


class AclConf(msgspec.Struct, forbid_unknown_fields=True):
    """Roles on the bus, enforced by the hub's router (``fleet.roles.access_control``)."""

    enabled: bool = False
    # detector ids with a detector role (identities detector-<id>)
    detectors: list[str] = field(default_factory=lambda: ["d1"])


class BusConf(msgspec.Struct, forbid_unknown_fields=True):
    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = []
    connect: list[str] = []
    multicast_scouting: bool = False
    tls: TlsConf | None = None
    usrpwd: UsrPwdConf | None = None
    acl: AclConf = field(default_factory=AclConf)
    identity: str = ""  # who this process is on the bus: set per process by fleetwatch (fleet.roles), not in TOML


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
    # comparison method per camera: "store" = the one the store calibrated on the clean run (the homography
    # method where it stays quiet there, else the preset's; detector.calibrate.check_method); "preset" = always
    # the preset's
    method: Literal["store", "preset"] = "store"
    max_distance: float = 1.0  # reference selection limits (the paper's d and o)
    max_angle_deg: float = 30.0
    robots: list[str] = []  # robots served; empty = share all robots with the other detectors
    weights_dir: str | None = None  # SuperPoint/SuperGlue weight files
    # where the learned backends run: "auto" = CUDA when torch sees a GPU, else the CPU (detector.runtime)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    # comparison workers of one detector service: "auto" = one process per usable core (one torch thread
    # each); 1 = in the service's own process with the backend's threads (detector.pool)
    workers: Literal["auto"] | int = "auto"
    # while a worker compares a frame with its best reference, an idle one matches it with the next reference,
    # which the confirmation then needs no matching for: reports sooner at the same results, for matchings on
    # idle cores (detector.compare.Spares); false on a host whose idle cores other work needs
    match_ahead: bool = True


class MonitorConf(msgspec.Struct, forbid_unknown_fields=True):
    host: str = "127.0.0.1"
    port: int = 8765  # 0: any free port (the monitor logs the URL it serves)
    database: str = "monitor.sqlite"
    merge_radius_m: float = 1.0
    accounts: str | None = None  # operator accounts file (monitor.auth); none: a one-time token, loopback only
    allowed_hosts: list[str] = []  # Host names the page answers to besides the loopback names (DNS rebinding)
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


# zenoh locators: <protocol>/<address>[#metadata]; the IP protocols need host:port
_IP_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws)/(\[[0-9A-Fa-f:.%\w]+\]|[A-Za-z0-9_.\-]+):(\d{1,5})(#.*)?$")
_OTHER_ENDPOINT = re.compile(r"^(unixsock-stream|unixpipe|vsock|serial)/\S+$")


def check_endpoint(ep: Any, where: str) -> str:
    """A Zenoh endpoint such as ``tcp/127.0.0.1:7447`` or ``tls/[::1]:7447``; else a ``ConfigError`` naming it."""
    if not isinstance(ep, str):
        raise ConfigError(f"{where} = {ep!r}; expected an endpoint string like \"tcp/127.0.0.1:7447\"")
    m = _IP_ENDPOINT.match(ep)
    if m:
        if not 0 <= int(m.group(3)) <= 65535:
            raise ConfigError(f"{where} = {ep!r}: port {m.group(3)} is out of range 0..65535")
        return ep
    if _OTHER_ENDPOINT.match(ep):
        return ep
    raise ConfigError(f"{where} = {ep!r}: not an endpoint; expected <protocol>/<host>:<port>, e.g. "
                      "\"tcp/127.0.0.1:7447\" (protocols: tcp, udp, tls, quic, ws, unixsock-stream)")


def _validate_ranges(cfg: FleetConfig, source: str) -> None:
    """Every number finite and in range, every endpoint parsed — before any service starts (issue 11)."""
    from fleet.images import MAX_PIXELS

    for i, r in enumerate(cfg.robots):
        check_number(f"{source}: robots[{i}].pose_rate_hz", r.pose_rate_hz, minimum=0, exclusive_min=True,
                     maximum=10_000)
        for j, c in enumerate(r.cameras):
            where = f"{source}: robots[{i}].cameras[{j}]"
            check_number(f"{where}.rate_hz", c.rate_hz, minimum=0, exclusive_min=True, maximum=1000)
            k = c.intrinsics
            for name in ("fx", "fy", "cx", "cy"):
                check_number(f"{where}.intrinsics.{name}", getattr(k, name))
            if k.width * k.height > MAX_PIXELS:
                raise ConfigError(f"{where}.intrinsics is {k.width}×{k.height}, over the {MAX_PIXELS:,}-pixel "
                                  "cap of fleet.images")
    for name in ("listen", "connect"):
        for i, ep in enumerate(getattr(cfg.bus, name)):
            check_endpoint(ep, f"{source}: bus.{name}[{i}]")
    check_number(f"{source}: store.top_k", cfg.store.top_k, integer=True, minimum=1, maximum=100)
    check_number(f"{source}: detector.max_distance", cfg.detector.max_distance, minimum=0, exclusive_min=True)
    check_number(f"{source}: detector.max_angle_deg", cfg.detector.max_angle_deg, minimum=0, exclusive_min=True,
                 maximum=180)
    if isinstance(cfg.detector.delta, float):
        check_number(f"{source}: detector.delta", cfg.detector.delta, minimum=0, maximum=1)
    check_number(f"{source}: monitor.merge_radius_m", cfg.monitor.merge_radius_m, minimum=0, exclusive_min=True)
    for name in ("host", "database"):
        if not getattr(cfg.monitor, name).strip():
            raise ConfigError(f"{source}: monitor.{name} is empty")


def _validate(cfg: FleetConfig, source: str, check_files: bool = True) -> FleetConfig:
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
    _validate_ranges(cfg, source)
    return msgspec.structs.replace(cfg, bus=_validate_bus(cfg.bus, source, Path(cfg.base_dir), check_files))


_ENV_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _file(base: Path, value: str | None, key: str, source: str, *, folder: bool = False,
          check: bool = True) -> str | None:
    """A path of the [bus] section resolved against fleet.toml's folder; it must exist now (a missing
    certificate is a configuration error at start-up, not a TLS failure minutes later)."""
    if value is None:
        return None
    p = Path(value) if Path(value).is_absolute() else base / value
    if check and not (p.is_dir() if folder else p.is_file()):
        raise ConfigError(f"{source}: {key} = {value!r}: no such {'folder' if folder else 'file'} ({p})")
    return str(p)


def _validate_bus(b: BusConf, source: str, base: Path, check_files: bool = True) -> BusConf:
    """The security settings of ``[bus]``: files exist, TLS is on the endpoints it protects, the ACL can
    tell members apart, and no secret sits in fleet.toml."""
    tls, up = b.tls, b.usrpwd
    if tls is not None:
        tls = msgspec.structs.replace(tls, **{
            k: _file(base, getattr(tls, k), f"bus.tls.{k}", source, check=check_files)
            for k in ("root_ca_certificate", "listen_certificate", "listen_private_key", "connect_certificate",
                      "connect_private_key")},
            certificates=_file(base, tls.certificates, "bus.tls.certificates", source, folder=True,
                               check=check_files))
        for cert, key in (("listen_certificate", "listen_private_key"), ("connect_certificate", "connect_private_key")):
            if (getattr(tls, cert) is None) != (getattr(tls, key) is None):
                raise ConfigError(f"{source}: bus.tls.{cert} and bus.tls.{key} go together; only one is set")
        if tls.enable_mtls and tls.root_ca_certificate is None:
            raise ConfigError(f"{source}: bus.tls.enable_mtls = true needs bus.tls.root_ca_certificate (the CA "
                              "that signed the members' certificates)")
        if tls.enable_mtls:
            plain = [e for e in [*b.listen, *b.connect] if not e.startswith("tls/")]
            if plain:
                raise ConfigError(f"{source}: bus.tls.enable_mtls = true but bus.listen/connect has non-TLS "
                                  f"endpoints {plain}: a client would join there without a certificate; "
                                  "use tls/HOST:PORT")
    if up is not None:
        if up.password_env is not None and not _ENV_NAME.match(up.password_env):
            raise ConfigError(f"{source}: bus.usrpwd.password_env must name an environment variable "
                              "(letters, digits, '_'), never hold the password itself")
        if up.credentials_file is None and up.password_env is None:
            raise ConfigError(f"{source}: [bus.usrpwd] needs credentials_file (user:password lines) or "
                              "password_env (the variable holding this process's password)")
        up = msgspec.structs.replace(up, credentials_file=_file(base, up.credentials_file,
                                                                "bus.usrpwd.credentials_file", source,
                                                                check=check_files))
    if b.acl.enabled:
        if b.mode == "peer":
            raise ConfigError(f"{source}: bus.acl.enabled needs bus.mode = \"router\" or \"client\": peers "
                              "exchange data directly, past the router that enforces the roles")
        if not (tls is not None and tls.enable_mtls) and up is None:
            raise ConfigError(f"{source}: bus.acl.enabled needs a way to tell members apart: "
                              "bus.tls.enable_mtls = true (certificate common names) or [bus.usrpwd] (usernames)")
        if not b.acl.detectors:
            raise ConfigError(f"{source}: bus.acl.detectors is empty; expected the ids of the detectors "
                              "allowed on the bus (e.g. [\"d1\"])")
        for i, d in enumerate(b.acl.detectors):
            keys.check_chunk(d, f"{source}: bus.acl.detectors[{i}]")
        if len(set(b.acl.detectors)) != len(b.acl.detectors):
            raise ConfigError(f"{source}: bus.acl.detectors {b.acl.detectors} names a detector twice")
    return msgspec.structs.replace(b, tls=tls, usrpwd=up)


_NOT_IN_TOML = {
    "password": "a password in fleet.toml is refused: put user:password lines in the file named by "
                "bus.usrpwd.credentials_file, or name an environment variable in bus.usrpwd.password_env",
    "user": "the bus user is each process's identity (robot-<id>, detector-<id>, store, monitor); "
            "configure [bus.usrpwd] instead",
    "identity": "bus.identity is set by each fleetwatch command for its own process; remove it",
}


def loads(text: str, source: str = "<string>", base_dir: str = ".", check_files: bool = True) -> FleetConfig:
    """Parse and validate; ``check_files=False`` resolves the [bus] files without requiring them (for
    ``fleetwatch certs``, which makes them)."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from e
    raw.setdefault("base_dir", base_dir)
    bus_raw = raw.get("bus")
    for k, why in _NOT_IN_TOML.items():
        if isinstance(bus_raw, dict) and k in bus_raw:
            raise ConfigError(f"{source}: bus.{k}: {why}")
    try:
        cfg = msgspec.convert(raw, FleetConfig)
    except msgspec.ValidationError as e:
        raise ConfigError(f"{source}: {e}") from e
    return _validate(cfg, source, check_files)


def load(path: str | Path, check_files: bool = True) -> FleetConfig:
    """Load and validate ``fleet.toml``; every error names the file and the offending key."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read config ({e.strerror})") from e
    return loads(text, str(path), str(path.parent.resolve()), check_files)
