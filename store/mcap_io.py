"""The one module that owns fleetwatch's MCAP format: topics, schemas, the writer beside the reader.

A run file holds two views of the same run:

- **Foxglove views** (protobuf, ``foxglove.*`` schemas, so Foxglove Studio shows them as they are)::

    /{robot_id}/{camera}/image          foxglove.CompressedImage   (jpeg / png frames)
    /{robot_id}/{camera}/image_raw      foxglove.RawImage          (raw bgr8 frames)
    /{robot_id}/{camera}/calibration    foxglove.CameraCalibration (once, at start)
    /{robot_id}/pose                    foxglove.PoseInFrame       (robot base in ``map``)
    /{robot_id}/{camera}/anomalies      foxglove.ImageAnnotations  (regions, stamped at the frame's stamp
                                                                    so Foxglove overlays them on the image)
    /{robot_id}/{camera}/reference      foxglove.CompressedImage   (the reference a report compared with)

- **Wire channels** (``msgpack``, the exact bytes of ``fleet.messages`` structs), so replay can republish
  byte-identical messages and nothing is lost in a conversion::

    /fleetwatch/{robot_id}/{camera}/frame         Frame
    /fleetwatch/{robot_id}/pose                   PoseMsg
    /fleetwatch/{robot_id}/{camera}/report        AnomalyReport
    /fleetwatch/{robot_id}/{camera}/camera_info   CameraInfo (intrinsics + extrinsics, once at start)

Every message's log time is its *stamp* (capture time, ns), so replay keeps the original timing and
Foxglove's timeline lines annotations up with their frames; publish time is the wall clock at writing.

Crash safety: the file is chunked (1 MB by default, lz4 or none — JPEG does not compress) and the
current chunk is closed and flushed at least every ``flush_s`` seconds, so a recorder killed with SIGKILL
leaves a file that ``read_messages`` reads up to its last complete chunk (it falls back to a
non-seeking scan when the summary at the end is missing, and warns with the count it recovered).
"""

from __future__ import annotations

import logging
import re
import struct
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any, Literal

import msgspec

from fleet import messages
from fleet.geometry import CameraModel, Pose
from fleet.messages import AnomalyReport, Frame, PoseMsg

log = logging.getLogger(__name__)

PROFILE = "fleetwatch"
WIRE_PREFIX = "/fleetwatch"
MSGPACK = "msgpack"
WireKind = Literal["frame", "pose", "report", "camera_info"]
WireMessage = Frame | PoseMsg | AnomalyReport


class CameraInfo(msgspec.Struct, tag="camera_info"):
    """A camera's intrinsics and its mounting (base → camera), written once at the start of a run."""

    robot_id: str
    camera: str
    intrinsics: CameraModel
    extrinsics: Pose = Pose()
    schema: int = messages.SCHEMA_VERSION


class McapFormatError(ValueError):
    """A file that is not a readable fleetwatch MCAP (the message names the file and the problem)."""


# --- topics: the only place a topic string is written -------------------------------------------------
def image_topic(robot_id: str, camera: str, raw: bool = False) -> str:
    return f"/{robot_id}/{camera}/image_raw" if raw else f"/{robot_id}/{camera}/image"


def reference_topic(robot_id: str, camera: str) -> str:
    return f"/{robot_id}/{camera}/reference"


def calibration_topic(robot_id: str, camera: str) -> str:
    return f"/{robot_id}/{camera}/calibration"


def pose_topic(robot_id: str) -> str:
    return f"/{robot_id}/pose"


def annotations_topic(robot_id: str, camera: str) -> str:
    return f"/{robot_id}/{camera}/anomalies"


def wire_topic(kind: WireKind, robot_id: str, camera: str | None = None) -> str:
    if kind == "pose":
        return f"{WIRE_PREFIX}/{robot_id}/pose"
    if camera is None:
        raise ValueError(f"a {kind} topic needs a camera")
    return f"{WIRE_PREFIX}/{robot_id}/{camera}/{kind}"


_WIRE_RE = re.compile(
    rf"^{WIRE_PREFIX}/(?P<robot>[^/]+)/(?:pose|(?P<camera>[^/]+)/(?P<kind>frame|report|camera_info))$"
)


