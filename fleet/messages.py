"""Messages on the bus: msgspec Structs encoded as msgpack, each with a schema version.

Every put carries an ``Attachment`` (sequence number, source timestamp, source id — the rmw_zenoh
convention), so a receiver can count gaps and measure latency without decoding the payload.
A decoder that meets a newer ``schema`` rejects the message with a clear error instead of misreading it.

Schema history (``SCHEMA_VERSION`` is what this build writes; it reads every version up to it):

- 2: a region's ``kind`` is what changed (``added`` | ``missing``) and the new ``source`` says how it was
  found (``segment`` | ``cluster`` | ``change``). A schema-1 ``AnomalyReport`` is still read: kind
  ``segment`` / ``cluster`` becomes kind ``added`` with that source, ``missing`` stays ``missing`` with
  source ``unknown`` (``fleet.report.RegionV1``). Other messages are unchanged.
- 1: the first contract (one region ``kind``: ``segment`` | ``cluster`` | ``missing``).
"""

from __future__ import annotations

import math
import time
from typing import Literal

import msgspec

from fleet.features import ENCODER, DenseFeatures, Features, decoder
from fleet.geometry import CameraModel, Pose
from fleet.report import Report, ReportV1

SCHEMA_VERSION = 2


class Attachment(msgspec.Struct, array_like=True):
    seq: int
    stamp_ns: int  # source timestamp, ns since the epoch
    source: str  # publisher id (robot id, detector id)


class Frame(msgspec.Struct, tag="frame"):
    """One camera image. ``encoding`` is ``jpeg`` (default), ``png`` or ``raw`` (BGR8, row-major)."""

    robot_id: str
    camera: str
    stamp: float  # capture time, seconds (robot clock, same clock as poses)
    seq: int
    encoding: Literal["jpeg", "png", "raw"]
    width: int
    height: int
    data: bytes
    schema: int = SCHEMA_VERSION


class PoseMsg(msgspec.Struct, tag="pose"):
    """Lidar-odometry pose of the robot *base* in the map frame."""

    robot_id: str
    stamp: float
    seq: int
    pose: Pose
    frame_id: str = "map"
    schema: int = SCHEMA_VERSION


class AnomalyReport(msgspec.Struct, tag="anomalies"):
    """The detector's verdict on one frame, with what a monitor needs to show before/after."""

    robot_id: str
    camera: str
    stamp: float
    seq: int  # the frame's sequence number
    detector_id: str
    report: Report
    camera_pose: Pose | None = None  # map ← camera at the frame's stamp (interpolated), if known
    intrinsics: CameraModel | None = None
    reference_id: str = ""  # keyframe id in the store
    reference_pose: Pose | None = None
    query_jpeg: bytes = b""  # the query frame (only when regions were found)
    reference_jpeg: bytes = b""  # the reference frame it was compared with
    latency_ms: float = 0.0  # frame capture → report publish
    schema: int = SCHEMA_VERSION


class Stats(msgspec.Struct, tag="stats"):
    """Periodic health of a detector for one robot."""

    robot_id: str
    detector_id: str
    stamp: float
    fps: float
    latency_ms_p50: float
    latency_ms_p95: float
    frames: int
    reports: int
    drops: int
    errors: int
    cannot_compare: int
    deltas: dict[str, float] = {}  # calibrated Δ per camera
    schema: int = SCHEMA_VERSION


class StoreStats(msgspec.Struct, tag="storestats"):
    """Periodic health of the store: what it serves and whether its anomaly recorder is writing.

    ``alarm`` is empty while all is well; otherwise why recording is paused (e.g. "No space left on
    device"). Reports heard meanwhile wait in a bounded buffer (``pending``; beyond it ``dropped``) and are
    written once the disk has room again.
    """

    stamp: float
    keyframes: int
    queries: int
    errors: int
    recording: str = ""  # the current anomaly recording file ("" when not recording)
    reports: int = 0  # anomaly reports written
    write_errors: int = 0
    pending: int = 0
    dropped: int = 0
    alarm: str = ""
    alarm_since: float | None = None


class FleetStatus(msgspec.Struct, tag="fleetstatus"):
    """What the fleet as a whole is doing (``keys.fleet_status``), for the monitor's "preparing" banner.

    ``state``: ``preparing`` (first start: clean run, reference features, calibration, workers) or ``running``;
    ``step`` names the slow step, ``done`` / ``total`` its progress (total 0 = unknown)."""

    state: str
    step: str = ""
    done: int = 0
    total: int = 0
    stamp: float = 0.0
    schema: int = SCHEMA_VERSION


class ReferenceQuery(msgspec.Struct, tag="refquery"):
    """Ask the store for reference keyframes near a camera pose."""

    robot_id: str
    camera: str
    camera_pose: Pose
    top_k: int = 3
    max_distance: float = 1.0
    max_angle_deg: float = 30.0
    backend: str = ""  # features of this backend are returned with each candidate
    dense: int = 0  # the first this many candidates also carry the backend's dense map (if it has one)
    schema: int = SCHEMA_VERSION


class Keyframe(msgspec.Struct):
    keyframe_id: str
    camera: str
    stamp: float
    camera_pose: Pose
    distance: float
    angle_deg: float
    jpeg: bytes
    features: Features | None = None
    dense: DenseFeatures | None = None  # asked for by ``ReferenceQuery.dense``


