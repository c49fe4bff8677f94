"""The detector service on the bus: reports that match the ground truth, bad input, overload, config errors."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest
import zenoh
from conftest import (
    base_pose,
    diff_pipeline,
    method_pipeline,
    paste,
    quiet_method_pipeline,
    slow_pipeline,
    view,
    wait_until,
    write_clean_run,
)

from fleet import bus, keys, messages
from fleet.conf import ConfigError

OBJ = (120, 80, 180, 150)  # the pasted object's box in query pixels


class Robot:
    """Publishes poses and frames of one robot from a test session (what an agent does)."""

    def __init__(self, session, conf, robot_id: str = "r1") -> None:
        enc = zenoh.Encoding(bus.MSGPACK)
        cc = zenoh.CongestionControl.BLOCK
        self.id, self.conf = robot_id, conf
        self.pose_pub = session.declare_publisher(keys.pose(conf.site, robot_id), encoding=enc, congestion_control=cc)
        self.img_pub = session.declare_publisher(keys.image(conf.site, robot_id, "front"), encoding=enc,
                                                 congestion_control=cc, express=True)
        self.seq = 0
        self.pseq = 0

    def pose(self, t: float, y: float) -> None:
        self.pose_pub.put(messages.encode(messages.PoseMsg(self.id, t, self.pseq, base_pose(y))),
                          attachment=messages.attachment(self.pseq, self.id))
        self.pseq += 1

    def frame(self, t: float, img, data: bytes | None = None) -> int:
        if data is None:
            data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
        f = messages.Frame(self.id, "front", t, self.seq, "jpeg", 320, 240, data)
        self.img_pub.put(messages.encode(f), attachment=messages.attachment(self.seq, self.id))
        self.seq += 1
        return self.seq - 1

    def close(self) -> None:
        self.pose_pub.undeclare()
        self.img_pub.undeclare()


@pytest.fixture
def fleet(router, write_fleet, tmp_path):
    """Store + detector service (threads, own client sessions) on the router; yields (conf, client, svc)."""
    from detector import service
    from store import serve

    conf = write_fleet(router.endpoint, ["r1"], detector="delta = 0.2", store="record_anomalies = false")
    run = write_clean_run(tmp_path / "clean.mcap", "r1", conf)
    stop = threading.Event()
    s_ready, d_ready = threading.Event(), threading.Event()
    holder: dict = {}

    def detector() -> None:
        svc = service.DetectorService(conf, "d1", ["r1"], holder.get("sc"), holder.get("factory", diff_pipeline))
        holder["svc"] = svc
        with bus.open_session(bus.client_of(conf.bus)) as s:
            svc.run(s, stop, d_ready)

    threads: list[threading.Thread] = []

    def start(**kw):
        holder.update(kw)
        threads.append(threading.Thread(target=serve.main, args=(conf, [run], stop),
                                        kwargs=dict(ready_event=s_ready,
                                                    pipeline_factory=holder.get("store_factory", diff_pipeline),
                                                    serve_conf={"calibration_pairs": 4})))
        threads[0].start()
        assert s_ready.wait(60)
        threads.append(threading.Thread(target=detector))
        threads[1].start()
        assert d_ready.wait(60)
        return holder["svc"]

    try:
        with bus.open_session(bus.client_of(conf.bus)) as client:
            yield conf, client, start
    finally:
        stop.set()
        for t in threads:
            if t.is_alive() or t.ident:
                t.join(30)


def wait_reports(col, n: int, timeout: float = 30.0) -> list:
    assert col.wait_for(lambda items: len(items) >= n, timeout), f"only {len(col.snapshot())} of {n} reports"
    return col.snapshot()


def test_reports_match_ground_truth(fleet, collect):
    conf, client, start = fleet
    svc = start()
    col = collect(client, keys.all_anomalies(conf.site), messages.AnomalyReport)
    robot = Robot(client, conf)
    gt: dict[int, bool] = {}
    t0 = 100.0
    for i in range(61):  # a query pass in real time: 3 s at 20 Hz poses, 5 Hz frames, an object in every other
        t = t0 + i / 20.0
        y = 0.5 * (i / 20.0)
        robot.pose(t, y)
        if i % 4 == 2:
            img = view(0.5 * ((i - 1) / 20.0 + 0.0))  # the view at the frame's stamp (just before this pose)
            k = i // 4
            tf = t0 + (i - 1) / 20.0
            with_obj = k % 2 == 1
            seq = robot.frame(tf, paste(img, OBJ) if with_obj else img)
            gt[seq] = with_obj
        time.sleep(0.05)
    # one report per frame — or, where the machine cannot keep up, a frame counted as dropped (newest wins)
    st = svc.stats["r1"]
    assert col.wait_for(lambda items: len(items) + st.drops >= len(gt), 30), (len(col.snapshot()), st.drops)
    reps = col.snapshot()
    robot.close()
    by_seq = {r.seq: r for r in reps}
    assert len(by_seq) == len(reps), "a frame was reported twice"
    assert set(by_seq) <= set(gt) and len(reps) + st.drops == len(gt), (sorted(by_seq), st.drops)
    assert {gt[seq] for seq in by_seq} == {True, False}, "frames with and without the object were reported"
    for seq, r in by_seq.items():
        with_obj = gt[seq]
        assert r.report.status == "ok", r.report.reason
        assert r.detector_id == "d1" and r.camera_pose is not None and r.intrinsics.width == 320
        assert r.reference_id.startswith("clean/r1/front/")
        if with_obj:
            assert any(_overlaps(g.bbox, OBJ) for g in r.report.regions), (seq, r.report.regions)
            assert r.query_jpeg[:2] == b"\xff\xd8" and r.reference_jpeg[:2] == b"\xff\xd8"
        else:
            assert r.report.regions == [] and r.query_jpeg == b""
        assert r.latency_ms > 0 and "store_wait_ms" in r.report.timings_ms and "pipeline_ms" in r.report.timings_ms


def test_the_method_the_store_calibrated_is_the_one_the_detector_runs(fleet, collect):
    """A camera whose clean run the homography method passes quietly: the store says so in its reply and
    the detector compares that camera's frames by the homography method (its regions score 0.5 here)."""
    conf, client, start = fleet
    start(factory=method_pipeline, store_factory=quiet_method_pipeline)
    col = collect(client, keys.all_anomalies(conf.site), messages.AnomalyReport)
    robot = Robot(client, conf)
    for i in range(41):
        robot.pose(100.0 + i / 20.0, 0.5 * i / 20.0)
    robot.frame(101.0, paste(view(0.5), OBJ))
    reps = wait_reports(col, 1)
    robot.close()
    rep = reps[0].report
    assert rep.status == "ok" and rep.regions, rep.reason
    assert any(_overlaps(r.bbox, OBJ) for r in rep.regions)
    assert {r.score for r in rep.regions} == {0.5}, "the detector did not run the store's method"


