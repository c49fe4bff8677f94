"""Record runs to MCAP: a robot's frames and poses from the bus, anomaly reports, or a sim run directly.

- ``record(conf, robot_id, out)`` — ``fleetwatch store record``: subscribes to everything robot ``robot_id``
  publishes, writes its frames and poses (the exact bytes received) plus the cameras' ``camera_info`` from
  ``fleet.toml``. A message that does not decode is logged, counted and skipped; it never costs what was
  already written. For a lossless clean run, have the agent publish with ``frame_congestion = "block"``
  (or replay a file, which always blocks): a subscriber cannot undo a drop at the publisher.
- ``record_anomalies(session, writer, site, stop_event)`` — used by the store service: every report of
  the site, with its regions as Foxglove image annotations over the query image it carries.
- ``write_run(path, source, ...)`` — any ``fleet.source.Source`` straight to MCAP, no bus (``fleetwatch
  store export`` and ``fleetwatch up``'s first-start clean run pass it the simulator; the store never
  imports the simulator, it only reads the source interface).

Zenoh callbacks run on Zenoh's threads; they only enqueue. One writer thread (the caller's) writes, so the
MCAP writer needs no lock and a slow disk never blocks Zenoh's receive threads for long.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fleet import bus, images, keys, messages
from fleet.config import CameraConf, FleetConfig
from fleet.messages import AnomalyReport, Frame, PoseMsg
from fleet.source import ImageEvent, Source, make_frame
from store.mcap_io import RunWriter

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

_STOPPED = threading.Event()  # a stop that has happened: ``_drain`` writes what is queued and returns
_STOPPED.set()


@dataclass
class RecordCounts:
    frames: int = 0
    poses: int = 0
    reports: int = 0
    bad: int = 0  # messages that did not decode or did not match their key
    rejected: int = 0  # of which images refused from their header (pixel cap, size, format): also in bad
    dropped: int = 0  # samples that found the recorder's queue full (the disk far slower than the bus)
    by_camera: dict[str, int] = field(default_factory=dict)


def _decode_sample(key: str, data: bytes, robot_id: str | None, sizes: dict[tuple[str, str], tuple[int, int]]
                   | None = None) -> Frame | PoseMsg | AnomalyReport | None:
    """Decode a robot sample; ``MessageError`` when it is malformed or claims another robot or camera.

    Images are checked from their headers (``fleet.images.check``: pixel cap, format, stated size and the
    camera's intrinsics from ``sizes``), so a bomb is never written into a run that others will decode;
    ``images.ImageRejected`` is raised for those.
    """
    try:
        info = keys.parse(key)
    except ValueError as e:
        raise messages.MessageError(str(e)) from e
    if robot_id is not None and info.robot_id != robot_id:
        return None
    typ = {"image": Frame, "pose": PoseMsg, "anomalies": AnomalyReport}.get(info.subject)
    if typ is None:
        return None  # stats and other subjects are not part of a run
    msg = messages.decode(data, typ)
    if msg.robot_id != info.robot_id or getattr(msg, "camera", info.camera) != info.camera:
        raise messages.MessageError(
            f"message for {msg.robot_id}/{getattr(msg, 'camera', '')} arrived on key {key}")
    if isinstance(msg, Frame):
        images.check_frame(msg, (sizes or {}).get((msg.robot_id, msg.camera)))
    elif isinstance(msg, AnomalyReport):
        for name in ("query_jpeg", "reference_jpeg"):
            if getattr(msg, name):
                try:
                    images.check(getattr(msg, name), "jpeg")
                except images.ImageError as e:
                    raise images.ImageRejected(f"{name}: {e}") from e
    return msg


def _drain(q: queue.Queue, writer: RunWriter, counts: RecordCounts, robot_id: str | None, stop: Any,
           end: float | None, flush_s: float, kinds: tuple[type, ...],
           before_first: Callable[[float], None] | None = None,
           sizes: dict[tuple[str, str], tuple[int, int]] | None = None) -> None:
    """Write queued samples until ``stop`` (or ``end``), then what is still queued; ``before_first(stamp)``
    runs before the first write."""
    last_flush = time.monotonic()
    while True:
        stopping = stop.is_set() or (end is not None and time.monotonic() >= end)
        try:
            key, data = q.get_nowait() if stopping else q.get(timeout=0.1)
        except queue.Empty:
            if stopping:
                return
            if time.monotonic() - last_flush >= flush_s:
                writer.flush()
                last_flush = time.monotonic()
            continue
        try:
            msg = _decode_sample(key, data, robot_id, sizes)
        except (messages.MessageError, images.ImageError) as e:
            counts.bad += 1
            counts.rejected += isinstance(e, images.ImageRejected)
            log.warning("recorder: skipping bad message on %s (%d so far): %s", key, counts.bad, e)
            continue
        if msg is None or not isinstance(msg, kinds):
            continue
        if before_first is not None:
            before_first(msg.stamp)
            before_first = None
        writer.write(msg, data)
        if isinstance(msg, Frame):
            counts.frames += 1
            counts.by_camera[msg.camera] = counts.by_camera.get(msg.camera, 0) + 1
        elif isinstance(msg, PoseMsg):
            counts.poses += 1
        else:
            counts.reports += 1


QUEUE_MAX = 2000  # samples waiting for the writer (~1.5 min of 2 cameras at 10 Hz with poses); beyond: dropped


def _enqueue(q: queue.Queue, counts: RecordCounts):
    """The subscriber callback: never blocks Zenoh's thread; a sample that finds the queue full is counted."""
    def callback(sample: Any) -> None:
        try:
            q.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))
        except queue.Full:
            counts.dropped += 1
            if counts.dropped in (1, 10) or counts.dropped % 1000 == 0:
                log.warning("recorder: queue full (%d samples waiting), %d sample(s) dropped so far", q.maxsize,
                            counts.dropped)

    return callback


