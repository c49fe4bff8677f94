"""The detector on the bus (``fleetwatch detect-service``): frames and poses in, anomaly reports out.

One ``AnomalyReport`` is published per processed frame on ``keys.anomalies`` — ``ok`` with or without
regions, or ``cannot_compare`` with the reason — so the monitor always knows why. ``Stats`` per robot go
out every ``stats_period_s``. The service is four parts, each doing one thing, wired here:

- ``detector.ownership``: which robots this detector serves (pinned, or rendezvous hashing over the live
  detectors' liveliness tokens), the per-camera mailboxes and the hand-over between detectors;
- ``detector.poses``: a pose buffer per robot, the camera pose at a frame's stamp (interpolated);
- ``detector.compare``: one frame → one report (store query, Δ, comparison, multi-reference confirmation);
- ``detector.publish``: reports and stats on the bus, and the counters behind them.

This module holds the bus callbacks (decode, check, hand to a part, return: they run on Zenoh's threads),
the worker threads, and the order of start and stop.

**Both cores.** With the default pipeline and ``[detector] workers = "auto"``, each worker thread hands
its frames' vision work to a comparison process of its own, one per usable core with one torch thread
(``detector.pool``): one detector process per host uses every core, and the reports are those of the
in-process pipeline. ``workers = 1`` keeps the work in this process. A worker that is idle matches the
next reference of another worker's frame meanwhile (``match_ahead``, ``detector.compare.Spares``), so the
confirmation of that frame needs no matching of its own.

**Overload.** Each camera has a 1-slot mailbox: a new frame replaces an unprocessed one (newest wins),
the replaced frame is counted in ``drops``; memory is bounded by cameras × (1 + ``backlog_s`` × rate)
frames plus a ``pose_buffer_max`` pose deque per robot.

**Scale-out, and the guarantee.** When membership changes one step at a time, the bus is healthy and the
grace exceeds the previous owner's per-frame time: every frame gets exactly one report — no duplicate
(the old owner has stopped and its last reports have arrived before the new owner starts) and no missing
report (the new owner held the frames published meanwhile) — provided the hand-over window is shorter
than ``backlog_s``. Frames published while no detector is alive are not reported; a frame replaced in a
mailbox under overload is counted as a drop, never silently lost. A detector killed with SIGKILL leaves
the membership when the router sees its connection close (immediately on one host; after the Zenoh
lease across a network). The hand-over rules are in ``detector.ownership``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from detector.compare import FrameComparison, PipelineLike, StoreClient
from detector.ownership import Camera, Item, Ownership, assign, rendezvous_owner
from detector.poses import PoseBuffer
from detector.publish import ReportPublisher, RobotStats, ServiceStats
from fleet import bus, keys, messages, origin
from fleet.conf import ConfigError, check_number, merge_conf
from fleet.config import FleetConfig
from fleet.events import Event

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

__all__ = ["DetectorService", "assign", "default_conf", "main", "rendezvous_owner"]

default_conf: dict[str, Any] = {
    # comparison workers, each with its own pipeline; None = fleet.toml's [detector] workers ("auto": one per
    # core; 1 with a given pipeline_factory). With the default pipeline, > 1 are processes of one torch thread
    # each (detector.pool); 1 runs in this process with the backend's own threads; a given factory's are threads
    "workers": None,
    "pose_buffer_max": 600,  # poses kept per robot (30 s at 20 Hz)
    "max_pose_gap_s": 0.5,  # no interpolation across a gap longer than this
    "pose_wait_s": 0.5,  # a frame newer than the newest pose waits this long for the pose to arrive
    # …unless the newest pose is at most this much older than the frame: then the last two poses are
    # extrapolated at constant velocity (≤ 1 cm at 0.5 m/s — nothing for reference selection) instead of
    # stalling the frame until the next pose arrives; 0 = always wait for a bracketing pose
    "max_extrapolate_s": 0.06,
    "store_timeout_s": 5.0,  # per reference query
    "store_wait_s": 60.0,  # at start, wait this long for the store before processing frames
    "confirm": True,  # multi-reference confirmation of regions (see detector.compare)
    "confirm_iou": 0.1,
    # the confirmation's second comparisons match the strongest this many keypoints of each side (0: all):
    # they ask whether the first one's regions hold in another view, which fewer points register well enough
    "confirm_keypoints": 256,
    # the next reference matched ahead on an idle worker process (detector.compare.Spares); None = fleet.toml's
    # [detector] match_ahead
    "match_ahead": None,
    "stats_period_s": 2.0,
    # scale-out: a gained robot is served after this grace period — or after twice the slowest recent
    # frame of this detector, if longer (the previous owner may still be finishing one)
    "handover_s": 1.0,
    "backlog_s": 6.0,  # scale-out: seconds of frames kept per camera of robots this detector does not own
    "jpeg_quality": 90,  # when a png/raw frame is sent on as JPEG in a report
}


def _default_pipeline(conf: FleetConfig) -> PipelineLike:
    from detector.factory import build_pipeline

    return build_pipeline(conf)


class DetectorService:
    """The service's parts and its bus callbacks; ``run`` drives it until the stop event."""

    def __init__(self, conf: FleetConfig, detector_id: str, robots: Sequence[str] | None = None,
                 service_conf: dict[str, Any] | None = None,
                 pipeline_factory: Callable[[], PipelineLike] | None = None) -> None:
        keys.check_chunk(detector_id, "detector id")
        self.conf = conf
        self.id = detector_id
        self.sc = merge_conf(default_conf, service_conf, "detect-service")
        check_number("detect-service.confirm_keypoints", self.sc["confirm_keypoints"], integer=True, minimum=0)
        pinned = list(robots or conf.detector.robots)
        for r in pinned:
            conf.robot(r)  # unknown robot → ConfigError naming it
        self.candidates = pinned or [r.robot_id for r in conf.robots]
        self.pipeline_factory = pipeline_factory or (lambda: _default_pipeline(conf))
        self.processes = pipeline_factory is None  # the default pipeline can be rebuilt in a worker process
        from detector.pool import resolve_workers

        w = self.sc["workers"]
        if w is None:  # a given factory (tests, benchmarks) keeps one worker unless told otherwise
            w = conf.detector.workers if self.processes else 1
        self.n_workers = resolve_workers(w)
        self.stop_event: Event = threading.Event()
        self.counters = ServiceStats(detector_id, self.candidates)
        cams = {(rid, c.name): Camera(rid, c) for rid in self.candidates for c in conf.robot(rid).cameras}
        self.ownership = Ownership(detector_id, cams, pinned=bool(pinned), stats=self.counters,
                                   handover_s=float(self.sc["handover_s"]), backlog_s=float(self.sc["backlog_s"]))
        self.poses = PoseBuffer(self.candidates, int(self.sc["pose_buffer_max"]),
                                max_gap_s=float(self.sc["max_pose_gap_s"]), wait_s=float(self.sc["pose_wait_s"]),
                                max_extrapolate_s=float(self.sc["max_extrapolate_s"]))
        self.camera_delta = self._read_calibrations()
        self.comparison: FrameComparison | None = None  # built in ``run``: it needs the session
        self.publisher: ReportPublisher | None = None

    @property
    def static(self) -> bool:
        """Pinned to robots: out of the shared pool (announces nothing, follows no membership)."""
        return self.ownership.pinned

    @property
    def stats(self) -> dict[str, RobotStats]:
        return self.counters.robots

    @property
    def cams(self) -> dict[tuple[str, str], Camera]:
        return self.ownership.cams

    def _read_calibrations(self) -> dict[str, float]:
        """Calibration file → Δ, read once: a bad file is a start-up error, not one failure per frame."""
        out: dict[str, float] = {}
        for cam in self.cams.values():
            path = cam.conf.calibration
            if path and path not in out:
                from detector.calibrate import CalibrationError, load_calibration

                try:
                    out[path] = float(load_calibration(self.conf.path(path)).delta)
                except CalibrationError as e:
                    raise ConfigError(f"robot {cam.robot_id!r} camera {cam.conf.name!r}: {e}") from e
        return out

    # -- bus callbacks (Zenoh threads: decode, check, hand over, return)
    def on_image(self, sample: zenoh.Sample) -> None:
        note = self.counters.note
        try:
            info = keys.parse(str(sample.key_expr))
        except ValueError:
            note(None, f"image on an unexpected key {sample.key_expr}")
            return
        try:
            frame = messages.decode(sample.payload.to_bytes(), messages.Frame)
        except messages.MessageError as e:
            note(info.robot_id, f"malformed frame from {info.robot_id}/{info.camera}: {e}")
            return
        if frame.robot_id != info.robot_id or frame.camera != info.camera:
            note(info.robot_id, f"frame of {frame.robot_id}/{frame.camera} published on "
                                f"{info.robot_id}/{info.camera}'s key")
            return
        cam = self.cams.get((frame.robot_id, frame.camera))
        if cam is None:
            note(info.robot_id, f"frame from camera {frame.camera!r} not in fleet.toml for {frame.robot_id}")
            return
        att = messages.read_attachment(sample.attachment.to_bytes() if sample.attachment is not None else None)
        self.ownership.file(cam, Item(frame, time.time_ns(), att.stamp_ns if att else None))

    def on_pose(self, sample: zenoh.Sample) -> None:
        try:
            rid = keys.parse(str(sample.key_expr)).robot_id
        except ValueError:
            return
        try:
            msg = messages.decode(sample.payload.to_bytes(), messages.PoseMsg)
        except messages.MessageError as e:
            self.counters.note(rid, f"malformed pose from {rid}: {e}")
            return
        if msg.robot_id != rid or rid not in self.poses:
            self.counters.note(rid, f"pose of {msg.robot_id!r} published on {rid}'s key")
            return
        problem = self.poses.add(rid, msg.stamp, msg.pose)
        if problem:
            self.counters.note(rid, problem)

    def on_report(self, sample: zenoh.Sample) -> None:
        """Follow every detector's reports: which frames were reported (for hand-over)."""
        try:
            rep = messages.decode(sample.payload.to_bytes(), messages.AnomalyReport)
        except messages.MessageError:
            return
        try:  # a report filed under another robot's key must not mark that robot's frames reported
            origin.check(str(sample.key_expr), rep)
        except messages.MessageError as e:
            self.counters.note(None, f"report ignored for hand-over: {e}")
            return
        self.ownership.mark_reported(rep.robot_id, rep.camera, rep.seq, rep.stamp)

    def on_member(self, sample: zenoh.Sample) -> None:
        import zenoh

        parts = str(sample.key_expr).split("/")
        if len(parts) >= 2:
            self.ownership.member(parts[-2], sample.kind == zenoh.SampleKind.PUT)

    # -- the work
    def _worker(self, pipeline: PipelineLike, comparison: FrameComparison, publisher: ReportPublisher) -> None:
        while True:
            nxt = self.ownership.next(self.stop_event)
            if nxt is None:
                return
            cam, item = nxt
            t0 = time.perf_counter()
            spares = comparison.spares
            if spares is not None:
                spares.working(pipeline, True)
            try:
                rep = comparison.process(cam, item, pipeline)
            except Exception as e:  # noqa: BLE001 - one bad frame must never stop the service
                log.exception("%s: frame %s/%s#%s failed", self.id, cam.robot_id, cam.conf.name, item.frame.seq)
                reason = f"pipeline failed: {type(e).__name__}: {e}"
                self.counters.note(cam.robot_id, reason)
                rep = comparison.failed(item, reason)
            finally:
                if spares is not None:
                    spares.working(pipeline, False)
            try:
                publisher.report(rep, item.start_ns)
                self.ownership.mark_reported(rep.robot_id, rep.camera, rep.seq, rep.stamp)
            except Exception:  # noqa: BLE001
                log.exception("%s: publishing a report failed", self.id)
            self.ownership.frame_done(time.perf_counter() - t0)

    def _pipelines(self) -> list[PipelineLike]:
        """One pipeline per worker: processes (``detector.pool``) for the default pipeline when there is more
        than one worker, else built here."""
        if self.processes and self.n_workers > 1:
            from detector.pool import start_pool

            log.info("%s: starting %d comparison worker processes (one torch thread each)", self.id, self.n_workers)
            return list(start_pool(self.conf, self.n_workers, f"{self.id}-worker"))
        return [self.pipeline_factory() for _ in range(self.n_workers)]

    def publish_stats(self) -> None:
        if self.publisher is not None:
            self.publisher.stats_of(self.ownership.owned_robots())

    def run(self, session: zenoh.Session, stop_event: Event, ready_event: Event | None = None) -> None:
        """Subscribe, serve until ``stop_event``, then stop in order (work finished, token last)."""
        self.stop_event = stop_event
        site = self.conf.site
        store = StoreClient(session, site, float(self.sc["store_timeout_s"]))
        comparison = self.comparison = FrameComparison(self.conf, self.id, self.sc, self.poses, store,
                                                       self.counters, self.camera_delta, stop_event)
        publisher = self.publisher = ReportPublisher(session, site, self.id, self.counters)
        pipelines = self._pipelines()
        ahead = self.conf.detector.match_ahead if self.sc["match_ahead"] is None else bool(self.sc["match_ahead"])
        if ahead and self.processes and len(pipelines) > 1:
            from detector.compare import Spares

            comparison.spares = Spares(pipelines)
        subs = []
        for rid in self.candidates:
            subs.append(session.declare_subscriber(keys.pose(site, rid), self.on_pose))
            for c in self.conf.robot(rid).cameras:
                subs.append(session.declare_subscriber(keys.image(site, rid, c.name), self.on_image))
        token = member_sub = None
        if not self.static:
            subs.append(session.declare_subscriber(keys.all_anomalies(site), self.on_report))
        if not store.wait_ready(stop_event, float(self.sc["store_wait_s"])) and not stop_event.is_set():
            log.warning("%s: the store did not answer in %.0f s; frames will report cannot_compare until it does",
                        self.id, self.sc["store_wait_s"])
        if not self.static:  # a pinned detector is not in the shared pool: it announces nothing
            token = session.liveliness().declare_token(keys.detector_alive(site, self.id))
            self.ownership.join()
            member_sub = session.liveliness().declare_subscriber(keys.all_detectors_alive(site), self.on_member,
                                                                 history=True)
        workers = [threading.Thread(target=self._worker, args=(p, comparison, publisher), name=f"{self.id}-worker{i}",
                                    daemon=True)
                   for i, p in enumerate(pipelines)]
        for w in workers:
            w.start()
        log.info("detector %s up: %s robots %s, backend %s, %d worker%s", self.id,
                 "pinned" if self.static else "shared", self.candidates, pipelines[0].backend.name, len(pipelines),
                 " processes" if len(pipelines) > 1 and self.processes else "s" if len(pipelines) > 1 else "")
        if ready_event is not None:
            ready_event.set()
        next_stats = time.monotonic() + float(self.sc["stats_period_s"])
        try:
            while not stop_event.wait(0.05):
                self.ownership.activate_due()
                if time.monotonic() >= next_stats:
                    next_stats += float(self.sc["stats_period_s"])
                    try:
                        self.publish_stats()
                    except Exception:  # noqa: BLE001
                        log.exception("publishing stats failed")
        finally:
            self.ownership.wake()
            self.poses.wake()
            for w in workers:
                w.join(30.0)
            if comparison.spares is not None:
                comparison.spares.close()  # a matching ahead still in flight ends before its worker closes
            for p in pipelines:
                close = getattr(p, "close", None)
                if close is not None:
                    try:
                        close()
                    except Exception:  # noqa: BLE001 - shutting down: keep closing the rest
                        log.exception("closing a comparison worker failed")
            try:
                self.publish_stats()  # final counts (drops included) before leaving
            except Exception:  # noqa: BLE001
                log.exception("publishing final stats failed")
            for s in subs:
                s.undeclare()
            if member_sub is not None:
                member_sub.undeclare()
            publisher.close()
            if token is not None:
                token.undeclare()  # last: the others take over only after our final reports are out
            log.info("detector %s stopped: %s", self.id, self.counters.summary())


def main(conf: FleetConfig, detector_id: str = "d1", robots: Sequence[str] | None = None,
         stop_event: Event | None = None,
         *, service_conf: dict[str, Any] | None = None, pipeline_factory: Callable[[], PipelineLike] | None = None,
         session: zenoh.Session | None = None, connect: Sequence[str] | None = None,
         listen: Sequence[str] | None = None, ready_event: Event | None = None) -> int:
    """Run the detector service until ``stop_event`` (importable entry point; the CLI calls it).

    The configuration is checked first; then a given ``session`` is used as is (not closed), or the bus
    is joined (``bus.join`` with ``connect`` / ``listen``) and left at the end.
    """
    svc = DetectorService(conf, detector_id, robots, service_conf, pipeline_factory)
    stop_event = stop_event or threading.Event()
    with bus.joined(conf.bus, session, connect=connect, listen=listen) as s:
        svc.run(s, stop_event, ready_event)
    return 0
