"""The detector service's parts on their own, without a bus: pose buffer, ownership and hand-over,
confirmation, counters (the service as a whole is tested on the bus in test_service / test_scaleout)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from detector.compare import confirm, confirmed, content_present
from detector.ownership import Camera, Item, Ownership, rendezvous_owner
from detector.poses import PoseBuffer
from detector.publish import ServiceStats
from fleet.config import CameraConf
from fleet.geometry import CameraModel, Pose
from fleet.messages import Frame
from fleet.report import Region

MODEL = CameraModel(320, 240, 250.0, 250.0, 160.0, 120.0)


def poses(**kw) -> PoseBuffer:
    conf = dict(max_gap_s=0.5, wait_s=0.2, max_extrapolate_s=0.06) | kw
    return PoseBuffer(["r1"], 100, **conf)


def test_camera_pose_is_interpolated_between_bracketing_poses():
    buf = poses()
    for i in range(3):
        assert buf.add("r1", 10.0 + 0.1 * i, Pose((float(i), 0.0, 0.0))) == ""
    ext = Pose((0.0, 0.0, 1.0))
    p, why = buf.camera_pose("r1", 10.05, ext)
    assert why == "" and p.position == pytest.approx((0.5, 0.0, 1.0))


def test_camera_pose_extrapolates_a_little_and_refuses_more():
    buf = poses()
    buf.add("r1", 10.0, Pose((0.0, 0.0, 0.0)))
    buf.add("r1", 10.1, Pose((1.0, 0.0, 0.0)))
    p, _ = buf.camera_pose("r1", 10.15, Pose())  # 50 ms ahead: constant velocity
    assert p.position == pytest.approx((1.5, 0.0, 0.0))
    t = time.monotonic()
    p, why = buf.camera_pose("r1", 10.5, Pose())  # 400 ms ahead: waits wait_s for a pose, then says why
    assert p is None and "no pose at or after" in why and time.monotonic() - t >= 0.15
    p, why = buf.camera_pose("r1", 10.5, Pose(), wait=False)
    assert p is None and "no pose at or after" in why


def test_a_pose_arriving_while_a_frame_waits_is_used():
    buf = poses(wait_s=5.0, max_extrapolate_s=0.0)
    buf.add("r1", 10.0, Pose((0.0, 0.0, 0.0)))
    threading.Timer(0.1, buf.add, args=("r1", 10.4, Pose((2.0, 0.0, 0.0)))).start()
    p, why = buf.camera_pose("r1", 10.2, Pose())
    assert why == "" and p.position == pytest.approx((1.0, 0.0, 0.0))


def test_bad_poses_are_refused_and_a_clock_jump_restarts_the_buffer():
    buf = poses()
    assert "non-finite" in buf.add("r1", 1.0, Pose((float("nan"), 0.0, 0.0)))
    assert "zero quaternion" in buf.add("r1", 1.0, Pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0)))
    p, why = buf.camera_pose("r1", 1.0, Pose(), wait=False)
    assert p is None and "no pose received yet" in why
    buf.add("r1", 100.0, Pose((1.0, 0.0, 0.0)))
    buf.add("r1", 100.1, Pose((2.0, 0.0, 0.0)))
    buf.add("r1", 5.0, Pose((9.0, 0.0, 0.0)))  # the robot restarted: the old history would mislead
    buf.add("r1", 5.1, Pose((9.0, 1.0, 0.0)))
    p, _ = buf.camera_pose("r1", 5.05, Pose())
    assert p.position == pytest.approx((9.0, 0.5, 0.0))


def item(seq: int, robot: str = "r1") -> Item:
    return Item(Frame(robot, "front", 100.0 + seq, seq, "jpeg", 320, 240, b""), time.time_ns() + seq, None)


def ownership(robots=("r1", "r2"), pinned: bool = False, detector: str = "d1", handover_s: float = 0.0):
    cams = {(r, "front"): Camera(r, CameraConf("front", MODEL, rate_hz=5.0)) for r in robots}
    stats = ServiceStats(detector, robots)
    return Ownership(detector, cams, pinned=pinned, stats=stats, handover_s=handover_s, backlog_s=6.0), stats


def test_a_pinned_detector_owns_its_robots_and_newest_frame_wins():
    own, stats = ownership(("r1",), pinned=True)
    cam = own.cams[("r1", "front")]
    for s in range(3):
        own.file(cam, item(s))
    assert [i.frame.seq for i in cam.mailbox] == [2]
    assert (stats.robots["r1"].frames, stats.robots["r1"].drops) == (3, 2)
    stop = threading.Event()
    assert own.next(stop)[1].frame.seq == 2
    stop.set()
    assert own.next(stop) is None


def test_a_gained_robot_is_served_after_the_grace_from_its_unreported_backlog():
    own, stats = ownership(handover_s=0.2)
    own.join()  # alone in the pool: every robot is pending, none owned yet
    assert own.owned_robots() == [] and set(own.pending) == {"r1", "r2"}
    cam = own.cams[("r1", "front")]
    for s in range(4):
        own.file(cam, item(s))  # not owned yet: the backlog
    assert list(cam.mailbox) == [] and len(cam.backlog) == 4
    own.mark_reported("r1", "front", 1, 101.0)  # the previous owner reported seq 1
    own.activate_due()
    assert own.owned_robots() == []  # the grace has not passed
    time.sleep(0.25)
    own.activate_due()
    assert own.owned_robots() == ["r1", "r2"]
    assert [i.frame.seq for i in cam.handover] == [0, 2, 3] and not cam.backlog
    own.mark_reported("r1", "front", 2, 102.0)  # …and seq 2 while this one waited: skipped when taken
    stop = threading.Event()
    got = [own.next(stop)[1].frame.seq for _ in range(2)]
    assert got == [0, 3] and stats.robots["r1"].frames == 2


def test_a_lost_robot_hands_its_waiting_frame_to_the_held_queue():
    own, _ = ownership()
    own.join()
    own.pending = dict.fromkeys(own.pending, 0.0)
    own.activate_due()
    other = "d2"
    lost = [r for r in ("r1", "r2") if rendezvous_owner(r, ["d1", other]) == other]
    assert lost, "rendezvous gives d2 a robot"
    cam = own.cams[(lost[0], "front")]
    own.file(cam, item(7, lost[0]))
    own.member(other, alive=True)
    assert lost[0] not in own.owned_robots()
    assert [i.frame.seq for i in cam.handover] == [7] and not cam.mailbox
    assert own.next(threading.Event())[1].frame.seq == 7  # still processed here: d2 may never have seen it


def region(box) -> Region:
    return Region(kind="added", source="change", bbox=box, score=0.5)


def test_confirmation_keeps_regions_the_other_reference_shows_too():
    first = [region((0, 0, 10, 10)), region((50, 50, 60, 60)), region((100, 100, 200, 200))]
    second = [region((1, 1, 11, 11)), region((120, 120, 140, 140))]
    # IoU ≥ 0.1 keeps the first; the third is kept as the second's box covers half of the smaller box
    assert confirmed(first, second, 0.1) == [first[0], first[2]]
    assert confirmed(first, [], 0.1) == [] and confirmed([], second, 0.1) == []


def test_confirmation_takes_the_first_reference_that_compares():
    from fleet.report import Report, cannot_compare

    first = Report(status="ok", regions=[region((0, 0, 10, 10)), region((50, 50, 60, 60))])
    ok = Report(status="ok", regions=[region((1, 1, 11, 11))])
    calls = []

    def run(name, rep):
        return name, lambda _need: calls.append(name) or (None if rep is None else (rep, None))

    out, by = confirm(first, [run("blurred", cannot_compare("too few matches")), run("unreadable", None),
                              run("good", ok), run("never", ok)], 0.1)
    assert by == "good" and calls == ["blurred", "unreadable", "good"]
    assert out.regions == first.regions[:1]
    assert confirm(first, [run("blurred", cannot_compare("x"))], 0.1) == (first, "")


def test_a_region_the_other_reference_cannot_see_stands():
    first = [region((0, 0, 10, 10)), region((300, 300, 320, 320))]
    overlap = [(0, 0), (100, 0), (100, 100), (0, 100)]  # the second view covers only the top-left corner
    assert confirmed(first, [], 0.1, overlap) == [first[1]]  # refuted inside its view, unseen outside
    assert confirmed(first, [region((2, 2, 12, 12))], 0.1, overlap) == first


def test_a_region_stands_unless_the_other_reference_holds_its_content():
    """Refutation needs positive evidence: the second reference must see the place *and* hold what the query
    shows there (its keypoints matched); a second comparison that merely proposed nothing there refutes
    nothing."""
    from fleet.report import Report

    first = Report(status="ok", regions=[region((0, 0, 40, 40)), region((100, 100, 140, 140))])
    kp = np.array([[10 + 3 * i, 10 + 2 * i] for i in range(8)] + [[110 + 3 * i, 110 + 2 * i] for i in range(8)],
                  np.float32)
    matched = np.array([True] * 8 + [False] * 8)  # the first box's content is in the second reference
    second = Report(status="ok", regions=[])
    out, by = confirm(first, [("other", lambda _need: (second, matched))], 0.1, kp)
    assert by == "other" and out.regions == first.regions[1:]
    # without the evidence (a pipeline that gives no trace), every seen region needs a confirming region
    assert confirm(first, [("other", lambda _need: (second, None))], 0.1, kp)[0].regions == []
    # a box with too few keypoints to tell is refutable as before
    few = np.array([[10, 10], [20, 20]], np.float32)
    assert confirmed(first.regions, [], 0.1, (), content_present(first.regions, few, np.array([False, False]))) == []


def test_a_change_the_first_reference_could_not_see_is_told_by_the_next_one():
    """``Report.unseen``: changes for which every test held but the reference's view of their surroundings.
    The confirmation reports one when the next reference's comparison finds a region there (its box), not a
    region of that comparison elsewhere, nor one that shows a region already kept; without a second
    comparison they stay untold, and no report leaves the confirmation with unseen changes."""
    from detector.compare import NeedsRegions, wants_confirmation
    from fleet.report import Report, cannot_compare

    kept, told, untold = region((0, 0, 40, 40)), region((200, 200, 240, 240)), region((400, 300, 430, 330))
    first = Report(status="ok", regions=[kept], unseen=[told, untold])
    shown = region((205, 198, 245, 236))
    second = Report(status="ok", regions=[region((2, 2, 42, 42)), shown, region((600, 10, 620, 30)),
                                          region((0, 0, 60, 60))])  # the last one shows the kept region
    out, by = confirm(first, [("other", lambda _need: (second, None))], 0.1)
    assert by == "other" and out.regions == [kept, shown] and out.unseen == []
    out, by = confirm(first, [("blurred", lambda _need: (cannot_compare("too few matches"), None))], 0.1)
    assert by == "" and out.regions == [kept] and out.unseen == []
    # a frame with nothing but an unseen change is worth the second comparison, in full where it sees it
    alone = Report(status="ok", unseen=[told])
    assert wants_confirmation(alone) and not wants_confirmation(Report(status="ok"))
    need = NeedsRegions([], None, alone.unseen)
    assert need([(150, 150), (300, 150), (300, 300), (150, 300)], None)
    assert not need([(0, 0), (100, 0), (100, 100), (0, 100)], None)  # its view does not reach the change
    assert confirm(alone, [("other", lambda _need: (second, None))], 0.1)[0].regions == [shown]


def test_a_published_report_carries_no_unseen_changes():
    """The service's call (``against_references``): with one candidate there is nothing to tell unseen
    changes by; they are dropped, the regions stand."""
    from detector.compare import against_references
    from fleet import messages
    from fleet.geometry import Pose
    from fleet.report import Report

    class Stub:
        backend = type("B", (), {"name": "stub"})()

        def extract(self, _image):
            return None

        def compare_traced(self, *_a, **_k):
            return Report(status="ok", regions=[region((0, 0, 40, 40))], unseen=[region((90, 90, 99, 99))]), None

    kf = messages.Keyframe("k0", "front", 0.0, Pose(), 0.0, 0.0, b"", None)
    feats = type("F", (), {"keypoints": np.zeros((0, 2), np.float32)})()
    report, by, _, _, _ = against_references(Stub(), np.zeros((4, 4, 3), np.uint8), feats,
                                          messages.ReferenceReply([kf]), 0.5, lambda _kf: np.zeros((4, 4, 3)), 0.1)
    assert by == "" and report.regions == [region((0, 0, 40, 40))] and report.unseen == []


def test_a_reference_that_cannot_be_compared_gives_way_to_the_next_by_pose():
    """The service's call: an unreadable or blurred best candidate is not the last word. The first candidate
    that compares is the frame's reference (its index returned, for the report's reference id and images),
    the confirmation uses the ones after it; when none compares, the best one's reason is reported."""
    from detector.compare import against_references
    from fleet import messages
    from fleet.geometry import Pose
    from fleet.report import Report, cannot_compare

    seen = []

    class Stub:
        backend = type("B", (), {"name": "stub"})()

        def extract(self, _image):
            return None

        def compare_traced(self, ref, *_a, **_k):
            seen.append(int(ref[0, 0, 0]))
            if ref[0, 0, 0] == 1:  # the blurred keyframe
                return cannot_compare("too few matches above Δ=0.5 (3 < 12)"), None
            return Report(status="ok", regions=[region((0, 0, 40, 40))]), None

    images = {"unreadable": None, "blurred": np.ones((4, 4, 3), np.uint8), "good": np.full((4, 4, 3), 2, np.uint8),
              "next": np.full((4, 4, 3), 3, np.uint8)}
    kfs = [messages.Keyframe(k, "front", 0.0, Pose(), 0.0, 0.0, b"", None) for k in images]
    feats = type("F", (), {"keypoints": np.zeros((0, 2), np.float32)})()

    def run(candidates):
        seen.clear()
        return against_references(Stub(), np.zeros((4, 4, 3), np.uint8), feats, messages.ReferenceReply(candidates),
                                  0.5, lambda kf: images[kf.keyframe_id], 0.1)

    report, by, _, _, used = run(kfs)
    assert report.status == "ok" and used == 2 and by == "next" and seen == [1, 2, 3]
    report, by, _, _, used = run(kfs[:2])  # none compares: the best candidate's reason
    assert report.status == "cannot_compare" and used == 0 and by == ""
    assert report.reason == "reference unreadable does not decode"