def parse_wire_topic(topic: str) -> tuple[WireKind, str, str | None] | None:
    """``(kind, robot_id, camera)`` of a wire topic, or ``None`` for any other topic."""
    m = _WIRE_RE.match(topic)
    if not m:
        return None
    return (m["kind"] or "pose"), m["robot"], m["camera"]


_WIRE_TYPES: dict[str, type] = {"frame": Frame, "pose": PoseMsg, "report": AnomalyReport, "camera_info": CameraInfo}


# --- Foxglove protobuf views ---------------------------------------------------------------------------
def _stamp_ns(stamp: float) -> int:
    return int(round(stamp * 1e9))


def _ts(stamp: float):
    from google.protobuf.timestamp_pb2 import Timestamp

    t = Timestamp()
    t.FromNanoseconds(max(0, _stamp_ns(stamp)))
    return t


def frame_view(frame: Frame):
    """The Foxglove image message for a frame: CompressedImage (jpeg/png) or RawImage (bgr8)."""
    if frame.encoding == "raw":
        from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

        return RawImage(timestamp=_ts(frame.stamp), frame_id=frame.camera, width=frame.width,
                        height=frame.height, encoding="bgr8", step=frame.width * 3, data=frame.data)
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    return CompressedImage(timestamp=_ts(frame.stamp), frame_id=frame.camera, data=frame.data,
                           format=frame.encoding)


def pose_view(msg: PoseMsg):
    from foxglove_schemas_protobuf.Pose_pb2 import Pose as PbPose
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

    (x, y, z), (qx, qy, qz, qw) = msg.pose.position, msg.pose.orientation
    return PoseInFrame(timestamp=_ts(msg.stamp), frame_id=msg.frame_id,
                       pose=PbPose(position=Vector3(x=x, y=y, z=z),
                                   orientation=Quaternion(x=qx, y=qy, z=qz, w=qw)))


def calibration_view(camera: str, model: CameraModel, stamp: float = 0.0):
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

    fx, fy, cx, cy = model.fx, model.fy, model.cx, model.cy
    return CameraCalibration(
        timestamp=_ts(stamp), frame_id=camera, width=model.width, height=model.height,
        distortion_model="plumb_bob", D=[0.0] * 5, K=[fx, 0, cx, 0, fy, cy, 0, 0, 1],
        R=[1, 0, 0, 0, 1, 0, 0, 0, 1], P=[fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0],
    )


def _colour(kind: str, source: str) -> tuple[float, float, float]:
    """Missing blue; added red when a segment, orange when found by clusters or the change map."""
    if kind == "missing":
        return (0.2, 0.6, 1.0)
    return (1.0, 0.2, 0.2) if source == "segment" else (1.0, 0.6, 0.0)