def test_method_preset_keeps_the_presets_method_whatever_the_store_says(router, write_fleet, tmp_path, collect):
    """``[detector] method = "preset"``: the store still calibrates the homography method for the camera, the
    detector compares by the preset's method all the same (its regions score 0.9 here)."""
    from detector import service
    from store import serve

    conf = write_fleet(router.endpoint, ["r1"], detector='delta = 0.2\nmethod = "preset"',
                       store="record_anomalies = false")
    run = write_clean_run(tmp_path / "clean.mcap", "r1", conf)
    stop, s_ready, d_ready = threading.Event(), threading.Event(), threading.Event()
    store = threading.Thread(target=serve.main, args=(conf, [run], stop), kwargs=dict(
        ready_event=s_ready, pipeline_factory=quiet_method_pipeline, serve_conf={"calibration_pairs": 4}))

    def detector() -> None:
        svc = service.DetectorService(conf, "d1", ["r1"], None, method_pipeline)
        with bus.open_session(bus.client_of(conf.bus)) as s:
            svc.run(s, stop, d_ready)

    det = threading.Thread(target=detector)
    try:
        store.start()
        assert s_ready.wait(60)
        det.start()
        assert d_ready.wait(60)
        with bus.open_session(bus.client_of(conf.bus)) as client:
            col = collect(client, keys.all_anomalies(conf.site), messages.AnomalyReport)
            robot = Robot(client, conf)
            for i in range(41):
                robot.pose(100.0 + i / 20.0, 0.5 * i / 20.0)
            robot.frame(101.0, paste(view(0.5), OBJ))
            rep = wait_reports(col, 1)[0].report
            robot.close()
    finally:
        stop.set()
        for t in (store, det):
            if t.ident:
                t.join(30)
    assert rep.status == "ok" and rep.regions and {r.score for r in rep.regions} == {0.9}


