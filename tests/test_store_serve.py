"""The reference store: keyframes placed by pose, lookup over the bus, refusals, caches, bad queries."""

from __future__ import annotations

import threading

import msgspec
import numpy as np
import pytest
from conftest import MethodPipeline, base_pose, diff_pipeline, wait_until, write_clean_run

from fleet import bus, keys, messages
from fleet.geometry import Pose


@pytest.fixture
def served(router, write_fleet, tmp_path):
    """A store serving one clean run of the corridor on the router (in a thread), and a client session."""
    from store import serve

    conf = write_fleet(router.endpoint, ["r1"], store="record_anomalies = false")
    run = write_clean_run(tmp_path / "clean.mcap", "r1", conf)
    stop, ready = threading.Event(), threading.Event()
    t = threading.Thread(target=serve.main, args=(conf, [run], stop),
                         kwargs=dict(ready_event=ready, pipeline_factory=diff_pipeline,
                                     serve_conf={"calibration_pairs": 4}))
    t.start()
    try:
        assert ready.wait(60), "store did not become ready"
        with bus.open_session(bus.client_of(conf.bus)) as client:
            yield conf, client, run
    finally:
        stop.set()
        t.join(30)
    assert not t.is_alive()


def camera_pose(conf, y: float) -> Pose:
    return base_pose(y).compose(conf.robot("r1").cameras[0].extrinsics)


def ask(client, conf, payload: bytes):
    replies = list(client.get(keys.store_reference(conf.site), payload=payload, timeout=10))
    assert len(replies) == 1
    return replies[0]


def query(conf, y: float, **kw) -> bytes:
    return messages.encode(messages.ReferenceQuery("r1", "front", camera_pose(conf, y), backend="orb", **kw))


def test_load_run_places_keyframes_by_interpolated_pose_and_extrinsics(router, write_fleet, tmp_path):
    from store.serve import load_run

    conf = write_fleet(router.endpoint, ["r1"])
    frames = load_run(write_clean_run(tmp_path / "c.mcap", "r1", conf), conf)
    assert len(frames) == 30  # 6 s at 5 Hz
    for f in frames:
        y = 0.5 * (f.stamp - 100.0)
        want = camera_pose(conf, y)
        assert np.allclose(f.camera_pose.position, want.position, atol=1e-6)
        assert np.allclose(f.camera_pose.forward_axis(), [1.0, 0.0, 0.0], atol=1e-6)  # looks along base +x


def test_lookup_by_pose_returns_nearest_admissible_candidates(served):
    conf, client, _ = served
    rep = ask(client, conf, query(conf, 1.23, top_k=3, max_distance=0.5))
    assert rep.ok is not None
    r = messages.decode(rep.ok.payload.to_bytes(), messages.ReferenceReply)
    assert len(r.candidates) == 3 and not r.reason
    d = [c.distance for c in r.candidates]
    assert d == sorted(d) and d[0] < 0.06  # keyframes every 0.1 m: the nearest is ≤ 0.05 m away
    assert abs(r.candidates[0].camera_pose.position[1] - 1.23) < 0.06
    assert r.candidates[0].features is not None and r.candidates[0].features.backend == "orb"
    assert r.candidates[0].jpeg[:2] == b"\xff\xd8"
    assert r.delta is not None and 0.0 <= r.delta < 1.0  # self-calibrated from the clean run
    assert r.eps is not None and r.eps > 0  # DBSCAN eps calibrated once for the camera, sent with Δ


def test_lookup_refuses_beyond_distance_and_angle_limits(served):
    conf, client, _ = served
    far = ask(client, conf, query(conf, 9.0, max_distance=1.0))
    r = messages.decode(far.ok.payload.to_bytes(), messages.ReferenceReply)
    assert r.candidates == [] and "no reference within 1.0 m" in r.reason and "nearest is" in r.reason
    # the same place, looking backwards: the optical axes are 180° apart
    back = camera_pose(conf, 1.0).compose(Pose((0, 0, 0), (0.0, 1.0, 0.0, 0.0)))
    q = messages.ReferenceQuery("r1", "front", back, backend="orb")
    r = messages.decode(ask(client, conf, messages.encode(q)).ok.payload.to_bytes(), messages.ReferenceReply)
    assert r.candidates == [] and "30.0°" in r.reason
    q = messages.ReferenceQuery("r1", "rear", camera_pose(conf, 1.0))
    r = messages.decode(ask(client, conf, messages.encode(q)).ok.payload.to_bytes(), messages.ReferenceReply)
    assert r.candidates == [] and "camera 'rear'" in r.reason