def record(conf: FleetConfig, robot_id: str, out: str | Path, *, session: zenoh.Session | None = None,
           connect: Sequence[str] | None = None, listen: Sequence[str] | None = None,
           duration: float | None = None, stop_event: threading.Event | Any = None,
           ready_event: threading.Event | Any = None, flush_s: float = 1.0, views: bool = True) -> RecordCounts:
    """Record robot ``robot_id``'s frames and poses into ``out`` until ``stop_event`` or ``duration``.

    A given ``session`` is used as is (not closed); otherwise the bus is joined (``bus.join`` with
    ``connect`` / ``listen``) and left.
    ``ready_event`` (optional) is set once the subscription is declared, so a caller can start publishing.
    ``views=False`` leaves out the Foxglove views (half the size; replay and the store need only the wire).
    """
    robot = conf.robot(robot_id)
    sizes = {(robot_id, c.name): (c.intrinsics.width, c.intrinsics.height) for c in robot.cameras}
    stop = stop_event if stop_event is not None else threading.Event()
    counts = RecordCounts()
    q: queue.Queue = queue.Queue(QUEUE_MAX)
    meta = {"site": conf.site, "robot_id": robot_id, "kind": "recording"}
    info_written = False

    def camera_info(stamp: float) -> None:
        """Stamped at the run's first message, so Foxglove's timeline starts with the run, not in 1970."""
        nonlocal info_written
        for cam in robot.cameras:
            writer.write_camera_info(robot_id, cam.name, cam.intrinsics, cam.extrinsics, stamp=stamp)
        info_written = True

    with RunWriter(out, metadata=meta, flush_s=flush_s, views=views) as writer:
        writer.flush()
        with bus.joined(conf.bus, session, connect=connect, listen=listen) as sess:
            sub = sess.declare_subscriber(keys.robot_all(conf.site, robot_id), _enqueue(q, counts))
            log.info("recording robot %s of site %s into %s", robot_id, conf.site, out)
            if ready_event is not None:
                ready_event.set()
            end = None if duration is None else time.monotonic() + duration
            try:
                _drain(q, writer, counts, robot_id, stop, end, flush_s, (Frame, PoseMsg), camera_info, sizes)
            finally:
                sub.undeclare()
        # samples that arrived between the stop and undeclare
        _drain(q, writer, counts, robot_id, _STOPPED, None, flush_s, (Frame, PoseMsg),
               None if info_written else camera_info, sizes)
        if not info_written:  # an empty recording still says which cameras it was for
            camera_info(time.time())
    log.info("recorded %d frames %s, %d poses into %s (%d bad messages skipped, %d dropped: queue full)",
             counts.frames, counts.by_camera, counts.poses, out, counts.bad, counts.dropped)
    return counts