def _overlaps(a, b) -> bool:
    return min(a[2], b[2]) > max(a[0], b[0]) and min(a[3], b[3]) > max(a[1], b[1])


def test_bad_input_is_counted_reported_and_survived(fleet, collect):
    conf, client, start = fleet
    svc = start()
    col = collect(client, keys.all_anomalies(conf.site), messages.AnomalyReport)
    robot = Robot(client, conf)
    img = view(1.0)
    robot.frame(100.0, img)  # before any pose: cannot_compare, "no pose"
    wait_reports(col, 1)
    for i in range(41):
        robot.pose(100.0 + i / 20.0, 0.5 * i / 20.0)
    client.put(keys.image(conf.site, "r1", "front"), b"\x93garbage")  # not a Frame
    client.put(keys.pose(conf.site, "r1"), b"not msgpack at all")  # not a PoseMsg
    client.put(keys.image(conf.site, "r1", "front"),  # a frame of r2 on r1's key
               messages.encode(messages.Frame("r2", "front", 101.0, 0, "jpeg", 320, 240, b"")))
    robot.frame(101.0, None, data=b"\xff\xd8 not really a jpeg")  # corrupt JPEG
    wait_reports(col, 2)  # reported against the poses so far, before the next one arrives
    robot.pose(104.0, 9.0)  # far from every reference (the clean run covers y ≤ 3 m)
    robot.frame(104.0, img)
    wait_reports(col, 3)
    robot.frame(101.5, view(0.75))  # and a good one still works
    reps = wait_reports(col, 4)
    reasons = [r.report.reason for r in reps]
    assert "no pose received yet" in reasons[0]
    assert any("corrupt image: JPEG data is corrupt" in x for x in reasons)  # seen in its header, not decoded
    assert any("no reference within" in x for x in reasons)
    assert reps[-1].report.status == "ok"
    st = svc.stats["r1"]
    assert st.errors >= 3 and st.cannot_compare == 3
    robot.close()


def test_a_decompression_bomb_or_a_foreign_size_is_refused_from_its_header(fleet, collect):
    """Issue 11: a 16000×12000 PNG (560 KB) was a 6 GB allocation in the service. Now its header is read
    first: a cannot-compare report naming the pixel cap, counted, and the next good frame is served."""
    from test_faults import png_bomb

    conf, client, start = fleet
    svc = start()
    col = collect(client, keys.all_anomalies(conf.site), messages.AnomalyReport)
    robot = Robot(client, conf)
    for i in range(41):
        robot.pose(100.0 + i / 20.0, 0.5 * i / 20.0)
    data = png_bomb(16000, 12000)
    t0 = time.monotonic()
    # honest about its size: refused against the camera's intrinsics (320×240) ...
    robot.img_pub.put(messages.encode(messages.Frame("r1", "front", 101.0, 50, "png", 16000, 12000, data)))
    wait_reports(col, 1)  # (one at a time: the service keeps only the newest waiting frame)
    # ... lying about it: refused from its PNG header, over the pixel cap
    robot.img_pub.put(messages.encode(messages.Frame("r1", "front", 101.1, 51, "png", 320, 240, data)))
    reps = wait_reports(col, 2)
    assert time.monotonic() - t0 < 10
    assert all(r.report.status == "cannot_compare" and "rejected image" in r.report.reason for r in reps)
    assert "intrinsics are 320×240" in reps[0].report.reason and "pixel cap" in reps[1].report.reason
    robot.frame(101.5, view(0.75))  # and a good one still works
    reps = wait_reports(col, 3)
    assert reps[-1].report.status == "ok"
    assert svc.stats["r1"].cannot_compare == 2
    robot.close()


