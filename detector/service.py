"""``fleetwatch detect-service``: the detector on the bus — frames and poses in, anomaly reports out.

Per frame: the query's features are extracted first (they need no pose); the robot's base pose is
interpolated at the frame's stamp from a short pose buffer (lerp + slerp, ``geometry.interpolate``) —
or, when the bracketing pose is not in yet and the newest is < ``max_extrapolate_s`` old, extrapolated
from the last two — and composed with the camera's extrinsics; the store is asked for the
nearest admissible references (``ReferenceQuery``); the pipeline compares the frame with the best one
using the store's calibrated Δ (or fleet.toml's); one ``AnomalyReport`` is published per processed frame
on ``keys.anomalies`` — ``ok`` with or without regions, or ``cannot_compare`` with the reason (no pose
yet, corrupt JPEG, no reference near this pose, store silent), so the monitor always knows why.

**Multi-reference confirmation.** When the best reference yields regions and the store returned ≥ 2
candidates, the frame is compared with the next candidate too, and a region is kept only if a region of
that second comparison overlaps it (IoU ≥ ``confirm_iou`` or ≥ half of the smaller box). A "change" that
only one reference disagrees with — a reference frame with motion blur, a person walking through the
clean run, a bad registration — is dropped. When the second comparison cannot be made, the first one's
regions stand (one reference is all there is). The extra comparison runs only for frames with regions,
so change-free frames cost one comparison.

**Overload.** Each camera has a 1-slot mailbox: a new frame replaces an unprocessed one (newest wins),
the replaced frame is counted in ``drops``; memory is bounded by cameras × (1 + ``backlog_s`` × rate)
frames plus a ``pose_buffer_max`` pose deque per robot. ``Stats`` per robot go out every ``stats_period_s``.

**Scale-out.** A detector pinned to robots (``detector.robots`` or ``--robots``) serves exactly those and
stays out of the shared pool. The others announce themselves with a liveliness token
(``keys.detector_alive``) and share all robots by rendezvous hashing of robot ids over the live detector
ids: deterministic (every detector computes the same owner from the same membership), and only the
robots of a joining / leaving detector move. Hand-over, and the guarantee:

- every detector subscribes to every robot; frames of robots it does not own go to a short per-camera
  backlog (``backlog_s`` seconds of frames), and it follows all reports on the bus (which frame seqs
  were reported);
- a detector that *loses* a robot stops taking its live frames at once (a frame being processed is
  finished and published); the frame waiting in its mailbox and frames it was holding from an earlier
  hand-over are still processed (the new owner may not have seen them: it may have joined after they
  were published);
- a detector that *gains* a robot waits a grace period — ``handover_s``, or twice its own slowest recent
  frame if longer (the previous owner may be finishing one), at most ``backlog_s`` / 2 — then processes
  the backlog frames no detector reported (re-checked as each is taken), then the live stream.

So, when membership changes one step at a time, the bus is healthy and the grace exceeds the previous
owner's per-frame time: every frame gets exactly one report — no duplicate (the old owner has stopped and
its last reports have arrived before the new owner starts) and no missing report (the new owner held the
frames published meanwhile) — provided the hand-over window is shorter than ``backlog_s``. Frames
published while no detector is alive are not reported; a frame replaced in a mailbox under overload is
counted as a drop, never silently lost. A detector killed with SIGKILL leaves the membership when the
router sees its connection close (immediately on one host; after the Zenoh lease across a network).
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from detector.report import reason_class
from fleet.conf import ConfigError, merge_conf
from fleet.config import CameraConf, FleetConfig

log = logging.getLogger(__name__)

default_conf: dict[str, Any] = {
    "workers": 1,  # comparison threads (each with its own pipeline); 1 uses the backend's own threads
    "pose_buffer_max": 600,  # poses kept per robot (30 s at 20 Hz)
    "max_pose_gap_s": 0.5,  # no interpolation across a gap longer than this
    "pose_wait_s": 0.5,  # a frame newer than the newest pose waits this long for the pose to arrive
    # …unless the newest pose is at most this much older than the frame: then the last two poses are
    # extrapolated at constant velocity (≤ 1 cm at 0.5 m/s — nothing for reference selection) instead of
    # stalling the frame until the next pose arrives; 0 = always wait for a bracketing pose
    "max_extrapolate_s": 0.06,
    "store_timeout_s": 5.0,  # per reference query
    "store_wait_s": 60.0,  # at start, wait this long for the store before processing frames
    "confirm": True,  # multi-reference confirmation of regions (see module docstring)
    "confirm_iou": 0.1,
    "stats_period_s": 2.0,
    # scale-out: a gained robot is served after this grace period — or after twice the slowest recent
    # frame of this detector, if longer (the previous owner may still be finishing one)
    "handover_s": 1.0,
    "backlog_s": 6.0,  # scale-out: seconds of frames kept per camera of robots this detector does not own
    "jpeg_quality": 90,  # when a png/raw frame is sent on as JPEG in a report
}


def rendezvous_owner(robot_id: str, detectors: Sequence[str]) -> str | None:
    """Highest-random-weight owner of ``robot_id`` among ``detectors`` (deterministic on every host)."""
    best, best_w = None, b""
    for d in sorted(detectors):
        w = hashlib.blake2b(f"{d}\x00{robot_id}".encode(), digest_size=8).digest()
        if best is None or w > best_w:
            best, best_w = d, w
    return best


def assign(robots: Sequence[str], detectors: Sequence[str]) -> dict[str, list[str]]:
    """Detector id → robots it serves under rendezvous hashing."""
    out: dict[str, list[str]] = {d: [] for d in detectors}
    for r in robots:
        o = rendezvous_owner(r, detectors)
        if o is not None:
            out[o].append(r)
    return out


def boxes_confirm(a: tuple[int, int, int, int], b: tuple[int, int, int, int], iou: float) -> bool:
    """Two boxes show the same change: IoU ≥ ``iou`` or the overlap covers half of the smaller box."""
    ix = max(0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    if inter <= 0:
        return False
    aa = (a[2] - a[0]) * (a[3] - a[1])
    ab = (b[2] - b[0]) * (b[3] - b[1])
    return inter / (aa + ab - inter) >= iou or inter >= 0.5 * min(aa, ab)


@dataclass
class _Item:
    frame: Any  # fleet.messages.Frame
    raw: bytes  # payload as received
    recv_ns: int
    sent_ns: int | None  # publisher's wall-clock stamp (attachment), for latency


@dataclass
class _Camera:
    robot_id: str
    conf: CameraConf
    mailbox: deque = field(default_factory=lambda: deque(maxlen=1))
    handover: deque = field(default_factory=deque)
    backlog: deque = field(default_factory=deque)


@dataclass
class _RobotStats:
    frames: int = 0
    reports: int = 0
    drops: int = 0
    errors: int = 0
    cannot_compare: int = 0
    latencies: deque = field(default_factory=lambda: deque(maxlen=200))
    done_times: deque = field(default_factory=lambda: deque(maxlen=200))


class DetectorService:
    """The service's state; ``run`` drives it until the stop event (see the module docstring)."""

    def __init__(self, conf: FleetConfig, detector_id: str, robots: Sequence[str] | None = None,
                 service_conf: dict[str, Any] | None = None,
                 pipeline_factory: Callable[[], Any] | None = None) -> None:
        from fleet import keys

        keys.check_chunk(detector_id, "detector id")
        self.conf = conf
        self.id = detector_id
        self.sc = merge_conf(default_conf, service_conf, "detect-service")
        pinned = list(robots or conf.detector.robots)
        for r in pinned:
            conf.robot(r)  # unknown robot → ConfigError naming it
        self.static = bool(pinned)
        self.candidates = pinned if self.static else [r.robot_id for r in conf.robots]
        self.cams: dict[tuple[str, str], _Camera] = {}
        for rid in self.candidates:
            for c in conf.robot(rid).cameras:
                cam = _Camera(rid, c)
                cam.backlog = deque(maxlen=max(4, int(np.ceil(c.rate_hz * float(self.sc["backlog_s"])))))
                self.cams[(rid, c.name)] = cam
        self.poses: dict[str, deque] = {r: deque(maxlen=int(self.sc["pose_buffer_max"])) for r in self.candidates}
        self.stats: dict[str, _RobotStats] = {r: _RobotStats() for r in self.candidates}
        self.cv = threading.Condition()
        self.owned: set[str] = set(self.candidates) if self.static else set()
        self.pending: dict[str, float] = {}  # robot → monotonic time it becomes owned
        self.members: set[str] = {detector_id}
        # (seq, stamp) of recently reported frames per camera: seq alone repeats when an agent restarts
        self.reported: dict[tuple[str, str], deque] = {k: deque(maxlen=256) for k in self.cams}
        self.pipeline_factory = pipeline_factory or self._default_pipeline
        self.deltas: dict[tuple[str, str], float] = {}  # (robot_id, camera) -> Δ in use
        self._reasons: dict[str, int] = {}
        self._publishers: dict[tuple[str, str], Any] = {}
        self._pub_lock = threading.Lock()
        self._camera_delta: dict[str, float] = {}  # calibration file -> Δ, read once at start
        for cam in self.cams.values():
            path = cam.conf.calibration
            if path and path not in self._camera_delta:
                from detector.calibrate import CalibrationError, load_calibration

                try:
                    self._camera_delta[path] = float(load_calibration(conf.path(path)).delta)
                except CalibrationError as e:  # a bad file is a start-up error, not one failure per frame
                    raise ConfigError(f"robot {cam.robot_id!r} camera {cam.conf.name!r}: {e}") from e
        self.session: Any = None
        self.stop_event: Any = threading.Event()
        self._frame_s: deque = deque(maxlen=20)  # recent per-frame processing times (hand-over grace)
        self._ref_images: OrderedDict[str, np.ndarray] = OrderedDict()
        self._ref_lock = threading.Lock()

    # -- helpers
    def _default_pipeline(self) -> Any:
        from store.serve import build_pipeline

        return build_pipeline(self.conf)

    def _note(self, robot_id: str | None, reason: str, counter: str = "errors") -> None:
        """Count a problem and log it (first time per reason at WARNING, then every 100th)."""
        if robot_id in self.stats:
            st = self.stats[robot_id]
            setattr(st, counter, getattr(st, counter) + 1)
        key = reason_class(reason)[:120]  # numbers (seq, stamps, counts) out: one key per kind of problem
        if key not in self._reasons and len(self._reasons) >= 1024:
            self._reasons.clear()  # bounded: at worst a reason is logged at WARNING once more
        n = self._reasons[key] = self._reasons.get(key, 0) + 1
        if n == 1 or n % 100 == 0:
            log.warning("%s: %s (%d× so far)", self.id, reason, n)

    # -- membership / ownership
    def on_member(self, sample: Any) -> None:
        import zenoh

        key = str(sample.key_expr)
        parts = key.split("/")
        if len(parts) < 2:
            return
        did = parts[-2]
        with self.cv:
            if sample.kind == zenoh.SampleKind.PUT:
                self.members.add(did)
            elif did != self.id:
                self.members.discard(did)
            self._reassign()

    def _reassign(self) -> None:
        """Recompute ownership from the membership (called with ``self.cv`` held)."""
        if self.static:
            return
        mine = {r for r in self.candidates if rendezvous_owner(r, sorted(self.members)) == self.id}
        lost = self.owned - mine
        for r in lost:
            self.owned.discard(r)
            for (rid, _), cam in self.cams.items():
                if rid == r:  # the live frame waiting is finished here, like held hand-over frames: the
                    # new owner may have joined after it was published (a restarted detector) and never
                    # received it; if it holds it too, its grace + "already reported" check skips it.
                    cam.handover.extend(cam.mailbox)
                    cam.mailbox.clear()
        for r in list(self.pending):
            if r not in mine:
                del self.pending[r]
        grace = min(max(float(self.sc["handover_s"]), 2.0 * max(self._frame_s, default=0.0)),
                    0.5 * float(self.sc["backlog_s"]))  # never longer than the backlog can bridge
        due = time.monotonic() + grace
        for r in mine - self.owned:
            self.pending.setdefault(r, due)
        if lost:
            log.info("%s: hands over %s (members %s)", self.id, sorted(lost), sorted(self.members))

    def _activate_due(self) -> None:
        now = time.monotonic()
        with self.cv:
            for r, t in list(self.pending.items()):
                if t > now:
                    continue
                del self.pending[r]
                self.owned.add(r)
                n = 0
                for (rid, cname), cam in self.cams.items():
                    if rid != r:
                        continue
                    done = set(self.reported[(rid, cname)])
                    for it in cam.backlog:
                        if (it.frame.seq, it.frame.stamp) not in done:
                            cam.handover.append(it)
                            n += 1
                    cam.backlog.clear()
                log.info("%s: now serves %s (%d held frames to report)", self.id, r, n)
                self.cv.notify_all()

    # -- bus callbacks (Zenoh threads: decode, file, return)
    def on_image(self, sample: Any) -> None:
        from fleet import keys, messages

        try:
            info = keys.parse(str(sample.key_expr))
        except ValueError:
            self._note(None, f"image on an unexpected key {sample.key_expr}")
            return
        raw = sample.payload.to_bytes()
        try:
            frame = messages.decode(raw, messages.Frame)
        except messages.MessageError as e:
            self._note(info.robot_id, f"malformed frame from {info.robot_id}/{info.camera}: {e}")
            return
        if frame.robot_id != info.robot_id or frame.camera != info.camera:
            self._note(info.robot_id, f"frame of {frame.robot_id}/{frame.camera} published on "
                                      f"{info.robot_id}/{info.camera}'s key")
            return
        cam = self.cams.get((frame.robot_id, frame.camera))
        if cam is None:
            self._note(info.robot_id, f"frame from camera {frame.camera!r} not in fleet.toml for {frame.robot_id}")
            return
        att = messages.read_attachment(sample.attachment.to_bytes() if sample.attachment is not None else None)
        item = _Item(frame, raw, time.time_ns(), att.stamp_ns if att else None)
        with self.cv:
            if frame.robot_id in self.owned:
                self.stats[frame.robot_id].frames += 1
                if len(cam.mailbox) == cam.mailbox.maxlen:
                    self.stats[frame.robot_id].drops += 1
                cam.mailbox.append(item)
                self.cv.notify_all()
            else:
                cam.backlog.append(item)

    def on_pose(self, sample: Any) -> None:
        from fleet import keys, messages
        from fleet.geometry import StampedPose

        try:
            rid = keys.parse(str(sample.key_expr)).robot_id
        except ValueError:
            return
        try:
            msg = messages.decode(sample.payload.to_bytes(), messages.PoseMsg)
        except messages.MessageError as e:
            self._note(rid, f"malformed pose from {rid}: {e}")
            return
        if msg.robot_id != rid or rid not in self.poses:
            self._note(rid, f"pose of {msg.robot_id!r} published on {rid}'s key")
            return
        q = np.asarray(msg.pose.orientation, dtype=np.float64)
        if not (np.isfinite(q).all() and np.isfinite(msg.pose.position).all() and np.linalg.norm(q) > 1e-9):
            self._note(rid, f"invalid pose from {rid}: non-finite value or zero quaternion")
            return
        with self.cv:
            buf = self.poses[rid]
            if buf and msg.stamp <= buf[-1].stamp:
                if msg.stamp < buf[-1].stamp - 5.0:  # the robot's clock jumped back (restart, replay loop)
                    buf.clear()
                else:
                    return  # duplicate or out of order: keep the buffer sorted
            buf.append(StampedPose(msg.stamp, msg.pose))
            self.cv.notify_all()

    def on_report(self, sample: Any) -> None:
        """Follow every detector's reports: which frames were reported (for hand-over)."""
        from fleet import messages

        try:
            rep = messages.decode(sample.payload.to_bytes(), messages.AnomalyReport)
        except messages.MessageError:
            return
        key = (rep.robot_id, rep.camera)
        if key in self.reported:
            with self.cv:
                self.reported[key].append((rep.seq, rep.stamp))

    # -- the work
    def _next(self) -> tuple[_Camera, _Item] | None:
        """The next frame to process (held hand-over frames first), or None on stop."""
        with self.cv:
            while not self.stop_event.is_set():
                best = None
                for cam in self.cams.values():
                    owned = cam.robot_id in self.owned
                    if not owned and not cam.handover:
                        continue
                    q = cam.handover or cam.mailbox
                    if q and (best is None or q[0].recv_ns < best[1][0].recv_ns):
                        best = (cam, q)
                if best is not None:
                    cam, q = best
                    item = q.popleft()
                    if q is cam.handover:  # a hand-over frame counts as received now…
                        if (item.frame.seq, item.frame.stamp) in self.reported[(cam.robot_id, cam.conf.name)]:
                            continue  # …unless the previous owner's report arrived meanwhile
                        self.stats[cam.robot_id].frames += 1
                    return cam, item
                self.cv.wait(0.1)
        return None

    def _camera_pose(self, cam: _Camera, stamp: float, wait: bool = True) -> tuple[Any, str]:
        """Camera pose at ``stamp`` (see module docstring); ``wait=False`` never blocks (None if not yet)."""
        from fleet.geometry import interpolate

        deadline = time.monotonic() + (float(self.sc["pose_wait_s"]) if wait else 0.0)
        ahead = float(self.sc["max_extrapolate_s"])
        with self.cv:
            buf = self.poses[cam.robot_id]
            if len(buf) >= 2 and 0 < stamp - buf[-1].stamp <= ahead:
                a, b = buf[-2], buf[-1]
                return _extrapolate(a, b, stamp).compose(cam.conf.extrinsics), ""
            while (not buf or buf[-1].stamp < stamp) and not self.stop_event.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self.cv.wait(left)
            snapshot = list(buf)
        if not snapshot:
            return None, f"no pose received yet from {cam.robot_id}"
        if stamp < snapshot[0].stamp:
            return None, f"frame stamp {stamp:.3f} is older than the pose history (from {snapshot[0].stamp:.3f})"
        if stamp > snapshot[-1].stamp:
            return None, f"no pose at or after the frame stamp {stamp:.3f} (newest {snapshot[-1].stamp:.3f})"
        base = interpolate(snapshot, stamp, max_gap=float(self.sc["max_pose_gap_s"]))
        if base is None:
            return None, f"pose gap longer than {self.sc['max_pose_gap_s']} s around the frame stamp"
        return base.compose(cam.conf.extrinsics), ""

    def _delta(self, cam: _Camera, store_delta: float | None, pipeline: Any) -> tuple[float | None, str]:
        d = self.conf.detector.delta
        if isinstance(d, float):
            return d, ""
        if d == "store" and store_delta is not None:
            return float(store_delta), ""
        if cam.conf.calibration:
            return self._camera_delta[cam.conf.calibration], ""
        if d == "config":
            return None, f"detector.delta = 'config' but camera {cam.conf.name!r} has no calibration file"
        from detector.calibrate import default_delta

        return default_delta(pipeline.backend), ""

    def _reference_image(self, kf: Any) -> np.ndarray | None:
        """Decoded reference JPEG; consecutive frames share references, so the last few are kept."""
        import cv2

        with self._ref_lock:
            img = self._ref_images.get(kf.keyframe_id)
            if img is not None:
                self._ref_images.move_to_end(kf.keyframe_id)
                return img
        img = cv2.imdecode(np.frombuffer(kf.jpeg, np.uint8), cv2.IMREAD_COLOR)
        if img is not None:
            with self._ref_lock:
                self._ref_images[kf.keyframe_id] = img
                while len(self._ref_images) > 16:
                    self._ref_images.popitem(last=False)
        return img

    def _decode_image(self, frame: Any) -> np.ndarray | None:
        import cv2

        if frame.encoding == "raw":
            if len(frame.data) != frame.width * frame.height * 3:
                return None
            return np.frombuffer(frame.data, np.uint8).reshape(frame.height, frame.width, 3)
        return cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)

    def _ask_store(self, q: Any) -> tuple[Any, str]:
        """Send a reference query; the replies are read by ``_store_reply`` (work can happen meanwhile)."""
        from fleet import keys, messages

        try:
            return self.session.get(keys.store_reference(self.conf.site), payload=messages.encode(q),
                                    timeout=float(self.sc["store_timeout_s"])), ""
        except Exception as e:  # noqa: BLE001 - the bus failing on one query must not stop the service
            return None, f"store query failed: {type(e).__name__}: {e}"

    def _store_reply(self, replies: Any) -> tuple[Any, str]:
        from fleet import messages

        try:
            for rep in replies:
                if rep.ok is not None:
                    try:
                        return messages.decode(rep.ok.payload.to_bytes(), messages.ReferenceReply), ""
                    except messages.MessageError as e:
                        return None, f"store reply does not decode: {e}"
                err = rep.err.payload.to_bytes().decode(errors="replace") if rep.err is not None else "?"
                return None, f"store error: {err}"
        except Exception as e:  # noqa: BLE001 - the bus failing on one query must not stop the service
            return None, f"store query failed: {type(e).__name__}: {e}"
        return None, f"the store did not answer within {self.sc['store_timeout_s']} s"

    def process(self, cam: _Camera, item: _Item, pipeline: Any) -> Any:
        """One frame → one ``AnomalyReport`` (published by the caller)."""
        import cv2

        from detector.report import cannot_compare
        from fleet import messages

        frame = item.frame
        intr = cam.conf.intrinsics
        common: dict[str, Any] = dict(robot_id=frame.robot_id, camera=frame.camera, stamp=frame.stamp,
                                      seq=frame.seq, detector_id=self.id, intrinsics=intr)
        backend = pipeline.backend.name

        def fail(reason: str, **kw: Any) -> Any:
            self._note(frame.robot_id, f"{frame.robot_id}/{frame.camera}#{frame.seq}: {reason}", "cannot_compare")
            return messages.AnomalyReport(report=cannot_compare(reason, backend=backend,
                                                                image_size=(frame.width, frame.height)),
                                          **common, **kw)

        img = self._decode_image(frame)
        if img is None or img.size == 0:
            return fail(f"corrupt image: the {frame.encoding} data does not decode")
        if (frame.width, frame.height) != (img.shape[1], img.shape[0]):
            return fail(f"frame says {frame.width}×{frame.height} but the image is {img.shape[1]}×{img.shape[0]}")

        def ask(p: Any) -> tuple[Any, str]:
            return self._ask_store(messages.ReferenceQuery(
                frame.robot_id, frame.camera, p, top_k=max(1, self.conf.store.top_k),
                max_distance=self.conf.detector.max_distance, max_angle_deg=self.conf.detector.max_angle_deg,
                backend=backend))

        # Overlap the waits with the vision work: when the pose is known already, the store query flies
        # while the query's features are extracted; otherwise extraction (which needs no pose) goes first
        # and the bracketing pose (≤ 1/pose_rate later) has usually arrived by the time it is needed.
        t0 = time.perf_counter()
        pose, why = self._camera_pose(cam, frame.stamp, wait=False)
        pending, qwhy = ask(pose) if pose is not None else (None, "")
        t1 = time.perf_counter()
        qf = pipeline.extract(img)
        t_extract = (time.perf_counter() - t1) * 1e3
        if pose is None:
            pose, why = self._camera_pose(cam, frame.stamp)
            if pose is None:
                return fail(why)
            pending, qwhy = ask(pose)
        t_wait = time.perf_counter()
        reply, why = self._store_reply(pending) if pending is not None else (None, qwhy)
        t_store = (time.perf_counter() - t_wait) * 1e3  # time still spent waiting for the store after extraction
        if reply is None:
            return fail(why, camera_pose=pose)
        if not reply.candidates:
            return fail(reply.reason or "no reference keyframe near this pose", camera_pose=pose)
        delta, why = self._delta(cam, reply.delta, pipeline)
        if delta is None:
            return fail(why, camera_pose=pose)
        with self.cv:
            self.deltas[(frame.robot_id, frame.camera)] = delta

        def compare(kf: Any) -> Any:
            ref = self._reference_image(kf)
            if ref is None:
                return cannot_compare(f"reference {kf.keyframe_id} does not decode", backend=backend)
            rf = kf.features if kf.features is not None and kf.features.backend == backend else pipeline.extract(ref)
            return pipeline.compare(ref, img, rf, qf, delta)

        best = reply.candidates[0]
        t2 = time.perf_counter()
        report = compare(best)
        t_compare = (time.perf_counter() - t2) * 1e3
        confirmed_by = ""
        if (self.sc["confirm"] and report.status == "ok" and report.regions and len(reply.candidates) >= 2):
            for other in reply.candidates[1:]:
                second = compare(other)
                if second.status != "ok":
                    continue
                keep = [r for r in report.regions
                        if any(boxes_confirm(r.bbox, s.bbox, float(self.sc["confirm_iou"])) for s in second.regions)]
                confirmed_by = other.keyframe_id
                report = _with(report, regions=keep)
                break
        t_confirm = (time.perf_counter() - t2) * 1e3 - t_compare
        timings = dict(report.timings_ms)
        # pipeline_ms: the vision work (query extraction + comparisons); the rest of latency is bus + sync
        timings.update(store_wait_ms=t_store, service_extract_ms=t_extract, compare_ms=t_compare,
                       confirm_ms=t_confirm, pipeline_ms=t_extract + t_compare + t_confirm,
                       service_ms=(time.perf_counter() - t0) * 1e3)
        report = _with(report, timings_ms=timings)
        has_regions = report.status == "ok" and bool(report.regions)
        query_jpeg = b""
        if has_regions:
            if frame.encoding == "jpeg":
                query_jpeg = bytes(frame.data)
            else:
                ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(self.sc["jpeg_quality"])])
                query_jpeg = buf.tobytes() if ok else b""
        if report.status != "ok":
            self._note(frame.robot_id, f"{frame.robot_id}/{frame.camera}#{frame.seq}: {report.reason}",
                       "cannot_compare")
        if confirmed_by:
            log.debug("%s#%d confirmed against %s", frame.robot_id, frame.seq, confirmed_by)
        return messages.AnomalyReport(report=report, camera_pose=pose, reference_id=best.keyframe_id,
                                      reference_pose=best.camera_pose, query_jpeg=query_jpeg,
                                      reference_jpeg=best.jpeg if has_regions else b"", **common)

    def publish(self, rep: Any, item: _Item) -> None:
        import zenoh

        from fleet import bus, keys, messages

        k = (rep.robot_id, rep.camera)
        with self._pub_lock:
            pub = self._publishers.get(k)
            if pub is None:
                pub = self._publishers[k] = self.session.declare_publisher(
                    keys.anomalies(self.conf.site, *k), encoding=zenoh.Encoding(bus.MSGPACK),
                    congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        start = item.sent_ns if item.sent_ns is not None else item.recv_ns
        rep.latency_ms = (time.time_ns() - start) / 1e6
        pub.put(zenoh.ZBytes(messages.encode(rep)), attachment=zenoh.ZBytes(messages.attachment(rep.seq, self.id)))
        st = self.stats[rep.robot_id]
        with self.cv:
            st.reports += 1
            st.latencies.append(rep.latency_ms)
            st.done_times.append(time.monotonic())
            self.reported[k].append((rep.seq, rep.stamp))

    def _worker(self, pipeline: Any) -> None:
        while True:
            nxt = self._next()
            if nxt is None:
                return
            cam, item = nxt
            t0 = time.perf_counter()
            try:
                rep = self.process(cam, item, pipeline)
            except Exception as e:  # noqa: BLE001 - one bad frame must never stop the service
                log.exception("%s: frame %s/%s#%s failed", self.id, cam.robot_id, cam.conf.name, item.frame.seq)
                self._note(cam.robot_id, f"pipeline failed: {type(e).__name__}: {e}")
                from detector.report import cannot_compare
                from fleet import messages

                f = item.frame
                rep = messages.AnomalyReport(f.robot_id, f.camera, f.stamp, f.seq, self.id,
                                             cannot_compare(f"pipeline failed: {type(e).__name__}: {e}"))
            try:
                self.publish(rep, item)
            except Exception:  # noqa: BLE001
                log.exception("%s: publishing a report failed", self.id)
            with self.cv:  # read under the lock by the hand-over grace in _reassign
                self._frame_s.append(time.perf_counter() - t0)

    def publish_stats(self) -> None:
        import zenoh

        from fleet import bus, keys, messages

        now = time.monotonic()
        with self.cv:
            owned = sorted(self.owned)
        for rid in owned:
            st = self.stats[rid]
            with self.cv:
                lat = np.asarray(st.latencies, dtype=np.float64)
                recent = [t for t in st.done_times if now - t <= 10.0]
                deltas = {c: d for (r, c), d in self.deltas.items() if r == rid}
            fps = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) >= 2 and recent[-1] > recent[0] else 0.0
            msg = messages.Stats(rid, self.id, time.time(), float(fps),
                                 float(np.percentile(lat, 50)) if len(lat) else 0.0,
                                 float(np.percentile(lat, 95)) if len(lat) else 0.0,
                                 st.frames, st.reports, st.drops, st.errors, st.cannot_compare, deltas)
            self.session.put(keys.stats(self.conf.site, rid), zenoh.ZBytes(messages.encode(msg)),
                             encoding=zenoh.Encoding(bus.MSGPACK))

    def wait_for_store(self) -> bool:
        """Block until the store answers (or ``store_wait_s`` / stop); frames meanwhile wait in mailboxes."""
        from fleet import keys

        deadline = time.monotonic() + float(self.sc["store_wait_s"])
        while not self.stop_event.is_set() and time.monotonic() < deadline:
            try:
                for rep in self.session.get(keys.store_calibration(self.conf.site), timeout=2.0):
                    if rep.ok is not None:
                        return True
            except Exception as e:  # noqa: BLE001
                log.debug("store not reachable yet: %s", e)
            self.stop_event.wait(0.2)
        if not self.stop_event.is_set():
            log.warning("%s: the store did not answer in %.0f s; frames will report cannot_compare until it does",
                        self.id, self.sc["store_wait_s"])
        return False

    def run(self, session: Any, stop_event: Any, ready_event: Any = None) -> None:
        """Subscribe, serve until ``stop_event``, then stop in order (work finished, token last)."""
        from fleet import keys

        self.session, self.stop_event = session, stop_event
        site = self.conf.site
        pipelines = [self.pipeline_factory() for _ in range(max(1, int(self.sc["workers"])))]
        subs = []
        for rid in self.candidates:
            subs.append(session.declare_subscriber(keys.pose(site, rid), self.on_pose))
            for c in self.conf.robot(rid).cameras:
                subs.append(session.declare_subscriber(keys.image(site, rid, c.name), self.on_image))
        token = member_sub = None
        if not self.static:
            subs.append(session.declare_subscriber(keys.all_anomalies(site), self.on_report))
        self.wait_for_store()
        if not self.static:  # a pinned detector is not in the shared pool: it announces nothing
            token = session.liveliness().declare_token(keys.detector_alive(site, self.id))
            with self.cv:
                self._reassign()
            member_sub = session.liveliness().declare_subscriber(keys.all_detectors_alive(site), self.on_member,
                                                                 history=True)
        workers = [threading.Thread(target=self._worker, args=(p,), name=f"{self.id}-worker{i}", daemon=True)
                   for i, p in enumerate(pipelines)]
        for w in workers:
            w.start()
        log.info("detector %s up: %s robots %s, backend %s", self.id, "pinned" if self.static else "shared",
                 self.candidates, pipelines[0].backend.name)
        if ready_event is not None:
            ready_event.set()
        next_stats = time.monotonic() + float(self.sc["stats_period_s"])
        try:
            while not stop_event.wait(0.05):
                self._activate_due()
                if time.monotonic() >= next_stats:
                    next_stats += float(self.sc["stats_period_s"])
                    try:
                        self.publish_stats()
                    except Exception:  # noqa: BLE001
                        log.exception("publishing stats failed")
        finally:
            with self.cv:
                self.cv.notify_all()
            for w in workers:
                w.join(30.0)
            try:
                self.publish_stats()  # final counts (drops included) before leaving
            except Exception:  # noqa: BLE001
                log.exception("publishing final stats failed")
            for s in subs:
                s.undeclare()
            if member_sub is not None:
                member_sub.undeclare()
            for p in self._publishers.values():
                p.undeclare()
            if token is not None:
                token.undeclare()  # last: the others take over only after our final reports are out
            log.info("detector %s stopped: %s", self.id,
                     {r: (s.frames, s.reports, s.drops, s.errors) for r, s in self.stats.items()})