def test_problems_are_counted_every_time_and_logged_rarely(caplog):
    stats = ServiceStats("d1", ["r1"])
    with caplog.at_level("WARNING", logger="detector.publish"):
        for seq in range(150):
            stats.note("r1", f"r1/front#{seq}: corrupt image")
    assert stats.robots["r1"].errors == 150
    assert len(caplog.records) == 2  # the 1st and the 100th of one kind of problem
    stats.set_delta("r1", "front", 0.3)
    stats.reported("r1", 12.0)
    msg = stats.message("r1")
    assert (msg.errors, msg.reports, msg.deltas) == (150, 1, {"front": 0.3})
    assert np.isclose(msg.latency_ms_p50, 12.0)


def _stub_features(size=(4, 4), backend="stub"):
    from fleet.features import Features

    return Features(np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, 8), np.float32), size,
                    backend)


def test_the_next_reference_matched_ahead_is_what_the_confirmation_compares_from():
    """The service's call with ``ahead`` (an idle worker matches the next candidate meanwhile): the
    confirmation's comparison starts from those matches instead of matching again, the report is the one
    without it, and what the matching cost is in the report whether it was used or not."""
    from concurrent.futures import Future

    from detector.compare import against_references
    from fleet import messages
    from fleet.geometry import Pose
    from fleet.report import Report

    given, extracted = {}, []

    class Stub:
        backend = type("B", (), {"name": "stub"})()

        def extract(self, _image):
            extracted.append(_image)
            return _stub_features()

        def compare_traced(self, ref, *_a, matches=None, **_k):
            given[int(ref[0, 0, 0])] = matches
            return Report(status="ok", regions=[region((0, 0, 40, 40))] if first_has_regions or ref[0, 0, 0] else
                          []), None

    kfs = [messages.Keyframe(k, "front", 0.0, Pose(), 0.0, 0.0, b"", _stub_features()) for k in ("best", "next")]
    imgs = {"best": np.zeros((4, 4, 3), np.uint8), "next": np.ones((4, 4, 3), np.uint8)}
    asked = []

    def ahead(rf, qf):
        asked.append(rf)
        f = Future()
        f.set_result(("the next one's matches", 12.5))
        return f

    def run(with_ahead):
        given.clear()
        return against_references(Stub(), np.zeros((4, 4, 3), np.uint8), _stub_features(), messages.ReferenceReply(kfs),
                                  0.5, lambda kf: imgs[kf.keyframe_id], 0.1, ahead=ahead if with_ahead else None)

    first_has_regions = True
    plain, by_plain, *_ = run(False)
    assert given == {0: None, 1: None}
    report, by, *_ = run(True)
    assert asked == [kfs[1].features] and given == {0: None, 1: "the next one's matches"}
    assert by == by_plain == "next" and report.regions == plain.regions
    assert report.timings_ms["ahead_used"] == 1.0 and report.timings_ms["ahead_cpu_ms"] == 12.5
    first_has_regions = False  # nothing to confirm: the matching ahead went unused, and its cost is told
    report, by, *_ = run(True)
    assert by == "" and given == {0: None} and report.timings_ms["ahead_used"] == 0.0
    assert report.timings_ms["ahead_cpu_ms"] == 12.5
    first_has_regions = True  # the idle worker died during its matching: this one matches, same report

    def failing(rf, qf):
        from detector.pool import WorkerError

        f = Future()
        f.set_exception(WorkerError("worker1 died during match (exit code -9)"))
        return f

    given.clear()
    report, by, *_ = against_references(Stub(), np.zeros((4, 4, 3), np.uint8), _stub_features(),
                                        messages.ReferenceReply(kfs), 0.5, lambda kf: imgs[kf.keyframe_id], 0.1,
                                        ahead=failing)
    assert given == {0: None, 1: None} and by == "next" and report.regions == plain.regions
    assert report.timings_ms["ahead_used"] == 0.0 and report.timings_ms["ahead_cpu_ms"] == 0.0
    assert extracted == []  # the store's features every time
    asked.clear()  # the next candidate's features are another backend's: nothing to match ahead
    kfs[1] = messages.Keyframe("next", "front", 0.0, Pose(), 0.0, 0.0, b"", _stub_features(backend="orb"))
    report, *_ = run(True)
    assert asked == [] and "ahead_used" not in report.timings_ms and len(extracted) == 1