def record_anomalies(session: Any, writer: RunWriter, site: str, stop_event: threading.Event | Any,
                     *, flush_s: float = 1.0) -> RecordCounts:
    """Write every anomaly report of ``site`` (+ annotations and images it carries) until ``stop_event``.

    Blocks; run it in a thread of the store service. The caller owns ``session`` and ``writer``.
    """
    counts = RecordCounts()
    q: queue.Queue = queue.Queue(QUEUE_MAX)
    sub = session.declare_subscriber(keys.all_anomalies(site), _enqueue(q, counts))
    try:
        _drain(q, writer, counts, None, stop_event, None, flush_s, (AnomalyReport,))
    finally:
        sub.undeclare()
    _drain(q, writer, counts, None, _STOPPED, None, flush_s, (AnomalyReport,))
    log.info("recorded %d anomaly reports of site %s (%d bad skipped, %d dropped: queue full)", counts.reports, site,
             counts.bad, counts.dropped)
    return counts


def write_run(path: str | Path, source: Source, robot_id: str, camera_conf: list[CameraConf], *,
              metadata: dict[str, str] | None = None, encoding: str = "jpeg", jpeg_quality: int = 90,
              views: bool = True, progress: Any = None) -> RecordCounts:
    """Write one pass of ``source`` as robot ``robot_id`` straight to MCAP (no bus, the source's stamps).

    Frames are encoded exactly as the agent would publish them (``fleet.source.make_frame``), so a run
    written here and one recorded from the bus are interchangeable for the store. The cameras'
    ``camera_info`` is stamped at the first event, so Foxglove's timeline starts with the run.
    ``progress(frames_written)`` is called after every frame (``fleetwatch up``'s first start shows it).
    """
    counts = RecordCounts()
    seqs: dict[str, int] = {}
    pose_seq = 0
    meta = {"robot_id": robot_id, **(metadata or {})}
    with RunWriter(path, metadata=meta, views=views) as w:
        for ev in source.events():
            if pose_seq == 0 and not seqs:
                for c in camera_conf:
                    w.write_camera_info(robot_id, c.name, c.intrinsics, c.extrinsics, stamp=ev.stamp)
            if isinstance(ev, ImageEvent):
                seq = seqs.get(ev.camera, 0)
                w.write_frame(make_frame(ev, robot_id, ev.camera, seq, ev.stamp, encoding=encoding,
                                         jpeg_quality=jpeg_quality))
                seqs[ev.camera] = seq + 1
                counts.frames += 1
                counts.by_camera[ev.camera] = seq + 1
                if progress is not None:
                    progress(counts.frames)
            else:
                w.write_pose(PoseMsg(robot_id, ev.stamp, pose_seq, ev.pose))
                pose_seq += 1
                counts.poses += 1
        if pose_seq == 0 and not seqs:  # an empty source still says which cameras the run was for
            for c in camera_conf:
                w.write_camera_info(robot_id, c.name, c.intrinsics, c.extrinsics, stamp=time.time())
    log.info("wrote %s (%s) for %s: %d frames, %d poses → %s", source.spec, meta, robot_id, counts.frames,
             counts.poses, path)
    return counts