def _extrapolate(a: Any, b: Any, stamp: float) -> Any:
    """Constant-velocity continuation of the poses ``a`` → ``b`` (stamped) to ``stamp`` > ``b.stamp``."""
    from fleet.geometry import Pose

    dt = b.stamp - a.stamp
    if dt <= 0:
        return b.pose
    s = (stamp - b.stamp) / dt
    pos = b.pose.t + s * (b.pose.t - a.pose.t)
    step = (b.pose.rotation * a.pose.rotation.inv()).as_rotvec()
    from scipy.spatial.transform import Rotation

    return Pose.from_rt(Rotation.from_rotvec(s * step) * b.pose.rotation, pos)


def _with(report: Any, **changes: Any) -> Any:
    import msgspec

    return msgspec.structs.replace(report, **changes)


def main(conf: FleetConfig, detector_id: str = "d1", robots: Sequence[str] | None = None, stop_event: Any = None,
         *, service_conf: dict[str, Any] | None = None, pipeline_factory: Callable[[], Any] | None = None,
         session: Any = None, ready_event: Any = None) -> int:
    """Run the detector service until ``stop_event`` (importable entry point; the CLI calls it)."""
    from store.serve import open_service_session

    svc = DetectorService(conf, detector_id, robots, service_conf, pipeline_factory)
    stop_event = stop_event or threading.Event()
    if session is not None:
        svc.run(session, stop_event, ready_event)
        return 0
    with open_service_session(conf) as s:
        svc.run(s, stop_event, ready_event)
    return 0


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="fleet.toml", help="fleet.toml (default: %(default)s)")
    parser.add_argument("--id", default="d1", help="this detector's id (unique on the bus; default: %(default)s)")
    parser.add_argument("--robots", default="",
                        help="comma-separated robot ids to serve (default: detector.robots, else share all "
                             "robots with the other live detectors)")


def run(args: argparse.Namespace) -> int:
    from fleet import config
    from fleet.procs import stop_on_signals

    conf = config.load(args.config)
    robots = [r.strip() for r in args.robots.split(",") if r.strip()]
    if args.robots and not robots:
        raise ConfigError(f"--robots {args.robots!r} names no robot")
    with stop_on_signals() as stop:
        return main(conf, args.id, robots or None, stop)
