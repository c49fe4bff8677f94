"""One frame → one ``AnomalyReport``: pose, references from the store, Δ, comparison, confirmation.

Per frame: the query's features are extracted first (they need no pose); the camera pose at the frame's
stamp comes from the pose buffer (``detector.poses``); the store is asked for the nearest admissible
references (``ReferenceQuery``); the pipeline compares the frame with the best one using the store's
calibrated Δ (or fleet.toml's). A frame that cannot be compared is a ``cannot_compare`` report with the
reason (no pose yet, corrupt JPEG, no reference near this pose, store silent): never a silent "no anomaly".

**Multi-reference confirmation.** When the best reference yields regions and the store returned ≥ 2
candidates, the frame is compared with the next candidate too. A region stands when a region of that
second comparison overlaps it (IoU ≥ ``confirm_iou`` or ≥ half of the smaller box) — confirmed — or when
the second comparison gives no reason to drop it; it is refuted only by positive evidence: the second
reference sees the place (the box centre lies in its overlap) *and* holds the box's content (at least
half of the query's keypoints in the box are static matches against it, of at least ``MIN_POINTS``). So a
"change" that only one reference disagrees with — a reference frame with motion blur, a person walking
through the clean run, an object the first view hid — is dropped, while a change that the second
comparison merely failed to propose or verify (a farther, more oblique view) stays: on the real dev set,
dropping every region the second comparison did not also report cost more recall than it bought
precision (BENCHMARKS.md). When the second comparison cannot be made at all, the first one's regions stand
(one reference is all there is). The extra comparison runs only for frames with regions, so change-free
frames cost one comparison; and it stops after matching when no region is one it could refute (in its
view and its content held: ``NeedsRegions``), the usual case for a real change, because its own regions
could then change nothing. Matching is most of what is left of it, and needs only the features: while the
frame is compared with its best reference, an idle worker matches it with the next one (``Spares``), and
the confirmation starts from those matches — the same report, a matching sooner. The second comparison asks
only whether the first one's regions hold in another view, so it matches the ``strongest`` 256 keypoints of
each side (``confirm_keypoints``; the first comparison all of them): a tenth less CPU per frame at the median,
F1 within 0.01 on the real dev set and the simulator, fewer false regions on both (BENCHMARKS.md).

**A reference that cannot be compared** (its keyframe unreadable, blurred, with too few matches or too little
overlap) gives way to the next candidate by pose, and the first that compares is the frame's reference
(``against_references``; ``fleetwatch eval`` does the same); only when none compares is the frame
``cannot_compare``, with the best candidate's reason.

**Changes the first reference could not see.** A comparison sets aside, as ``Report.unseen``, the changes
for which every test held but one: its reference's keypoints around them found no counterpart, so it
cannot tell a change there from a place it never saw (``detector.regions``, the context test). The next
reference by pose may have seen those surroundings; when its comparison reports a region that shows an
unseen change (the same overlap rule as confirming), that region is reported too — verified there by every
test. So a frame with unseen changes is compared with the next reference as well, in full where that one's
view reaches them; the published report carries no unseen changes (those that no second view told stay
untold). On the real dev set this found one object more, a cup on the floor whose first reference's
keypoints there matched none (BENCHMARKS.md, "A second view for what the first did not see").
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future
from typing import TYPE_CHECKING, Any, Protocol

import msgspec
import numpy as np

from detector.features import Backend, Matches
from detector.ownership import Camera, Item
from detector.poses import PoseBuffer
from detector.publish import ServiceStats
from fleet import images, keys, messages
from fleet.config import FleetConfig
from fleet.events import Event
from fleet.features import Features
from fleet.geometry import Pose, box_area, box_intersection, box_iou
from fleet.report import Region, Report, cannot_compare

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)


class PipelineLike(Protocol):
    """What the service needs of ``detector.pipeline.Pipeline`` (tests substitute their own)."""

    backend: Backend

    def extract(self, image: np.ndarray) -> Features: ...

    def compare(self, ref_image: np.ndarray, query_image: np.ndarray, ref_feats: Features | None,
                query_feats: Features | None, delta: float, eps: float | None = None) -> Report:
        """A pipeline whose ``wants_dense`` is true also takes ``ref_dense=`` (the store's dense map); one
        whose camera the store calibrated a method for takes ``method=`` (``ReferenceReply.method``)."""
        ...

    def compare_traced(self, ref_image: np.ndarray, query_image: np.ndarray, ref_feats: Features | None,
                       query_feats: Features | None, delta: float, eps: float | None = None
                       ) -> tuple[Report, Any]:
        """``compare`` and its trace (``query_matched``: the query keypoints statically matched; may be None);
        ``ref_dense=`` and ``method=`` as for ``compare``. The confirmation also passes ``regions_needed=``
        (``NeedsRegions``): a pipeline may stop before its regions when it says False, or ignore it (a full
        comparison gives the same verdict); and ``matches=`` when another worker matched that pair ahead
        (``Spares``): the backend's own matches of the two feature sets, to be used instead of matching."""
        ...


MIN_POINTS = 5  # query keypoints a box needs before the second reference's matches there are evidence


def content_present(regions: Sequence[Region], query_kp: np.ndarray, query_matched: np.ndarray) -> np.ndarray:
    """Per region: does the other reference hold the box's content? At least half of the query's keypoints
    in the box are static matches against it (an added object's points find no counterpart in a reference
    without it; a removed object's background finds none in a reference where the object hides it). A box
    with fewer than ``MIN_POINTS`` keypoints cannot tell and counts as held (refutable, as before)."""
    out = np.ones(len(regions), bool)
    if len(query_kp) == 0 or len(query_matched) != len(query_kp):
        return out
    x, y = query_kp[:, 0], query_kp[:, 1]
    for i, r in enumerate(regions):
        x0, y0, x1, y1 = r.bbox
        inside = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        n = int(inside.sum())
        if n >= MIN_POINTS:
            out[i] = 2 * int(query_matched[inside].sum()) >= n
    return out


def seen_by(regions: Sequence[Region], overlap: Sequence[tuple[int, int]] | None) -> np.ndarray:
    """Per region: does its box centre lie in ``overlap`` (another reference's overlap polygon, query px)?
    No polygon (fewer than 3 points): unknown, every region counts as seen."""
    seen = np.ones(len(regions), bool)
    if overlap is not None and len(overlap) >= 3:
        import cv2

        poly = np.asarray(overlap, np.float32).reshape(-1, 1, 2)
        for i, r in enumerate(regions):
            cx, cy = (r.bbox[0] + r.bbox[2]) / 2, (r.bbox[1] + r.bbox[3]) / 2
            seen[i] = cv2.pointPolygonTest(poly, (float(cx), float(cy)), False) >= 0
    return seen


class NeedsRegions:
    """For a second comparison: given its overlap polygon and the query's matched flags, can its regions
    still change the verdict? For a region it sees and whose content it holds (``confirmed``), and for an
    ``unseen`` change it sees (``shown_again``): every other region stands, and an unseen change it does not
    see stays unseen, whatever it proposes. When none is left, the comparison may stop before its regions
    (registration, change evidence, proposals: most of its cost) with the same outcome. A plain object, not a
    closure, so that it travels to a worker process (``detector.pool``)."""

    def __init__(self, regions: Sequence[Region], query_kp: np.ndarray | None,
                 unseen: Sequence[Region] = ()) -> None:
        self.regions, self.query_kp, self.unseen = list(regions), query_kp, list(unseen)

    def __call__(self, overlap: Sequence[tuple[int, int]] | None, matched: np.ndarray | None) -> bool:
        held = (np.ones(len(self.regions), bool) if matched is None or self.query_kp is None
                else content_present(self.regions, self.query_kp, matched))
        return bool((seen_by(self.regions, overlap) & held).any() or seen_by(self.unseen, overlap).any())


def _shows(a: Sequence[Region], b: Sequence[Region], iou: float) -> np.ndarray:
    """[len(a) × len(b)]: does a region of ``b`` show the same thing as one of ``a``? Box IoU ≥ ``iou``, or an
    overlap that covers half of the smaller box."""
    if not a or not b:
        return np.zeros((len(a), len(b)), bool)
    ab, bb = [r.bbox for r in a], [s.bbox for s in b]
    inter = box_intersection(ab, bb)
    smaller = np.minimum(box_area(ab)[:, None], box_area(bb)[None, :])
    return (inter > 0) & ((box_iou(ab, bb) >= iou) | (inter >= 0.5 * smaller))


def shown_again(unseen: Sequence[Region], others: Sequence[Region], kept: Sequence[Region],
                iou: float) -> list[Region]:
    """The other comparison's regions that show an ``unseen`` change of the first (``Report.unseen``: every
    test held there but the reference's view of its surroundings) and none of the ``kept`` regions: where the
    first reference could not tell, the second saw the surroundings and verified the change itself, so it is
    reported (with the second comparison's box and kind)."""
    if not unseen or not others:
        return []
    again = _shows(list(others), list(unseen), iou).any(axis=1) & ~_shows(list(others), list(kept), iou).any(axis=1)
    return [r for r, a in zip(others, again, strict=True) if a]


def confirmed(regions: Sequence[Region], others: Sequence[Region], iou: float,
              other_overlap: Sequence[tuple[int, int]] = (), present: np.ndarray | None = None) -> list[Region]:
    """The regions that a region of the other comparison shows too (box IoU ≥ ``iou``, or an overlap that
    covers half of the smaller box), and those the other comparison does not refute: a region whose box
    centre lies outside ``other_overlap`` (the other reference's overlap polygon in query pixels; empty =
    unknown, everything counts as seen), or whose content the other reference does not hold
    (``present[i]`` False, see ``content_present``; None = unknown, held), stands."""
    if not regions:
        return []
    seen = seen_by(regions, other_overlap)
    held = np.ones(len(regions), bool) if present is None else np.asarray(present, bool)
    hit = _shows(list(regions), list(others), iou).any(axis=1)
    return [r for r, h, v, p in zip(regions, hit, seen, held, strict=True) if h or not v or not p]


Second = tuple[Report, "np.ndarray | None"]  # a comparison against another reference + its query_matched flags


def first_that_compares(report: Report, others: Iterable[Callable[[], Report | None]]) -> tuple[Report, int]:
    """``report`` when it compares (``ok``), else the first of the comparisons against the next references that
    does (None: that reference could not be read), with its place: 0 for ``report``, i for the i-th of
    ``others``. When none compares, ``report`` (the best reference's reason) and 0. The service
    (``against_references``) and ``fleetwatch eval`` both choose so."""
    if report.status == "ok":
        return report, 0
    for i, run in enumerate(others, 1):
        other = run()
        if other is not None and other.status == "ok":
            return other, i
    return report, 0


def strongest(features: Features, n: int) -> Features:
    """The ``n`` highest-scoring keypoints of ``features``, in their order (all of them when ``n`` ≤ 0 or
    there are no more): the confirmation's second comparisons match these (``confirm_keypoints``). Equal
    scores keep the earlier keypoint."""
    if n <= 0 or len(features) <= n:
        return features
    keep = np.sort(np.argsort(-np.asarray(features.scores), kind="stable")[:n])
    return msgspec.structs.replace(features, keypoints=features.keypoints[keep], scores=features.scores[keep],
                                   descriptors=features.descriptors[keep])


def wants_confirmation(report: Report) -> bool:
    """Whether another reference can change ``report``: it has regions to confirm, or ``unseen`` changes."""
    return report.status == "ok" and bool(report.regions or report.unseen)


def confirm(report: Report, seconds: Iterable[tuple[str, Callable[[NeedsRegions], Second | None]]], iou: float,
            query_kp: np.ndarray | None = None) -> tuple[Report, str]:
    """Multi-reference confirmation: the first of the ``seconds`` (name, comparison against another
    reference, with the query keypoints it found statically matched or None) that compares ``ok`` keeps
    the regions it ``confirmed`` and adds those of its own that show one of the report's ``unseen``
    changes (``shown_again``); returns the report, without ``unseen``, and that reference's name ("" when
    none could be compared: one reference is all there is, the regions stand and the unseen changes stay
    untold). A comparison may return None (its reference could not be read). ``query_kp``: the query
    keypoints (query pixels) the second comparisons compare, those their matched flags are of (the
    ``strongest`` of the query's, ``against_references``). Each comparison is called with ``NeedsRegions`` of
    the report's regions and unseen changes (``Pipeline.compare``'s ``regions_needed``)."""
    need = NeedsRegions(report.regions, query_kp, report.unseen)
    for name, run in seconds:
        out = run(need)
        if out is None:
            continue
        second, matched = out
        if second.status == "ok":
            present = (None if matched is None or query_kp is None
                       else content_present(report.regions, query_kp, matched))
            kept = confirmed(report.regions, second.regions, iou, second.overlap, present)
            kept += shown_again(report.unseen, second.regions, kept, iou)
            return msgspec.structs.replace(report, regions=kept, unseen=[]), name
    return msgspec.structs.replace(report, unseen=[]), ""


class Spares:
    """The service's comparison workers, and which are idle now: an idle one is lent for one matching ahead.

    The confirmation compares the frame with the next reference after the first comparison, and matching
    is most of that comparison (LighterGlue, ~90 ms of ~100 when it stops after matching). Both matchings
    need only the features, so while one worker compares the frame with its best reference, an idle worker
    matches it with the next one (``match_ahead``); the confirmation then starts from those matches — the
    same matches (same model, same inputs, one thread each) — and the frame's report comes a matching
    sooner. Only workers that are idle right now are lent, so a detector that has frames waiting never
    does it; a frame that needs no confirmation has spent that matching on a core that had nothing to do
    (it counts in the frame's ``cpu_ms``). Its owner taking a frame meanwhile waits for the one call."""

    def __init__(self, pipelines: Sequence[Any]) -> None:
        """``pipelines``: each with a ``match(ref, query)`` that may be called from another thread than its
        worker's (``detector.pool.WorkerPipeline``: calls take turns)."""
        from concurrent.futures import ThreadPoolExecutor

        self._busy = {id(p): 0 for p in pipelines}
        self._pipes = list(pipelines)
        self._lock = threading.Lock()
        self._threads = ThreadPoolExecutor(max(1, len(self._pipes) - 1), thread_name_prefix="match-ahead")

    def working(self, pipeline: PipelineLike, busy: bool) -> None:
        """Its worker thread took a frame (True) or finished one (False)."""
        with self._lock:
            self._busy[id(pipeline)] += 1 if busy else -1

    def match_ahead(self, own: PipelineLike, ref: Features, query: Features) -> Future | None:
        """``ref`` matched with ``query`` on an idle worker other than ``own``: a future of (matches, CPU ms),
        or None when every other worker is busy."""
        with self._lock:
            spare = next((p for p in self._pipes if p is not own and self._busy[id(p)] == 0), None)
            if spare is None:
                return None
            self._busy[id(spare)] += 1

        def run() -> tuple[Matches, float]:
            try:
                c0 = _cpu_ms(spare)
                m = spare.match(ref, query)
                return m, _cpu_ms(spare) - c0
            finally:
                self.working(spare, False)

        return self._threads.submit(run)

    def close(self) -> None:
        self._threads.shutdown(wait=True)


def against_references(pipeline: PipelineLike, img: np.ndarray, qf: Features, reply: messages.ReferenceReply,
                       delta: float, decode: Callable[[messages.Keyframe], np.ndarray | None],
                       confirm_iou: float | None, use_method: bool = True, use_dense: bool = True,
                       ahead: Callable[[Features, Features], Future | None] | None = None,
                       confirm_keypoints: int = 0) -> tuple[Report, str, float, float, int]:
    """One frame against the store's candidates, as the service compares it: the best candidate, then the
    multi-reference confirmation (``confirm``) against the next ones when it found regions (or unseen changes).

    A candidate that cannot be compared (an unreadable keyframe, a blurred one with too few matches, too little
    overlap) is not the last word: the next ones by pose are tried in turn, and the first that compares is the
    frame's reference; when none does, the best candidate's reason is reported. ``decode(keyframe)``: its image
    (None: unreadable); ``confirm_iou`` None: no confirmation; ``use_method``: compare by the camera's
    calibrated method (``ReferenceReply.method``); ``use_dense``: use the store's dense maps; ``ahead(ref, query)``:
    matches the next candidate with the query elsewhere while the best one is compared (``Spares.match_ahead``;
    None, or a call returning None: it is matched when compared) — the report's ``timings_ms`` then say what it
    cost (``ahead_cpu_ms``, counted in the frame's CPU) and whether a comparison used it (``ahead_used``);
    ``confirm_keypoints``: the confirmation's second comparisons match only the ``strongest`` this many keypoints
    of each side (0: all; the service's default 256 of XFeat's 512 — it asks another reference whether the
    regions hold there, which a registration from fewer points answers: BENCHMARKS.md). Returns the
    report, the confirming reference ("" when none), the ms spent on the comparison (with the candidates that
    could not be compared) and on the confirmation, and the index of the candidate compared (0 when none
    could be). ``benchmarks/bench_frame_cost.py`` times this same call."""
    backend = pipeline.backend.name
    cands = reply.candidates

    def stored(kf: messages.Keyframe) -> Features | None:
        return kf.features if kf.features is not None and kf.features.backend == backend else None

    q2 = strongest(qf, confirm_keypoints)  # the query's side of the confirmation's comparisons
    early: Future | None = None  # the next candidate's confirmation matches, computed on an idle worker meanwhile
    used_early = False
    if ahead is not None and confirm_iou is not None and len(cands) > 1:
        f1 = stored(cands[1])
        if f1 is not None and tuple(f1.image_size) == tuple(qf.image_size):
            early = ahead(strongest(f1, confirm_keypoints), q2)

    def compare(kf: messages.Keyframe, needed: NeedsRegions | None = None) -> Second:
        nonlocal used_early
        ref = decode(kf)
        if ref is None:
            return cannot_compare(f"reference {kf.keyframe_id} does not decode", backend=backend), None
        rf = stored(kf)
        rf = pipeline.extract(ref) if rf is None else rf
        q = qf
        kw: dict[str, Any] = {"ref_dense": kf.dense} if use_dense and kf.dense is not None else {}  # saves a pass
        if use_method and reply.method:  # calibrated on the clean run (detector.calibrate.check_method)
            kw["method"] = reply.method
        if needed is not None:  # a confirmation's comparison
            kw["regions_needed"] = needed
            rf, q = strongest(rf, confirm_keypoints), q2
            if early is not None and kf is cands[1]:
                try:
                    kw["matches"], used_early = early.result()[0], True
                except Exception as e:  # noqa: BLE001 - the spare failed: this worker matches itself
                    log.warning("matching ahead failed (%s: %s); matched here", type(e).__name__, e)
        rep, trace = pipeline.compare_traced(ref, img, rf, q, delta, eps=reply.eps, **kw)
        return rep, getattr(trace, "query_matched", None)

    t0 = time.perf_counter()
    report, used = first_that_compares(compare(reply.candidates[0])[0],
                                       (lambda kf=kf: compare(kf)[0] for kf in cands[1:]))
    if used:
        log.debug("reference %s could not be compared; %s was", reply.candidates[0].keyframe_id,
                  reply.candidates[used].keyframe_id)
    t_compare = (time.perf_counter() - t0) * 1e3
    confirmed_by = ""
    rest = reply.candidates[used + 1:]
    if confirm_iou is not None and wants_confirmation(report) and rest:
        report, confirmed_by = confirm(report, ((o.keyframe_id, lambda need, o=o: compare(o, need)) for o in rest),
                                       confirm_iou, q2.keypoints)
    elif report.unseen:  # untold: a published report carries anomalies only
        report = msgspec.structs.replace(report, unseen=[])
    t_confirm = (time.perf_counter() - t0) * 1e3 - t_compare
    if early is not None:  # what it cost, used or not (it started before the first comparison: done by now)
        try:
            ahead_cpu = early.result()[1]
        except Exception:  # noqa: BLE001 - logged where it was to be used; a failed call cost what it cost
            ahead_cpu = 0.0
        report = msgspec.structs.replace(report, timings_ms={**report.timings_ms, "ahead_cpu_ms": ahead_cpu,
                                                             "ahead_used": float(used_early)})
    return report, confirmed_by, t_compare, t_confirm, used


def _cpu_ms(pipeline: Any) -> float:
    """CPU ms spent so far by ``pipeline``'s work: a worker process's own count (``detector.pool``), else this
    thread's CPU time (exact for a one-thread backend; the backend's other intra-op threads are not in it)."""
    f = getattr(pipeline, "cpu_ms", None)
    return float(f()) if callable(f) else time.thread_time() * 1e3


class StoreClient:
    """Reference queries to the store over the bus; a query flies while the caller works meanwhile."""

    def __init__(self, session: zenoh.Session, site: str, timeout_s: float) -> None:
        self.session, self.site, self.timeout_s = session, site, timeout_s

    def ask(self, q: messages.ReferenceQuery) -> tuple[Iterable[zenoh.Reply] | None, str]:
        """Send a reference query; read its replies with ``reply`` (work can happen in between)."""
        try:
            return self.session.get(keys.store_reference(self.site), payload=messages.encode(q),
                                    timeout=self.timeout_s), ""
        except Exception as e:  # noqa: BLE001 - the bus failing on one query must not stop the service
            return None, f"store query failed: {type(e).__name__}: {e}"

    def reply(self, replies: Iterable[zenoh.Reply]) -> tuple[messages.ReferenceReply | None, str]:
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
        return None, f"the store did not answer within {self.timeout_s} s"

    def wait_ready(self, stop_event: Event, wait_s: float) -> bool:
        """Block until the store answers a calibration request (or ``wait_s`` / stop)."""
        deadline = time.monotonic() + wait_s
        while not stop_event.is_set() and time.monotonic() < deadline:
            try:
                for rep in self.session.get(keys.store_calibration(self.site), timeout=2.0):
                    if rep.ok is not None:
                        return True
            except Exception as e:  # noqa: BLE001
                log.debug("store not reachable yet: %s", e)
            stop_event.wait(0.2)
        return False


class FrameComparison:
    """The per-frame work of the detector service (see the module docstring); thread-safe."""

    def __init__(self, conf: FleetConfig, detector_id: str, sc: dict[str, Any], poses: PoseBuffer,
                 store: StoreClient, stats: ServiceStats, camera_delta: dict[str, float], stop_event: Event) -> None:
        self.conf, self.id, self.sc = conf, detector_id, sc
        self.poses, self.store, self.stats = poses, store, stats
        self.camera_delta = camera_delta  # calibration file → Δ, read once at start
        self.stop_event = stop_event
        self._ref_images: OrderedDict[str, np.ndarray] = OrderedDict()
        self._ref_lock = threading.Lock()
        self.spares: Spares | None = None  # idle workers that match the next reference ahead (the service's)

    def _camera_pose(self, cam: Camera, stamp: float, wait: bool = True) -> tuple[Pose | None, str]:
        return self.poses.camera_pose(cam.robot_id, stamp, cam.conf.extrinsics, wait=wait,
                                      stop_event=self.stop_event)

    def _delta(self, cam: Camera, store_delta: float | None, pipeline: PipelineLike) -> tuple[float | None, str]:
        d = self.conf.detector.delta
        if isinstance(d, float):
            return d, ""
        if d == "store" and store_delta is not None:
            return float(store_delta), ""
        if cam.conf.calibration:
            return self.camera_delta[cam.conf.calibration], ""
        if d == "config":
            return None, f"detector.delta = 'config' but camera {cam.conf.name!r} has no calibration file"
        from detector.calibrate import default_delta

        return default_delta(pipeline.backend), ""

    def _reference_image(self, kf: messages.Keyframe) -> np.ndarray | None:
        """Decoded reference JPEG; consecutive frames share references, so the last few are kept."""
        with self._ref_lock:
            img = self._ref_images.get(kf.keyframe_id)
            if img is not None:
                self._ref_images.move_to_end(kf.keyframe_id)
                return img
        try:
            img = images.decode(kf.jpeg, "jpeg")
        except images.ImageError:
            return None
        with self._ref_lock:
            self._ref_images[kf.keyframe_id] = img
            while len(self._ref_images) > 16:
                self._ref_images.popitem(last=False)
        return img

    def failed(self, item: Item, reason: str) -> messages.AnomalyReport:
        """The report of a frame the pipeline raised on (the service never stops on one frame)."""
        f = item.frame
        return messages.AnomalyReport(f.robot_id, f.camera, f.stamp, f.seq, self.id, cannot_compare(reason))

    def process(self, cam: Camera, item: Item, pipeline: PipelineLike) -> messages.AnomalyReport:
        """One frame → one ``AnomalyReport`` (published by the caller)."""
        frame = item.frame
        intr = cam.conf.intrinsics
        common: dict[str, Any] = dict(robot_id=frame.robot_id, camera=frame.camera, stamp=frame.stamp,
                                      seq=frame.seq, detector_id=self.id, intrinsics=intr)
        backend = pipeline.backend.name

        def fail(reason: str, **kw: Any) -> messages.AnomalyReport:
            self.stats.note(frame.robot_id, f"{frame.robot_id}/{frame.camera}#{frame.seq}: {reason}",
                            "cannot_compare")
            return messages.AnomalyReport(report=cannot_compare(reason, backend=backend,
                                                                image_size=(frame.width, frame.height)),
                                          **common, **kw)

        try:
            img = images.frame_image(frame, (intr.width, intr.height))  # header checked before decoding
        except images.ImageRejected as e:
            return fail(f"rejected image: {e}")
        except images.ImageError as e:
            return fail(f"corrupt image: {e}")

        # the references' dense maps come from the store (computed once per keyframe) when the pipeline uses
        # them: the best candidate's, and the next one's when confirmation may compare with it
        n_dense = (2 if self.sc["confirm"] else 1) if getattr(pipeline, "wants_dense", False) else 0

        def ask(p: Pose) -> tuple[Iterable[zenoh.Reply] | None, str]:
            return self.store.ask(messages.ReferenceQuery(
                frame.robot_id, frame.camera, p, top_k=max(1, self.conf.store.top_k),
                max_distance=self.conf.detector.max_distance, max_angle_deg=self.conf.detector.max_angle_deg,
                backend=backend, dense=n_dense))

        # Overlap the waits with the vision work: when the pose is known already, the store query flies
        # while the query's features are extracted; otherwise extraction (which needs no pose) goes first
        # and the bracketing pose (≤ 1/pose_rate later) has usually arrived by the time it is needed.
        t0 = time.perf_counter()
        cpu0 = _cpu_ms(pipeline)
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
        reply, why = self.store.reply(pending) if pending is not None else (None, qwhy)
        t_store = (time.perf_counter() - t_wait) * 1e3  # time still spent waiting for the store after extraction
        if reply is None:
            return fail(why, camera_pose=pose)
        if not reply.candidates:
            return fail(reply.reason or "no reference keyframe near this pose", camera_pose=pose)
        delta, why = self._delta(cam, reply.delta, pipeline)
        if delta is None:
            return fail(why, camera_pose=pose)
        self.stats.set_delta(frame.robot_id, frame.camera, delta)

        spares = self.spares
        report, confirmed_by, t_compare, t_confirm, used = against_references(
            pipeline, img, qf, reply, delta, self._reference_image,
            float(self.sc["confirm_iou"]) if self.sc["confirm"] else None,
            use_method=self.conf.detector.method == "store",
            ahead=None if spares is None else (lambda rf, q: spares.match_ahead(pipeline, rf, q)),
            confirm_keypoints=int(self.sc["confirm_keypoints"]))
        best = reply.candidates[used]  # the reference the frame was compared with
        timings = dict(report.timings_ms)
        # pipeline_ms: the vision work (query extraction + comparisons); the rest of latency is bus + sync
        # cpu_ms: CPU time of the vision work (the worker process's, or this thread's in process)
        timings.update(store_wait_ms=t_store, service_extract_ms=t_extract, compare_ms=t_compare,
                       confirm_ms=t_confirm, pipeline_ms=t_extract + t_compare + t_confirm,
                       service_ms=(time.perf_counter() - t0) * 1e3,
                       cpu_ms=_cpu_ms(pipeline) - cpu0 + timings.get("ahead_cpu_ms", 0.0))
        report = msgspec.structs.replace(report, timings_ms=timings)
        has_regions = report.status == "ok" and bool(report.regions)
        query_jpeg = b""
        if has_regions:
            try:
                query_jpeg = images.frame_jpeg(frame, jpeg_quality=int(self.sc["jpeg_quality"]))
            except images.ImageError:
                query_jpeg = b""
        if report.status != "ok":
            self.stats.note(frame.robot_id, f"{frame.robot_id}/{frame.camera}#{frame.seq}: {report.reason}",
                            "cannot_compare")
        if confirmed_by:
            log.debug("%s#%d confirmed against %s", frame.robot_id, frame.seq, confirmed_by)
        return messages.AnomalyReport(report=report, camera_pose=pose, reference_id=best.keyframe_id,
                                      reference_pose=best.camera_pose, query_jpeg=query_jpeg,
                                      reference_jpeg=best.jpeg if has_regions else b"", **common)