class ReferenceReply(msgspec.Struct, tag="refreply"):
    candidates: list[Keyframe]
    delta: float | None = None  # the store's calibrated Δ for this camera and backend
    eps: float | None = None  # the store's calibrated DBSCAN eps (px) for this camera and backend (paper method)
    method: str = ""  # the camera's calibrated comparison method ("homography" | "" = the preset's own)
    reason: str = ""  # why no candidate: empty store, nothing within limits...
    schema: int = SCHEMA_VERSION


Message = Frame | PoseMsg | AnomalyReport | Stats | StoreStats | FleetStatus | ReferenceQuery | ReferenceReply


class MessageError(ValueError):
    """A payload that is not a valid fleetwatch message (the reason says what is wrong)."""


class _AnomalyReportV1(AnomalyReport, tag="anomalies"):
    """Schema 1 of ``AnomalyReport``: the same fields, with a schema-1 report (one region vocabulary)."""

    report: ReportV1

    def upgrade(self) -> AnomalyReport:
        fields = {f: getattr(self, f) for f in self.__struct_fields__ if f not in ("report", "schema")}
        return AnomalyReport(**fields, report=self.report.upgrade())


class _Schema(msgspec.Struct, tag="anomalies"):
    """Only the schema number of an ``AnomalyReport`` (every other field is skipped while decoding)."""

    schema: int = 1


# readers of older schemas: (type, schema) → (the struct that reads it, how to make the current type of it)
_OLDER: dict[type, tuple[int, type]] = {AnomalyReport: (1, _AnomalyReportV1)}
_SCHEMA_OF: dict[type, type] = {AnomalyReport: _Schema}
_DECODERS: dict[type, msgspec.msgpack.Decoder] = {}


def encode(msg: msgspec.Struct) -> bytes:
    return ENCODER.encode(msg)


def _decoder(typ: type) -> msgspec.msgpack.Decoder:
    dec = _DECODERS.get(typ)
    if dec is None:
        dec = _DECODERS[typ] = decoder(typ)
    return dec


def decode(data: bytes, typ: type):
    """Decode ``data`` as ``typ``; any failure (garbage, wrong type, newer schema) is a ``MessageError``.

    A message of an older schema that changed since (see the module docstring) is read with its own struct
    and returned as the current type.
    """
    try:
        older = _OLDER.get(typ)
        if older is not None and _decoder(_SCHEMA_OF[typ]).decode(data).schema <= older[0]:
            msg = _decoder(older[1]).decode(data).upgrade()
        else:
            msg = _decoder(typ).decode(data)
    except (msgspec.DecodeError, msgspec.ValidationError, ValueError, KeyError, TypeError) as e:
        raise MessageError(f"malformed {getattr(typ, '__name__', typ)} message: {e}") from e
    if getattr(msg, "schema", SCHEMA_VERSION) > SCHEMA_VERSION:
        raise MessageError(f"schema {msg.schema} is newer than this build understands ({SCHEMA_VERSION})")
    for name in msg.__struct_fields__:  # NaN/inf stamps or rates would poison recordings, JSON and sorting
        v = getattr(msg, name)
        if isinstance(v, float) and not math.isfinite(v):
            raise MessageError(f"malformed {typ.__name__} message: {name} = {v!r} is not finite")
    for name, pose in _poses(msg):
        why = pose_problem(pose)
        if why:
            raise MessageError(f"malformed {typ.__name__} message: {name} {why}")
    return msg


MAX_COORD = 1e8  # metres: beyond any site map (UTM northings stay under 1e7), far below 1e308
UNIT_TOLERANCE = 1e-3  # |‖q‖ − 1|: float32 round-off is ~1e-7; a zero or unnormalised quaternion is a bug


def pose_problem(pose: Pose) -> str:
    """Why ``pose`` cannot be used (non-finite or absurd coordinate, non-unit quaternion), or ""."""
    p, q = pose.position, pose.orientation
    if not all(math.isfinite(v) for v in (*p, *q)):
        return f"has a non-finite value {pose}"
    if any(abs(v) > MAX_COORD for v in p):
        return f"position {p} is beyond ±{MAX_COORD:g} m"
    norm = math.sqrt(sum(v * v for v in q))
    if abs(norm - 1.0) > UNIT_TOLERANCE:
        return f"orientation {q} is not a unit quaternion (norm {norm:.6g})"
    return ""


def _poses(msg: msgspec.Struct) -> list[tuple[str, Pose]]:
    """The poses a message carries, named, for ``decode``'s checks."""
    if isinstance(msg, PoseMsg):
        return [("pose", msg.pose)]
    if isinstance(msg, AnomalyReport):
        return [(n, p) for n, p in (("camera_pose", msg.camera_pose), ("reference_pose", msg.reference_pose))
                if p is not None]
    if isinstance(msg, ReferenceQuery):
        return [("camera_pose", msg.camera_pose)]
    if isinstance(msg, ReferenceReply):
        return [(f"candidates[{i}].camera_pose", k.camera_pose) for i, k in enumerate(msg.candidates)]
    return []


_ATT_ENC = msgspec.msgpack.Encoder()
_ATT_DEC = msgspec.msgpack.Decoder(Attachment)


def attachment(seq: int, source: str, stamp_ns: int | None = None) -> bytes:
    return _ATT_ENC.encode(Attachment(seq, time.time_ns() if stamp_ns is None else stamp_ns, source))


def read_attachment(data: bytes | None) -> Attachment | None:
    if not data:
        return None
    try:
        return _ATT_DEC.decode(data)
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None