def test_only_an_idle_worker_other_than_the_frames_own_is_lent_for_a_matching_ahead():
    from detector.compare import Spares

    release = threading.Event()

    class Worker:
        def __init__(self, name):
            self.name = name

        def match(self, ref, query):
            release.wait(5)
            return f"{self.name}: {ref} × {query}"

    a, b, c = Worker("a"), Worker("b"), Worker("c")
    spares = Spares([a, b, c])
    try:
        spares.working(a, True)
        spares.working(b, True)
        first = spares.match_ahead(a, "r", "q")  # b is busy with a frame of its own: c is lent
        assert first is not None
        assert spares.match_ahead(b, "r", "q") is None  # a busy, c lent: none left
        release.set()
        assert first.result(5)[0] == "c: r × q"
        again = spares.match_ahead(b, "r2", "q2")  # c given back with its call's result
        assert again is not None and again.result(5)[0] == "c: r2 × q2"
        spares.working(a, False)
        spares.working(c, True)
        assert spares.match_ahead(b, "r3", "q3").result(5)[0] == "a: r3 × q3"  # never the frame's own (b)
    finally:
        release.set()
        spares.close()


def test_the_confirmation_compares_the_strongest_keypoints_of_each_side():
    """``confirm_keypoints``: the frame's first comparison matches every keypoint; the confirmation's second
    comparisons (and the matching ahead for them) only the strongest n of each side, in their order; the
    second comparison's matched flags are read against those n query keypoints."""
    from concurrent.futures import Future

    from detector.compare import against_references, strongest
    from detector.pipeline import Trace
    from fleet import messages
    from fleet.features import Features
    from fleet.report import Report

    rng = np.random.default_rng(3)
    kp = np.concatenate([rng.uniform(0, 30, (6, 2)), rng.uniform(50, 90, (6, 2))]).astype(np.float32)
    scores = np.concatenate([rng.uniform(0.6, 1.0, 6), rng.uniform(0.0, 0.5, 6)]).astype(np.float32)
    order = rng.permutation(12)  # the strong ones, all inside the region's box, interleaved with the weak ones
    qf = Features(kp[order], scores[order], np.arange(12 * 8, dtype=np.float32).reshape(12, 8)[order], (100, 100),
                  "stub")
    top = strongest(qf, 6)
    assert np.array_equal(top.keypoints, qf.keypoints[np.sort(np.argsort(-qf.scores)[:6])])
    assert np.array_equal(top.descriptors, qf.descriptors[np.sort(np.argsort(-qf.scores)[:6])])
    assert (top.keypoints < 30).all() and strongest(qf, 0) is qf and strongest(qf, 12) is qf
    tied = Features(kp[:3], np.ones(3, np.float32), np.zeros((3, 8), np.float32), (100, 100), "stub")
    assert np.array_equal(strongest(tied, 2).keypoints, kp[:2])  # equal scores: the earlier ones

    seen = []

    class Stub:
        backend = type("B", (), {"name": "stub"})()

        def compare_traced(self, ref, _img, rf, q, *_a, regions_needed=None, matches=None, **_k):
            seen.append((len(rf), len(q), regions_needed is not None, matches))
            if regions_needed is None:  # the first comparison: one region over the strong points
                return Report(status="ok", regions=[region((0, 0, 40, 40))]), None
            tr = Trace(query_kp=q.keypoints, query_matched=np.zeros(len(q), bool))  # none of them matched there
            return Report(status="ok", regions=[]), tr

    kfs = [messages.Keyframe(k, "front", 0.0, Pose(), 0.0, 0.0, b"", qf) for k in ("best", "next")]
    asked = []

    def ahead(rf, q):
        asked.append((len(rf), len(q)))
        f = Future()
        f.set_result(("ahead", 1.0))
        return f

    def run(n, with_ahead=False):
        seen.clear()
        return against_references(Stub(), np.zeros((4, 4, 3), np.uint8), qf, messages.ReferenceReply(kfs), 0.5,
                                  lambda kf: np.zeros((4, 4, 3), np.uint8), 0.1, confirm_keypoints=n,
                                  ahead=ahead if with_ahead else None)

    report, by, *_ = run(6)
    assert seen == [(12, 12, False, None), (6, 6, True, None)] and by == "next"
    # the six query points in the box found no counterpart there: its content is not held, the region stands
    assert [r.bbox for r in report.regions] == [(0, 0, 40, 40)]
    report, *_ = run(6, with_ahead=True)
    assert asked == [(6, 6)] and seen[1] == (6, 6, True, "ahead") and report.timings_ms["ahead_used"] == 1.0
    run(0)
    assert seen == [(12, 12, False, None), (12, 12, True, None)]