def test_malformed_query_gets_an_error_reply_and_the_store_keeps_serving(served):
    conf, client, _ = served
    for junk in (b"", b"\x00garbage", messages.encode(messages.PoseMsg("r1", 0.0, 0, Pose()))):
        rep = ask(client, conf, junk)
        assert rep.ok is None and b"malformed ReferenceQuery" in rep.err.payload.to_bytes()
    rep = ask(client, conf, query(conf, 0.5))
    assert rep.ok is not None


def test_concurrent_queries_from_several_clients(served):
    conf, client, _ = served
    results: list[int] = []

    def worker(y: float) -> None:
        with bus.open_session(bus.client_of(conf.bus)) as c:
            for k in range(5):
                r = messages.decode(ask(c, conf, query(conf, y + 0.1 * k)).ok.payload.to_bytes(),
                                    messages.ReferenceReply)
                results.append(len(r.candidates))

    ts = [threading.Thread(target=worker, args=(0.2 * i,)) for i in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(60)
    assert results == [3] * 20


def test_calibration_queryable_and_caches_survive_a_restart(served):
    conf, client, run = served
    replies = list(client.get(keys.store_calibration(conf.site),
                              payload=msgspec.msgpack.encode({"camera": "front"}), timeout=10))
    cal = msgspec.msgpack.decode(replies[0].ok.payload.to_bytes())
    assert set(cal) == {"front"} and cal["front"]["backend"] == "orb" and 0 <= cal["front"]["delta"] < 1
    # DBSCAN's eps is calibrated once per camera and stored beside Δ, with the pairs and the rule used
    assert cal["front"]["version"] == 3 and cal["front"]["eps"] > 0 and len(cal["front"]["pairs"]) == 4
    assert cal["front"]["pair_rule"].startswith(("pairs chosen by pose", "pairs of frames i, i+1"))
    feats = list(run.parent.glob("clean.mcap.features-orb-*.msgpack"))
    calib = list(run.parent.glob("clean.mcap.calib-orb-*.json"))
    assert len(feats) == 1 and len(calib) == 1
    # a second store on the same run reads the caches instead of extracting
    from store.serve import ReferenceStore, load_run

    class Counting:
        def __init__(self):
            self.inner = diff_pipeline()
            self.backend = self.inner.backend
            self.n = 0

        def extract(self, img):
            self.n += 1
            return self.inner.extract(img)

    pipe = Counting()
    st = ReferenceStore(load_run(run, conf), conf, {"calibration_pairs": 4}, lambda name: pipe)
    st.prepare("orb")
    assert pipe.n == 0
    assert st.calibration("front", "orb").delta == pytest.approx(cal["front"]["delta"])


def test_each_camera_gets_the_method_its_clean_run_supports(router, write_fleet, tmp_path):
    """The store's calibration runs the homography method over the camera's clean pairs: quiet there → that
    camera's detectors are told to use it (``ReferenceReply.method``); loud → the preset's method."""
    from store.serve import ReferenceStore, load_run

    conf = write_fleet(router.endpoint, ["r1"], store="record_anomalies = false")
    run = write_clean_run(tmp_path / "clean.mcap", "r1", conf)
    for clean_regions, want in ((0, "homography"), (1, ""), (3, "")):
        pipe = MethodPipeline(clean_regions)
        st = ReferenceStore(load_run(run, conf), conf, {"calibration_pairs": 4, "method_pairs": 4, "cache": False},
                            lambda name, pipe=pipe: pipe)
        cal = st.calibration("front", "orb")
        assert cal.method == want and cal.method_pairs == 4 and cal.method_false == clean_regions, cal.method_why
        assert pipe.methods == ["homography"] * 4
        reply = st.answer(messages.ReferenceQuery("r1", "front", camera_pose(conf, 1.0), backend="orb"))
        assert reply.candidates and reply.method == want
        assert messages.decode(messages.encode(reply), messages.ReferenceReply).method == want  # on the wire
    # switched off, or a pipeline of another method (the paper's, a test double): no check, no switch
    pipe = MethodPipeline(0)
    st = ReferenceStore(load_run(run, conf), conf, {"calibration_pairs": 4, "cache": False, "method_check": False},
                        lambda name: pipe)
    assert st.calibration("front", "orb").method == "" and pipe.methods == []
    st = ReferenceStore(load_run(run, conf), conf, {"calibration_pairs": 4, "cache": False}, diff_pipeline)
    assert st.calibration("front", "orb").method == ""


def test_missing_run_is_a_clear_error(router, write_fleet, tmp_path):
    from store.serve import StoreError, load_run

    conf = write_fleet(router.endpoint, ["r1"])
    with pytest.raises(StoreError, match="does not exist"):
        load_run(tmp_path / "nope.mcap", conf)


def _reports_on_disk(root) -> int:
    """Reports the store's recorder has flushed so far (its file is complete up to the last flush)."""
    from store import mcap_io

    files = list((root / "runs").glob("anomalies-*.mcap"))
    try:
        return sum(1 for f in files for _ in mcap_io.read_raw(f, kinds=("report",)))
    except mcap_io.McapFormatError:  # the header is not flushed yet
        return 0


def test_store_records_every_anomaly_report_it_hears(router, write_fleet, tmp_path):
    import zenoh

    from fleet.report import Region, Report
    from store import serve
    from store.mcap_io import read_messages

    conf = write_fleet(router.endpoint, ["r1"])  # store.record_anomalies defaults to true
    run = write_clean_run(tmp_path / "clean.mcap", "r1", conf, duration=2.0)
    stop, ready = threading.Event(), threading.Event()
    t = threading.Thread(target=serve.main, args=(conf, [run], stop),
                         kwargs=dict(ready_event=ready, pipeline_factory=diff_pipeline))
    t.start()
    try:
        assert ready.wait(60)
        with bus.open_session(bus.client_of(conf.bus)) as client:
            pub = client.declare_publisher(keys.anomalies(conf.site, "r1", "front"),
                                           congestion_control=zenoh.CongestionControl.BLOCK)
            wait_until(lambda: pub.matching_status.matching, 15, "the store's recorder to subscribe")
            region = Region(kind="added", source="segment", bbox=(1, 2, 30, 40), score=0.8)
            for seq in range(5):
                rep = messages.AnomalyReport("r1", "front", 100.0 + seq, seq, "d1", Report("ok", regions=[region]))
                pub.put(messages.encode(rep))
            pub.put(b"garbage")  # counted and skipped by the recorder, not fatal
            wait_until(lambda: _reports_on_disk(tmp_path) >= 5, 15, "the recorder to flush the reports")
            pub.undeclare()
    finally:
        stop.set()
        t.join(30)
    files = list((tmp_path / "runs").glob("anomalies-*.mcap"))
    assert len(files) == 1
    got = [m for m in read_messages(files[0]) if isinstance(m, messages.AnomalyReport)]
    assert [m.seq for m in got] == [0, 1, 2, 3, 4] and got[0].report.regions[0].bbox == (1, 2, 30, 40)


def test_cli_store_serve_errors(router, write_fleet, tmp_path, capsys):
    from fleetwatch.cli import main

    write_fleet(router.endpoint, ["r1"])
    cfg = str(tmp_path / "fleet.toml")
    assert main(["store", "serve", "--config", cfg, "--run", str(tmp_path / "missing.mcap")]) == 1
    assert "does not exist" in capsys.readouterr().err
    assert main(["store", "serve", "--config", cfg]) == 2  # no run given, none in store.runs
    assert "no clean run given" in capsys.readouterr().err