def test_flood_keeps_memory_bounded_and_counts_drops(fleet, collect):
    conf, client, start = fleet
    svc = start(factory=slow_pipeline)  # 0.2 s per comparison
    col = collect(client, keys.all_anomalies(conf.site), messages.AnomalyReport)
    stats = collect(client, keys.all_stats(conf.site), messages.Stats)
    robot = Robot(client, conf)
    for i in range(61):
        robot.pose(100.0 + i / 20.0, 0.5 * i / 20.0)
    jpeg = cv2.imencode(".jpg", view(0.5))[1].tobytes()
    for k in range(200):  # 200 frames as fast as the bus takes them
        robot.frame(100.0 + 1.0 + k * 1e-3, None, data=jpeg)
    st = svc.stats["r1"]
    wait_until(lambda: st.frames >= 200, 10, "all 200 frames to arrive")
    assert st.frames == 200
    assert col.wait_for(lambda items: len(items) >= 1, 10)
    assert stats.wait_for(lambda items: any(s.drops > 100 for s in items), 10)
    # every frame is accounted for: reported, dropped (newest wins), or still the one waiting
    wait_until(lambda: st.reports + st.drops + sum(len(c.mailbox) for c in svc.cams.values()) >= 199, 10,
               "every frame to be reported or counted as dropped")
    assert st.drops >= 150 and st.reports <= 50
    robot.close()


def test_config_errors(router, write_fleet):
    from detector import service

    conf = write_fleet(router.endpoint, ["r1"])
    with pytest.raises(ConfigError, match="robot 'r9' is not in the config"):
        service.DetectorService(conf, "d1", ["r9"])
    with pytest.raises(ConfigError, match="detector id"):
        service.DetectorService(conf, "bad/id")
    with pytest.raises(ConfigError, match="unknown setting 'nope'"):
        service.DetectorService(conf, "d1", service_conf={"nope": 1})
    with pytest.raises(ConfigError, match=r"detect-service.confirm_keypoints = 'all'; expected an integer ≥ 0"):
        service.DetectorService(conf, "d1", service_conf={"confirm_keypoints": "all"})
    import msgspec

    cam = msgspec.structs.replace(conf.robots[0].cameras[0], calibration="missing-calib.json")
    bad = msgspec.structs.replace(conf, robots=[msgspec.structs.replace(conf.robots[0], cameras=[cam])])
    with pytest.raises(ConfigError, match="robot 'r1' camera .*missing-calib.json"):
        service.DetectorService(bad, "d1", ["r1"])


def test_cli_config_errors_exit_non_zero(tmp_path, capsys):
    from fleetwatch.cli import main

    assert main(["detect-service", "--config", str(tmp_path / "missing.toml")]) == 2
    assert "cannot read config" in capsys.readouterr().err
    bad = tmp_path / "fleet.toml"
    bad.write_text('site = "x"\nrobots = []\n[detector]\nrobots = ["r1"]\n')
    assert main(["detect-service", "--config", str(bad)]) == 2
    assert "detector.robots names 'r1'" in capsys.readouterr().err


def test_rendezvous_assignment_is_deterministic_and_moves_only_a_leavers_robots():
    from detector.service import assign, rendezvous_owner

    robots = [f"r{i}" for i in range(40)]
    three = assign(robots, ["d1", "d2", "d3"])
    assert sorted(sum(three.values(), [])) == sorted(robots) and all(three.values())
    assert assign(robots, ["d3", "d1", "d2"]) == three  # order of discovery does not matter
    two = assign(robots, ["d1", "d2"])
    for d in ("d1", "d2"):
        assert set(three[d]) <= set(two[d])  # only d3's robots moved
    assert rendezvous_owner("r1", []) is None
    assert np.isclose(len(two["d1"]) / 40, 0.5, atol=0.25)


def test_cli_without_a_router_says_what_to_start(write_fleet, tmp_path, capsys, dead_endpoint):
    from fleetwatch.cli import main

    write_fleet(dead_endpoint, ["r1"])  # nobody listens there
    assert main(["detect-service", "--config", str(tmp_path / "fleet.toml")]) == 2
    assert "cannot join the bus" in capsys.readouterr().err