class ResilientRecording:
    """The store's anomaly recording, where a full (or failing) disk is an alarm, not the recorder's end.

    Why: the recorder used to stop with a traceback on ENOSPC and nothing told the monitor (issue 11). Here
    a failed write or flush (``OSError``) abandons the current file — readable up to its last complete chunk
    — logs the error once, counts it and raises ``alarm``. Reports heard while the disk is full wait in a
    bounded buffer (``max_pending``; beyond it the oldest are dropped and counted), together with those
    written since the last good flush, so a report that never reached the disk is not lost either. Every
    ``retry_s`` a new file (``…-partN.mcap``) is tried; when it opens and takes the buffer, the alarm clears.
    Quacks like ``RunWriter`` for ``_drain`` (``write``/``flush``); one thread only.
    """

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None, *, flush_s: float = 1.0,
                 retry_s: float = 5.0, max_pending: int = 256, opener: Callable[..., Any] = RunWriter) -> None:
        self.base = Path(path)
        self.metadata = dict(metadata or {})
        self.flush_s, self.retry_s, self.max_pending = flush_s, retry_s, max_pending
        self.opener = opener
        self.part = 0
        self.path: Path | None = None
        self.writer: Any = None
        self.unflushed: list[tuple[Any, bytes | None]] = []
        self.pending: list[tuple[Any, bytes | None]] = []
        self.written = self.write_errors = self.dropped = 0
        self.alarm = ""
        self.alarm_since: float | None = None
        self._last_flush = time.monotonic()
        self._next_try = 0.0
        self._open()
        if self.writer is None:
            log.error("anomaly recorder: cannot open %s (%s); retrying every %.0f s", self.base, self.alarm,
                      retry_s)

    def _open(self) -> bool:
        b = self.base
        path = b if self.part == 0 else b.with_name(f"{b.stem}-part{self.part}{b.suffix}")
        try:
            self.writer = self.opener(path, metadata=self.metadata, flush_s=1e9)
        except OSError as e:
            self._fail_open(e)
            return False
        self.path, self.part = path, self.part + 1
        return True

    def _fail_open(self, e: OSError) -> None:
        self.write_errors += 1
        self.alarm = f"cannot write anomaly recordings: {e.strerror or e}"
        self.alarm_since = self.alarm_since or time.time()
        self._next_try = time.monotonic() + self.retry_s

    def _fail(self, e: OSError) -> None:
        first = not self.alarm
        self._fail_open(e)
        self._queue(self.unflushed)
        self.unflushed = []
        broken, self.writer = self.writer, None
        try:  # give the file handle back; the file stays readable up to its last complete chunk
            f = getattr(broken, "_file", None)
            if f is not None:
                f.close()
        except OSError:
            pass
        (log.error if first else log.debug)("anomaly recorder: %s on %s (%d errors); buffering up to %d reports "
                                            "and retrying every %.0f s", e.strerror or e, self.path,
                                            self.write_errors, self.max_pending, self.retry_s)

    def _queue(self, items: list[tuple[Any, bytes | None]]) -> None:
        self.pending.extend(items)
        over = len(self.pending) - self.max_pending
        if over > 0:
            del self.pending[:over]
            self.dropped += over

    def _resume(self) -> None:
        if time.monotonic() < self._next_try or not self._open():
            return
        backlog, self.pending = self.pending, []
        try:
            for msg, data in backlog:
                self.writer.write(msg, data)
            self.writer.flush()
        except OSError as e:
            self.unflushed = backlog
            self._fail(e)
            return
        self.written += len(backlog)
        log.warning("anomaly recorder: writing again to %s after %.0f s (%d buffered reports written, %d dropped)",
                    self.path, time.time() - (self.alarm_since or time.time()), len(backlog), self.dropped)
        self.alarm, self.alarm_since = "", None
        self._last_flush = time.monotonic()

    def write(self, msg: Any, data: bytes | None = None) -> None:
        if self.writer is None:
            self._queue([(msg, data)])
            self._resume()
            return
        try:
            self.writer.write(msg, data)
        except OSError as e:
            self.unflushed.append((msg, data))
            self._fail(e)
            return
        self.unflushed.append((msg, data))
        if time.monotonic() - self._last_flush >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        if self.writer is None:
            self._resume()
            return
        try:
            self.writer.flush()
        except OSError as e:
            self._fail(e)
            return
        self.written += len(self.unflushed)
        self.unflushed = []
        self._last_flush = time.monotonic()

    def close(self) -> None:
        self.flush()
        if self.writer is not None:
            try:
                self.writer.close()
            except OSError as e:
                self._fail(e)
        if self.pending:
            log.error("anomaly recorder: %d reports could not be written (disk full at exit)", len(self.pending))

    def status(self) -> dict[str, Any]:
        return {"recording": str(self.path or ""), "reports": self.written, "write_errors": self.write_errors,
                "pending": len(self.pending) + len(self.unflushed), "dropped": self.dropped, "alarm": self.alarm,
                "alarm_since": self.alarm_since}