def annotations_view(report: AnomalyReport):
    """Regions of a report as Foxglove ImageAnnotations (outline + label), stamped at the frame's stamp."""
    from foxglove_schemas_protobuf.Color_pb2 import Color
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
    from foxglove_schemas_protobuf.Point2_pb2 import Point2
    from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
    from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation

    ts = _ts(report.stamp)
    points, texts = [], []
    for region in report.report.regions:
        r, g, b = _colour(region.kind, region.source)
        x0, y0, x1, y1 = region.bbox
        outline = region.polygon or [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
        points.append(PointsAnnotation(
            timestamp=ts, type=PointsAnnotation.Type.LINE_LOOP,
            points=[Point2(x=float(x), y=float(y)) for x, y in outline],
            outline_color=Color(r=r, g=g, b=b, a=1.0), thickness=3.0,
        ))
        text = f"{region.label or region.kind} {region.score:.2f}"
        texts.append(TextAnnotation(
            timestamp=ts, position=Point2(x=float(x0), y=float(max(0, y0 - 4))), text=text, font_size=14.0,
            text_color=Color(r=1, g=1, b=1, a=1), background_color=Color(r=r, g=g, b=b, a=0.7),
        ))
    if report.report.status != "ok":
        texts.append(TextAnnotation(
            timestamp=ts, position=Point2(x=8.0, y=20.0), text=f"cannot compare: {report.report.reason}",
            font_size=14.0, text_color=Color(r=1, g=1, b=1, a=1), background_color=Color(r=0.3, g=0.3, b=0.3, a=0.7),
        ))
    return ImageAnnotations(points=points, texts=texts)


# --- writer ----------------------------------------------------------------------------------------------
class RunWriter:
    """Write a fleetwatch run (wire messages + Foxglove views) to an MCAP file; use as a context manager.

    ``views=False`` writes only the wire channels (half the size: images are not stored twice).
    Not thread-safe: call from one thread (the recorder serialises its callbacks through a queue).
    """

    def __init__(self, path: str | Path | IO[bytes], *, chunk_size: int = 1 << 20, compression: str = "lz4",
                 flush_s: float = 1.0, views: bool = True, metadata: dict[str, str] | None = None) -> None:
        from mcap.writer import CompressionType, Writer

        try:
            comp = {"lz4": CompressionType.LZ4, "none": CompressionType.NONE, "zstd": CompressionType.ZSTD}[compression]
        except KeyError:
            raise ValueError(f"compression {compression!r}: expected one of lz4, none, zstd") from None
        self.path = path if isinstance(path, (str, Path)) else getattr(path, "name", "<stream>")
        if isinstance(path, (str, Path)):
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            self._file: IO[bytes] = open(path, "wb")  # closed in close()
            self._owns_file = True
        else:
            self._file, self._owns_file = path, False
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=comp)
        self._writer.start(profile=PROFILE, library="fleetwatch")
        if metadata:
            self._writer.add_metadata("fleetwatch", {str(k): str(v) for k, v in metadata.items()})
        self._channels: dict[str, tuple[int, str]] = {}  # topic -> (channel id, schema name)
        self._schemas: dict[str, int] = {}
        self._flush_s = flush_s
        self._last_flush = time.monotonic()
        self._views = views
        self._closed = False
        self.counts: dict[str, int] = {"frame": 0, "pose": 0, "report": 0, "camera_info": 0}

    # -- channels
    def _proto_channel(self, topic: str, message: Any) -> int:
        name = type(message).DESCRIPTOR.full_name
        ch = self._channels.get(topic)
        if ch is not None:
            if ch[1] != name:
                raise ValueError(f"topic {topic!r} carries {ch[1]}, cannot write a {name}")
            return ch[0]
        if name not in self._schemas:
            from mcap_protobuf.schema import build_file_descriptor_set

            fds = build_file_descriptor_set(type(message))
            self._schemas[name] = self._writer.register_schema(name=name, encoding="protobuf",
                                                               data=fds.SerializeToString())
        cid = self._writer.register_channel(topic=topic, message_encoding="protobuf", schema_id=self._schemas[name])
        self._channels[topic] = (cid, name)
        return cid

    def _wire_channel(self, topic: str, kind: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            cid = self._writer.register_channel(topic=topic, message_encoding=MSGPACK, schema_id=0,
                                                metadata={"fleetwatch_type": _WIRE_TYPES[kind].__name__})
            ch = self._channels[topic] = (cid, kind)
        return ch[0]

    def _add(self, channel_id: int, log_time: int, data: bytes) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")
        self._writer.add_message(channel_id=channel_id, log_time=max(0, log_time), data=data,
                                 publish_time=time.time_ns())
        now = time.monotonic()
        if now - self._last_flush >= self._flush_s:
            self.flush()

    def _view(self, topic: str, message: Any, stamp: float) -> None:
        if self._views:
            self._add(self._proto_channel(topic, message), _stamp_ns(stamp), message.SerializeToString())

    def _wire(self, kind: WireKind, robot_id: str, camera: str | None, stamp: float, data: bytes) -> None:
        self._add(self._wire_channel(wire_topic(kind, robot_id, camera), kind), _stamp_ns(stamp), data)
        self.counts[kind] += 1

    # -- public API
    def write_frame(self, frame: Frame, data: bytes | None = None) -> None:
        """Write a frame; ``data`` is its msgpack bytes as received (kept byte-identical), else encoded."""
        self._wire("frame", frame.robot_id, frame.camera, frame.stamp, data or messages.encode(frame))
        if self._views:
            topic = image_topic(frame.robot_id, frame.camera, raw=frame.encoding == "raw")
            self._view(topic, frame_view(frame), frame.stamp)

    def write_pose(self, msg: PoseMsg, data: bytes | None = None) -> None:
        self._wire("pose", msg.robot_id, None, msg.stamp, data or messages.encode(msg))
        if self._views:
            self._view(pose_topic(msg.robot_id), pose_view(msg), msg.stamp)

    def write_report(self, report: AnomalyReport, data: bytes | None = None) -> None:
        """Write a report, its regions as image annotations, and the query/reference images it carries."""
        self._wire("report", report.robot_id, report.camera, report.stamp, data or messages.encode(report))
        if not self._views:
            return
        self._view(annotations_topic(report.robot_id, report.camera), annotations_view(report), report.stamp)
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

        if report.query_jpeg:
            self._view(image_topic(report.robot_id, report.camera), CompressedImage(
                timestamp=_ts(report.stamp), frame_id=report.camera, data=report.query_jpeg, format="jpeg"),
                report.stamp)
        if report.reference_jpeg:
            self._view(reference_topic(report.robot_id, report.camera), CompressedImage(
                timestamp=_ts(report.stamp), frame_id=report.camera, data=report.reference_jpeg, format="jpeg"),
                report.stamp)

    def write_camera_info(self, robot_id: str, camera: str, model: CameraModel, extrinsics: Pose | None = None,
                          stamp: float = 0.0) -> None:
        """Record a camera's intrinsics and mounting; call once per camera at the start of a run."""
        info = CameraInfo(robot_id, camera, model, extrinsics or Pose())
        self._wire("camera_info", robot_id, camera, stamp, messages.encode(info))
        if self._views:
            self._view(calibration_topic(robot_id, camera), calibration_view(camera, model, stamp), stamp)

    def write(self, msg: WireMessage, data: bytes | None = None) -> None:
        """Write any wire message (dispatch on its type)."""
        if isinstance(msg, Frame):
            self.write_frame(msg, data)
        elif isinstance(msg, PoseMsg):
            self.write_pose(msg, data)
        elif isinstance(msg, AnomalyReport):
            self.write_report(msg, data)
        else:
            raise TypeError(f"cannot write a {type(msg).__name__} to a run file")

    def flush(self) -> None:
        """Close the current chunk and push it to the OS: everything written so far survives a SIGKILL."""
        if not self._closed:
            self._writer.flush()
            self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the summary (index) and close the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            if self._owns_file:
                self._file.close()
        log.info("%s: wrote %s", self.path, self.counts)

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- reader ----------------------------------------------------------------------------------------------
# What the mcap library raises on a damaged or truncated file, beside its own McapError.
_READ_ERRORS: tuple[type[BaseException], ...] = (
    OSError, ValueError, EOFError, IndexError, KeyError, RuntimeError, struct.error)
class RawMessage(msgspec.Struct, frozen=True):
    """One wire message as stored: its kind, ids from the topic, log time and the exact msgpack bytes."""

    kind: WireKind
    robot_id: str
    camera: str | None
    log_time_ns: int
    data: bytes

    def decode(self) -> WireMessage | CameraInfo:
        return messages.decode(self.data, _WIRE_TYPES[self.kind])


def _open(path: str | Path) -> IO[bytes]:
    try:
        return open(path, "rb")
    except OSError as e:
        raise McapFormatError(f"{path}: cannot open recording ({e.strerror})") from e


def _tell(f: IO[bytes]) -> int | str:
    try:
        return f.tell()
    except (OSError, ValueError):
        return "?"


def _iter_raw_records(path: str | Path, topic_filter) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log_time, data) in log-time order; a truncated file is scanned up to its last good record."""
    from mcap.exceptions import McapError
    from mcap.reader import SeekingReader
    from mcap.records import Channel, Header, Message
    from mcap.stream_reader import StreamReader

    with _open(path) as f:
        summary = None
        try:
            summary = SeekingReader(f).get_summary()
        except (McapError, *_READ_ERRORS):
            summary = None
        if summary is not None:
            f.seek(0)
            reader = SeekingReader(f)
            topics = [c.topic for c in summary.channels.values() if topic_filter(c.topic)]
            if not topics:
                return
            n = 0
            it = reader.iter_messages(topics=topics, log_time_order=True)
            while True:
                try:
                    _schema, channel, message = next(it)
                except StopIteration:
                    return
                except (McapError, *_READ_ERRORS) as e:  # a damaged chunk (bit flips, bad CRC, bad lz4)
                    raise McapFormatError(f"{path}: damaged recording near byte offset {_tell(f)} after {n} "
                                          f"good messages ({type(e).__name__}: {e})") from e
                n += 1
                yield channel.topic, message.log_time, message.data
        # No summary: the writer never finished (killed) — scan what is there, in file order, then sort.
        f.seek(0)
        out: list[tuple[int, int, str, bytes]] = []
        channels: dict[int, str] = {}
        header = False
        reason = "no summary section"
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Header):
                    header = True
                elif isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = channels.get(record.channel_id)
                    if topic is not None and topic_filter(topic):
                        out.append((record.log_time, len(out), topic, record.data))
        except (McapError, *_READ_ERRORS) as e:
            if not header:
                raise McapFormatError(f"{path}: not an MCAP file at byte offset {_tell(f)} "
                                      f"({type(e).__name__}: {e})") from e
            reason = f"damaged or truncated near byte offset {_tell(f)}: {type(e).__name__} {e}".strip()
        log.warning("%s: incomplete recording (%s); recovered %d messages up to the last complete chunk",
                    path, reason, len(out))
        out.sort(key=lambda t: (t[0], t[1]))
        for log_time, _n, topic, data in out:
            yield topic, log_time, data


def read_raw(path: str | Path, robots: Iterable[str] | None = None,
             kinds: Iterable[str] = ("frame", "pose", "report")) -> Iterator[RawMessage]:
    """Wire messages of a run file as stored (exact bytes), in log-time order, optionally for some robots."""
    wanted_robots = None if robots is None else set(robots)
    wanted_kinds = set(kinds)

    def keep(topic: str) -> bool:
        p = parse_wire_topic(topic)
        return p is not None and p[0] in wanted_kinds and (wanted_robots is None or p[1] in wanted_robots)

    for topic, log_time, data in _iter_raw_records(path, keep):
        kind, robot_id, camera = parse_wire_topic(topic)  # type: ignore[misc]
        yield RawMessage(kind, robot_id, camera, log_time, data)


def wire_channels(path: str | Path) -> list[tuple[WireKind, str, str | None]]:
    """``(kind, robot_id, camera)`` of every wire channel in the file (from the summary when present)."""
    from mcap.exceptions import McapError
    from mcap.reader import SeekingReader

    with _open(path) as f:
        try:
            summary = SeekingReader(f).get_summary()
        except (McapError, *_READ_ERRORS):
            summary = None
    if summary is not None:
        found = [parse_wire_topic(c.topic) for c in summary.channels.values()]
    else:
        kinds = ("frame", "pose", "report", "camera_info")
        found = [(r.kind, r.robot_id, r.camera) for r in read_raw(path, kinds=kinds)]
    return sorted({f for f in found if f is not None}, key=lambda t: (t[1], t[0], t[2] or ""))


def read_messages(path: str | Path, robots: Iterable[str] | None = None) -> Iterator[WireMessage]:
    """Decoded wire messages (Frame | PoseMsg | AnomalyReport) in log-time order.

    A message that does not decode is skipped with a warning (one bad record must not hide a run);
    a truncated file yields everything up to its last complete chunk.
    """
    bad = 0
    for raw in read_raw(path, robots):
        try:
            yield raw.decode()
        except messages.MessageError as e:
            bad += 1
            log.warning("%s: skipping undecodable %s of %s at %d: %s", path, raw.kind, raw.robot_id,
                        raw.log_time_ns, e)
    if bad:
        log.warning("%s: skipped %d undecodable messages", path, bad)


def read_camera_info(path: str | Path) -> dict[tuple[str, str], tuple[CameraModel, Pose]]:
    """``{(robot_id, camera): (intrinsics, extrinsics base→camera)}`` recorded in a run file."""
    out: dict[tuple[str, str], tuple[CameraModel, Pose]] = {}
    for raw in read_raw(path, kinds=("camera_info",)):
        try:
            info = raw.decode()
        except messages.MessageError as e:
            log.warning("%s: skipping undecodable camera_info of %s: %s", path, raw.robot_id, e)
            continue
        out[(info.robot_id, info.camera)] = (info.intrinsics, info.extrinsics)
    return out
