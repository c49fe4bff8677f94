"""The monitor without a browser: geometry, merging, the database's refusals, the HTTP API and the bus."""

from __future__ import annotations

import http.cookiejar
import json
import math
import queue
import sqlite3
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from conftest import open_router

from fleet import keys, messages
from fleet.config import BusConf, CameraConf, FleetConfig, MonitorConf, RobotConf
from fleet.geometry import Pose
from fleet.report import Region, Report
from monitor import incidents as inc
from monitor import server
from monitor import synthetic as syn
from monitor.db import Conflict, Database, DatabaseError, NotFound

SITE = "mon"
CONF = dict(server.default_conf)


def put_report(session, key: str, data: bytes) -> None:
    """Reports travel with congestion control BLOCK, as the detector service sends them (DROP loses bursts)."""
    import zenoh

    session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)


def _db(tmp_path: Path, name: str = "m.sqlite") -> Database:
    return Database.open(tmp_path / name)


# ------------------------------------------------------------------------------------------ geometry
def test_ground_plane_estimate_lands_at_the_objects_foot():
    box = syn.Box(3.0, 1.0, size=0.4)
    base = syn.base_pose(0.0, 1.0, 0.0)  # looking along +x at the box 3 m ahead
    cam = syn.camera_pose(base)
    bbox, _ = syn.project_box(box, cam)
    o, d = inc.pixel_ray(cam, syn.INTRINSICS, (bbox[0] + bbox[2]) / 2, bbox[3])
    g, clamped = inc.ground_point(o, d, 15.0)
    assert not clamped
    # the bbox bottom is the near edge of the footprint: 0.2 m in front of the centre
    assert g[0] == pytest.approx(2.8, abs=0.08) and g[1] == pytest.approx(1.0, abs=0.05) and g[2] == 0.0


def test_ground_plane_clamps_rays_that_never_reach_the_floor():
    cam = syn.camera_pose(syn.base_pose(1.0, 2.0, math.pi / 2))  # looking along +y
    o, d = inc.pixel_ray(cam, syn.INTRINSICS, 320, 100)  # above the horizon
    g, clamped = inc.ground_point(o, d, 10.0)
    assert clamped
    assert math.hypot(g[0] - o[0], g[1] - o[1]) == pytest.approx(10.0)
    assert g[1] > o[1] + 9.9  # along the viewing direction


def test_triangulation_recovers_the_point_and_refuses_a_short_baseline():
    p = np.array([2.0, 1.0, 0.3])
    origins = np.array([[0.0, 0.0, 1.2], [0.0, 2.0, 1.2], [1.0, -1.0, 1.0]])
    dirs = (p - origins) / np.linalg.norm(p - origins, axis=1, keepdims=True)
    got = inc.triangulate(origins, dirs, 0.3, 3.0, 0.5)
    assert got is not None and np.allclose(got, p, atol=1e-6)
    near = origins[:1] + np.array([[0.0, 0.0, 0.0], [0.0, 0.05, 0.0]])
    d2 = (p - near) / np.linalg.norm(p - near, axis=1, keepdims=True)
    assert inc.triangulate(near, d2, 0.3, 3.0, 0.5) is None  # 5 cm baseline: depth undetermined
    # rays that do not meet (one points away) are refused rather than averaged into nonsense
    bad = dirs.copy()
    bad[1] = -bad[1]
    assert inc.triangulate(origins, bad, 0.3, 3.0, 0.5) is None


# ------------------------------------------------------------------------------------------ merging
def _patrol(builder, robot: str, boxes, n: int, t0: float = 1000.0, phase: float = 0.0, seq0: int = 0, **kw):
    events = []
    for i in range(n):
        base = syn.orbit(0.0, 0.0, 4.0, i * 2.0, period=60.0, phase=phase)
        events += builder.add_report(syn.make_report(robot, "front", seq0 + i, t0 + i, base, boxes, **kw))
    return events


def test_sightings_from_frames_and_robots_merge_into_one_triangulated_incident(tmp_path):
    with _db(tmp_path) as db:
        b = inc.IncidentBuilder(db, CONF)
        box = syn.Box(0.0, 0.0, label="box")
        ev = _patrol(b, "r1", [box], 4) + _patrol(b, "r2", [box], 3, phase=2.0, seq0=100)
        assert len(ev) == 7
        incs = db.incidents()
        assert len(incs) == 1
        i = incs[0]
        assert i["n_sightings"] == 7 and i["robots"] == ["r1", "r2"] and i["cameras"] == ["r1/front", "r2/front"]
        assert i["kind"] == "added" and i["label"] == "box" and i["method"] == "triangulated"
        # the box's centre is (0, 0, 0.25)
        assert math.hypot(i["position"]["x"], i["position"]["y"]) < 0.15
        assert i["position"]["z"] == pytest.approx(0.25, abs=0.15)
        assert i["first_stamp"] == 1000.0 and i["last_stamp"] == 1003.0
        # best view = highest score (ties: largest box)
        sightings = db.sightings(i["id"])
        def view(s):
            return s["score"], (s["bbox"][2] - s["bbox"][0]) * (s["bbox"][3] - s["bbox"][1])

        chosen = next(s for s in sightings if s["id"] == i["best"]["sighting_id"])
        assert view(chosen) == max(view(s) for s in sightings)


def test_kinds_and_distant_places_stay_separate_incidents(tmp_path):
    with _db(tmp_path) as db:
        b = inc.IncidentBuilder(db, CONF)
        _patrol(b, "r1", [syn.Box(0.0, 0.0), syn.Box(0.0, 0.0, kind="missing")], 2)
        _patrol(b, "r1", [syn.Box(0.0, 0.0, source="cluster")], 1, seq0=10)  # found by a cluster: still "added"
        b2 = syn.Box(6.0, 0.0)
        b2_base = syn.base_pose(2.0, 0.0, 0.0)
        b.add_report(syn.make_report("r1", "front", 50, 2000.0, b2_base, [b2]))
        incs = sorted(db.incidents(), key=lambda i: i["id"])
        assert [(i["kind"], i["n_sightings"]) for i in incs] == [("added", 3), ("missing", 2), ("added", 1)]
        assert incs[0]["sources"] == ["cluster", "segment"]
        assert incs[2]["method"] == "ground" and incs[2]["position"]["x"] == pytest.approx(5.8, abs=0.15)


def test_reports_without_pose_merge_by_image_overlap_and_say_unlocated(tmp_path):
    with _db(tmp_path) as db:
        b = inc.IncidentBuilder(db, CONF)
        base = syn.base_pose(0.0, 0.0, 0.0)
        for i in range(3):
            b.add_report(syn.make_report("r1", "front", i, 10.0 + i, base, [syn.Box(3.0, 0.0)], located=False))
        b.add_report(syn.make_report("r1", "front", 9, 100.0, base, [syn.Box(3.0, 0.0)], located=False))  # much later
        incs = sorted(db.incidents(), key=lambda i: i["id"])
        assert [(i["method"], i["n_sightings"], i["position"]) for i in incs] == [("unlocated", 3, None),
                                                                                  ("unlocated", 1, None)]


def test_stored_images_per_incident_are_bounded(tmp_path):
    conf = dict(CONF, keep_images=5)
    rng = np.random.default_rng(3)
    with _db(tmp_path) as db:
        b = inc.IncidentBuilder(db, conf)
        for k in range(40):  # the best view changes now and then
            base = syn.orbit(0.0, 0.0, 4.0, k * 0.5, period=60.0)
            b.add_report(syn.make_report("r1", "front", k, 1000.0 + k, base, [syn.Box(0.0, 0.0)],
                                         score=float(rng.uniform(0.1, 0.9))))
            (i,) = db.incidents()
            s = db.sightings(i["id"])
            ids = sorted(x["id"] for x in s)
            expected = {ids[0], i["best"]["sighting_id"], *ids[-3:]}
            assert {x["id"] for x in s if x["query_url"]} == expected
            assert {x["id"] for x in s if x["frame_url"]} == expected
            assert db.query("SELECT COUNT(*) FROM frames")[0][0] == len(expected)
        assert len(s) == 40
        with_crops = expected
        jpg = db.image(i["best"]["sighting_id"], "query")
        assert jpg[:2] == b"\xff\xd8"
        with pytest.raises(NotFound):
            db.image(min(set(x["id"] for x in s) - set(with_crops)), "frame")


def test_sighting_history_per_incident_is_bounded_but_counted(tmp_path):
    conf = dict(CONF, keep_images=3, keep_sightings=6)
    rng = np.random.default_rng(5)
    with _db(tmp_path) as db:
        b = inc.IncidentBuilder(db, conf)
        for k in range(30):
            base = syn.orbit(0.0, 0.0, 4.0, k * 0.5, period=60.0)
            b.add_report(syn.make_report("r1", "front", k, 1000.0 + k, base, [syn.Box(0.0, 0.0)],
                                         score=float(rng.uniform(0.1, 0.9))))
        (i,) = db.incidents()
        ids = sorted(x["id"] for x in db.sightings(i["id"]))
        assert i["n_sightings"] == 30 and i["first_stamp"] == 1000.0 and i["last_stamp"] == 1029.0
        assert ids[0] == 1 and i["best"]["sighting_id"] in ids and ids[-4:] == [27, 28, 29, 30]
        assert len(ids) <= 6
        assert db.query("SELECT COUNT(*) FROM crops")[0][0] <= 3
        assert db.query("SELECT COUNT(*) FROM crops WHERE sighting_id NOT IN (SELECT id FROM sightings)")[0][0] == 0
        assert db.query("SELECT COUNT(*) FROM frames")[0][0] <= 3


def test_a_schema_1_database_is_migrated_to_kind_and_source(tmp_path):
    """A database written before the vocabulary split (sighting kind segment | cluster | missing, incident
    region_kinds) reads back in the new words, with nothing else changed."""
    with _db(tmp_path) as db:
        b = inc.IncidentBuilder(db, CONF)
        _patrol(b, "r1", [syn.Box(0.0, 0.0), syn.Box(0.0, 0.0, kind="missing", source="unknown")], 2)
        _patrol(b, "r1", [syn.Box(0.0, 0.0, source="cluster")], 1, seq0=10)
        want = [(i, db.sightings(i["id"])) for i in db.incidents()]
    # turn the file into what schema 1 wrote
    conn = sqlite3.connect(tmp_path / "m.sqlite")
    conn.execute("UPDATE sightings SET kind=source WHERE kind='added'")
    conn.execute("ALTER TABLE sightings DROP COLUMN source")
    conn.execute("ALTER TABLE incidents RENAME COLUMN sources TO region_kinds")
    for iid, kind in conn.execute("SELECT id, kind FROM incidents").fetchall():
        old = ["missing"] if kind == "missing" else sorted(
            {r[0] for r in conn.execute("SELECT kind FROM sightings WHERE incident_id=?", (iid,))})
        conn.execute("UPDATE incidents SET region_kinds=? WHERE id=?", (json.dumps(old), iid))
    for fid, regions in conn.execute("SELECT id, regions FROM frames").fetchall():
        v1 = [{k: v for k, v in {**r, "kind": r["source"] if r["kind"] == "added" else r["kind"]}.items()
               if k != "source"} for r in json.loads(regions)]
        conn.execute("UPDATE frames SET regions=? WHERE id=?", (json.dumps(v1), fid))
    conn.execute("UPDATE meta SET value='1' WHERE key='schema_version'")
    conn.commit()
    conn.close()
    with _db(tmp_path) as db:
        got = [(i, db.sightings(i["id"])) for i in db.incidents()]
        assert db.query("SELECT value FROM meta WHERE key='schema_version'") == [("2",)]
    assert [i["sources"] for i, _ in got] == [["cluster", "segment"], ["unknown"]]
    assert {(s["kind"], s["source"]) for _, ss in got for s in ss} == {
        ("added", "segment"), ("added", "cluster"), ("missing", "unknown")}
    assert all({r["kind"] for s in ss for r in s["frame_regions"]} <= {"added", "missing"} for _, ss in got)
    assert got == want


def test_bad_regions_are_rejected_with_a_reason(tmp_path):
    with _db(tmp_path) as db:
        b = inc.IncidentBuilder(db, CONF)
        rep = syn.make_report("r1", "front", 1, 1.0, syn.base_pose(0, 0, 0), [syn.Box(3.0, 0.0)], images=False)
        bad = Report(status="ok", regions=[Region(kind="added", source="segment", bbox=(50, 50, 40, 60), score=0.5)],
                     image_size=(640, 480))
        with pytest.raises(inc.ReportError, match="empty"):
            b.add_report(messages.AnomalyReport(**{**{f: getattr(rep, f) for f in rep.__struct_fields__},
                                                   "report": bad}))
        nanpose = Pose((float("nan"), 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        with pytest.raises(inc.ReportError, match="non-finite"):
            b.add_report(messages.AnomalyReport(**{**{f: getattr(rep, f) for f in rep.__struct_fields__},
                                                   "camera_pose": nanpose}))
        assert db.incidents() == []


def test_operator_actions_are_recorded_and_checked(tmp_path):
    with _db(tmp_path) as db:
        b = inc.IncidentBuilder(db, CONF)
        _patrol(b, "r1", [syn.Box(0.0, 0.0)], 1)
        (i,) = db.incidents()
        assert db.apply_action(i["id"], "ack", "ana", "looking")["state"] == "acknowledged"
        with pytest.raises(Conflict):
            db.apply_action(i["id"], "ack")
        assert db.apply_action(i["id"], "dismiss")["state"] == "dismissed"
        # a dismissed incident seen again keeps its state (it was a false alarm) but records the sighting
        _patrol(b, "r1", [syn.Box(0.0, 0.0)], 1, seq0=5, t0=1005.0)
        j = db.incident(i["id"])
        assert j["state"] == "dismissed" and j["n_sightings"] == 2
        assert [a["action"] for a in db.actions(i["id"])] == ["ack", "dismiss"]
        assert db.actions(i["id"])[0]["operator"] == "ana"
        with pytest.raises(NotFound):
            db.apply_action(999, "ack")
        with pytest.raises(ValueError, match="unknown action"):
            db.apply_action(i["id"], "delete")


# ------------------------------------------------------------------------------------------ database refusals
def test_corrupt_database_is_refused_and_left_untouched(tmp_path):
    p = tmp_path / "monitor.sqlite"
    content = b"not a database, but someone's precious bytes\n" * 200
    p.write_bytes(content)
    with pytest.raises(DatabaseError) as e:
        Database.open(p)
    assert str(p) in str(e.value) and "untouched" in str(e.value)
    assert p.read_bytes() == content
    assert sorted(x.name for x in tmp_path.iterdir()) == ["monitor.sqlite"]  # no -wal / -shm created beside it


def test_foreign_sqlite_file_is_refused(tmp_path):
    p = tmp_path / "other.sqlite"
    with sqlite3.connect(p) as c:
        c.execute("CREATE TABLE accounts (id INTEGER)")
    before = p.read_bytes()
    with pytest.raises(DatabaseError, match="not a fleetwatch monitor database"):
        Database.open(p)
    assert p.read_bytes() == before


def test_locked_database_is_refused_with_a_clear_error(tmp_path):
    p = tmp_path / "monitor.sqlite"
    Database.open(p).close()
    other = sqlite3.connect(p, isolation_level=None)
    try:
        other.execute("PRAGMA locking_mode=EXCLUSIVE")
        other.execute("BEGIN EXCLUSIVE")
        with pytest.raises(DatabaseError, match="locked by another process") as e:
            Database.open(p, timeout=0.2)
        assert str(p) in str(e.value)
    finally:
        other.execute("ROLLBACK")
        other.close()
    with Database.open(p) as db:  # usable again once the other process lets go
        assert db.incidents() == []


def test_cli_exits_non_zero_naming_the_corrupt_file(tmp_path, dead_endpoint):
    cfg = tmp_path / "fleet.toml"
    cfg.write_text(
        f'site = "{SITE}"\n[bus]\nmode = "router"\nlisten = ["{dead_endpoint}"]\n'
        '[[robots]]\nrobot_id = "r1"\n  [[robots.cameras]]\n  name = "front"\n'
        '  intrinsics = { width = 640, height = 480, fx = 500.0, fy = 500.0, cx = 320.0, cy = 240.0 }\n'
    )
    bad = tmp_path / "broken.sqlite"
    bad.write_bytes(b"\x00garbage" * 100)
    r = subprocess.run([sys.executable, "-m", "fleetwatch", "monitor", "--config", str(cfg), "--db", str(bad),
                        "--port", "0"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert str(bad) in r.stderr and "untouched" in r.stderr
    assert bad.read_bytes() == b"\x00garbage" * 100


# ------------------------------------------------------------------------------------------ live service
def fleet_conf(endpoint: str, http_port: int, db: Path, robots=("r1", "r2")) -> FleetConfig:
    return FleetConfig(
        site=SITE,
        robots=[RobotConf(r, [CameraConf("front", syn.INTRINSICS, syn.EXTRINSICS)]) for r in robots],
        bus=BusConf(mode="router", listen=[endpoint]),
        monitor=MonitorConf(port=http_port, database=str(db)),
    )


def get(url: str):
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


# the operator's session: a cookie jar and the session's CSRF token (set by ``login``)
_JAR = http.cookiejar.CookieJar()
_OPENER = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(_JAR))
_CSRF: dict[str, str] = {}


def post(url: str, body: bytes = b"", headers: dict[str, str] | None = None):
    h = {"Content-Type": "application/json", "X-CSRF-Token": _CSRF.get("token", ""), **(headers or {})}
    req = urllib.request.Request(url, data=body, method="POST", headers=h)
    try:
        with _OPENER.open(req, timeout=5) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def login(base: str, token: str, operator: str = "ana") -> None:
    """Log in as ``operator`` with the monitor's one-time token (the link it prints); keeps the CSRF token."""
    st, d = post(base + "/api/login", json.dumps({"operator": operator, "password": token}).encode())
    assert st == 200 and d["operator"] == operator, d
    _CSRF["token"] = d["csrf"]


def split_url(printed: str) -> tuple[str, str]:
    """The monitor's printed link ``http://host:port/#token=T`` → (base URL without the slash, token)."""
    base, _, frag = printed.partition("#token=")
    return base.rstrip("/"), frag


def wait_for(fn, timeout: float = 5.0, what: str = "condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = fn()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """A router session (the test's side of the bus) and the monitor running in a thread, both on ports the
    system picks (bound, never probed) and read back."""
    with open_router() as router:
        conf = fleet_conf(router.endpoint, 0, tmp_path_factory.mktemp("mon") / "m.sqlite")
        session = router.session
        stop, ready, url = threading.Event(), threading.Event(), queue.Queue()
        th = threading.Thread(target=server.main, args=(conf, stop, ready), kwargs={"url_out": url}, daemon=True)
        th.start()
        try:
            assert ready.wait(20), "monitor did not start"
            base, token = split_url(url.get_nowait())
            assert token, "a monitor without an accounts file prints a one-time token link"
            login(base, token)
            yield session, base
        finally:
            stop.set()
            th.join(10)
    assert not th.is_alive()


def test_api_serves_incidents_filters_and_actions(live):
    session, url = live
    t0 = time.time()
    for i in range(3):
        base = syn.orbit(20.0, 0.0, 4.0, i * 2.0, period=60.0)
        rep = syn.make_report("r1", "front", i, t0 + i, base, [syn.Box(20.0, 0.0)])
        put_report(session, keys.anomalies(SITE, "r1", "front"), messages.encode(rep))
    rep = syn.make_report("r2", "front", 7, t0, syn.base_pose(30.0, 0.0, 0.0), [syn.Box(33.0, 0.0, kind="missing")])
    put_report(session, keys.anomalies(SITE, "r2", "front"), messages.encode(rep))
    def ingested():
        got = get(url + f"/api/incidents?since={t0 - 1}")[1]["incidents"]
        return len(got) == 2 and sum(i["n_sightings"] for i in got) == 4

    wait_for(ingested, what="4 sightings in 2 incidents")
    st, d = get(url + "/api/incidents?robot=r1&since=" + str(t0 - 1))
    assert st == 200 and [i["n_sightings"] for i in d["incidents"]] == [3]
    iid = d["incidents"][0]["id"]
    assert [i["kind"] for i in get(url + f"/api/incidents?kind=missing&since={t0 - 1}")[1]["incidents"]] == ["missing"]
    assert get(url + "/api/incidents?camera=r2/front&kind=added")[1]["incidents"] == []
    assert len(get(url + f"/api/incidents?camera=front&since={t0 - 1}")[1]["incidents"]) == 2
    assert get(url + "/api/incidents?camera=rear")[1]["incidents"] == []
    assert [i["kind"] for i in get(url + f"/api/incidents?robot=r2&camera=front&since={t0 - 1}")[1]["incidents"]] \
        == ["missing"]

    st, d = get(url + f"/api/incidents/{iid}")
    assert st == 200 and len(d["sightings"]) == 3 and d["actions"] == []
    sid = d["best"]["sighting_id"]
    for name in ("query", "reference", "frame", "reference_frame"):
        with urllib.request.urlopen(url + f"/api/sightings/{sid}/{name}.jpg", timeout=5) as r:
            assert r.headers["Content-Type"] == "image/jpeg" and r.read(2) == b"\xff\xd8"

    # the operator is the session's ("ana"), whatever the body says
    st, d = post(url + f"/api/incidents/{iid}/ack", b'{"operator": "mallory", "note": "on my way"}')
    assert st == 200 and d["state"] == "acknowledged"
    assert get(url + f"/api/incidents?state=acknowledged&since={t0 - 1}")[1]["incidents"][0]["id"] == iid
    assert post(url + f"/api/incidents/{iid}/ack")[0] == 409
    assert post(url + f"/api/incidents/{iid}/reopen")[1]["state"] == "open"
    acts = get(url + f"/api/incidents/{iid}")[1]["actions"]
    assert [(a["action"], a["operator"]) for a in acts] == [("ack", "ana"), ("reopen", "ana")]


def test_api_errors_are_json_with_the_right_status(live):
    _, url = live
    st, d = get(url + "/api/incidents/424242")
    assert st == 404 and "424242" in d["error"]
    assert get(url + "/api/incidents/abc")[0] == 404
    assert get(url + "/api/sightings/424242/query.jpg")[0] == 404
    assert get(url + "/api/sightings/1/thumbnail.jpg")[0] == 404
    assert get(url + "/api/nothing")[0] == 404
    st, d = post(url + "/api/incidents/1/delete")
    assert st == 400 and "unknown action" in d["error"] and "ack" in d["error"]
    assert post(url + "/api/incidents/424242/ack")[0] == 404
    assert post(url + "/api/incidents/1/ack", b"{not json")[0] == 400
    assert get(url + "/api/incidents?state=burning")[0] == 400
    assert get(url + "/api/incidents?colour=red")[0] == 400
    assert get(url + "/api/incidents?since=yesterday")[0] == 400
    assert get(url + "/api/incidents?since=2026-01-01T00:00:00Z")[0] == 200
    assert get(url + "/api/incidents/1/ack")[0] == 405


def test_malformed_and_cannot_compare_reports_are_counted_not_fatal(live):
    session, url = live
    before = get(url + "/api/status")[1]["counters"]
    k = keys.anomalies(SITE, "r2", "front")
    put_report(session, k, b"\x00\x01garbage")
    put_report(session, k, messages.encode(messages.PoseMsg("r2", 1.0, 1, Pose())))  # a valid message of the wrong type
    base = syn.base_pose(0, 0, 0)
    rep = syn.make_report("r2", "front", 1, 1.0, base, [syn.Box(3.0, 0.0)], images=False)
    bad_box = messages.AnomalyReport(**{**{f: getattr(rep, f) for f in rep.__struct_fields__}, "report": Report(
        status="ok", regions=[Region(kind="added", source="segment", bbox=(900, 900, 950, 950), score=0.5)],
        image_size=(640, 480))})
    put_report(session, k, messages.encode(bad_box))
    session.put(keys.pose(SITE, "r2"), b"garbage pose")
    session.put(keys.stats(SITE, "r2"), b"garbage stats")
    cc = messages.AnomalyReport(robot_id="r2", camera="front", stamp=2.0, seq=2, detector_id="d",
                                report=Report(status="cannot_compare", reason="no reference within 1 m"))
    put_report(session, k, messages.encode(cc))
    t = time.time()
    ok = syn.make_report("r2", "front", 3, t, syn.base_pose(-40.0, 0.0, 0.0), [syn.Box(-37.0, 0.0)])
    put_report(session, k, messages.encode(ok))
    wait_for(lambda: get(url + f"/api/incidents?robot=r2&since={t - 0.5}")[1]["incidents"]
             and get(url + "/api/status")[1]["counters"]["malformed"] - before["malformed"] >= 5,
             what="the valid report after the bad ones")
    after = get(url + "/api/status")[1]["counters"]
    assert after["malformed"] - before["malformed"] == 5
    assert after["cannot_compare"] - before["cannot_compare"] == 1
    r2 = next(r for r in get(url + "/api/robots")[1]["robots"] if r["robot_id"] == "r2")
    assert r2["counts"]["cannot_compare"] >= 1 and r2["counts"]["last_reason"] == "no reference within 1 m"
    assert r2["counts"]["malformed"] >= 5


def test_event_stream_pushes_new_incidents(live):
    session, url = live
    import http.client

    host, port = url.removeprefix("http://").split(":")
    conn = http.client.HTTPConnection(host, int(port), timeout=5)
    conn.request("GET", "/api/events")
    resp = conn.getresponse()
    assert resp.status == 200 and resp.headers["Content-Type"] == "text/event-stream"
    try:
        assert resp.readline() == b"retry: 2000\n"
        t = time.time()
        rep = syn.make_report("r1", "front", 77, t, syn.base_pose(60.0, 0.0, 0.0), [syn.Box(63.0, 0.0)])
        put_report(session, keys.anomalies(SITE, "r1", "front"), messages.encode(rep))
        event = None
        end = time.monotonic() + 5
        while time.monotonic() < end:
            line = resp.readline().decode().strip()
            if line.startswith("event:"):
                event = line.split(":", 1)[1].strip()
            elif line.startswith("data:") and event == "incident":
                d = json.loads(line[5:])
                if d["sighting"]["seq"] == 77:
                    assert d["sighting"]["robot_id"] == "r1" and d["n_sightings"] == 1 and d["state"] == "open"
                    break
        else:
            raise AssertionError("no incident event for seq 77 within 5 s")
    finally:
        conn.close()


def test_liveliness_and_stats_drive_robot_status(live):
    session, url = live

    def robot(rid):
        return next((r for r in get(url + "/api/robots")[1]["robots"] if r["robot_id"] == rid), None)

    tok = session.liveliness().declare_token(keys.robot_alive(SITE, "r9"))
    try:
        wait_for(lambda: (robot("r9") or {}).get("status") == "alive", what="r9 alive")
        session.put(keys.stats(SITE, "r9"), messages.encode(messages.Stats(
            "r9", "det-a", 5.0, 4.5, 110.0, 180.0, 90, 12, 3, 0, 1, {"front": 0.58})))
        pose = messages.PoseMsg("r9", 5.0, 1, syn.base_pose(1.0, 2.0, 0.5))
        session.put(keys.pose(SITE, "r9"), messages.encode(pose))
        wait_for(lambda: (robot("r9") or {}).get("stats") and robot("r9")["pose"], what="r9 stats and pose")
        r = robot("r9")
        assert r["stats"]["fps"] == 4.5 and r["stats"]["drops"] == 3 and r["stats"]["deltas"] == {"front": 0.58}
        assert r["pose"]["x"] == pytest.approx(1.0) and r["pose"]["yaw"] == pytest.approx(0.5)
        assert r["trajectory"] == [[1.0, 2.0]]
    finally:
        tok.undeclare()
    wait_for(lambda: robot("r9")["status"] == "lost", what="r9 lost")
    assert robot("r1")["status"] == "unknown" and robot("r1")["configured"]  # configured, never announced


def test_page_and_static_files_are_served(live):
    _, url = live
    with urllib.request.urlopen(url + "/", timeout=5) as r:
        html = r.read().decode()
    assert 'data-testid="incident-feed"' in html and "/static/app.js" in html
    for name, ctype in (("app.js", "text/javascript"), ("app.css", "text/css")):
        with urllib.request.urlopen(url + f"/static/{name}", timeout=5) as r:
            assert r.headers["Content-Type"].startswith(ctype)
    assert get(url + "/static/..%2Fserver.py")[0] == 404


def test_settings_merge_and_reject_unknown_keys(tmp_path):
    conf = fleet_conf("tcp/127.0.0.1:1", 2, tmp_path / "m.sqlite")
    m = server.monitor_conf(conf, {"keep_images": 3})
    assert m["keep_images"] == 3 and m["merge_radius_m"] == 1.0 and m["database"] == str(tmp_path / "m.sqlite")
    with pytest.raises(server.ConfigError, match="unknown setting 'keep_imgs'.*keep_images"):
        server.monitor_conf(conf, {"keep_imgs": 3})
    with pytest.raises(server.ConfigError, match="merge_radius_m"):
        server.monitor_conf(conf, {"merge_radius_m": 0.0})


def test_a_page_that_falls_behind_is_disconnected_not_buffered_forever():
    b = server.Broker(maxsize=2, max_clients=1)
    q = b.subscribe()
    assert b.subscribe() is None  # client limit
    for i in range(3):
        b.publish("poses", {"i": i})
    assert not b.is_subscribed(q) and b.n_clients == 0
    assert q.qsize() == 2


def test_a_replayed_recorded_patrol_becomes_merged_incidents(live, tmp_path):
    """A patrol recorded to MCAP (``store.mcap_io``) and replayed into the bus (``store.replay``)."""
    from store import mcap_io, replay

    session, url = live
    path = tmp_path / "patrol.mcap"
    box = syn.Box(100.0, 0.0, label="crate")
    with mcap_io.RunWriter(path, views=False) as w:
        for i in range(8):
            base = syn.orbit(100.0, 0.0, 4.0, i * 1.5, period=60.0)
            w.write_pose(messages.PoseMsg("r1", 500.0 + i, i, base))
            w.write_report(syn.make_report("r1", "front", i, 500.0 + i, base, [box]))
    t = time.time()
    assert replay.replay(session, path, SITE, rate=None) == 16

    def crate():
        got = [i for i in get(url + f"/api/incidents?since={t - 0.5}")[1]["incidents"] if i["label"] == "crate"]
        return got if got and got[0]["n_sightings"] == want else None

    want = 8
    (first,) = wait_for(crate, what="8 merged sightings of the replayed patrol")
    assert first["robots"] == ["r1"] and first["method"] == "triangulated"
    assert math.hypot(first["position"]["x"] - 100.0, first["position"]["y"]) < 0.2
    # the same recording played as another robot merges into the same incident
    assert replay.replay(session, path, SITE, rate=None, as_robot="r7") == 16
    want = 16
    (again,) = wait_for(crate, what="16 sightings after replaying as r7")
    assert again["id"] == first["id"] and again["robots"] == ["r1", "r7"]


def test_a_report_without_camera_pose_is_located_from_the_robots_poses(live):
    """The camera pose comes from the robot's pose stream (interpolated) ∘ the camera's extrinsics in fleet.toml."""
    session, url = live
    t = time.time()
    for i in range(5):
        session.put(keys.pose(SITE, "r2"), messages.encode(messages.PoseMsg(
            "r2", 900.0 + i * 0.5, i, syn.base_pose(-80.0 + 0.1 * i, 10.0, 0.0))))
    wait_for(lambda: (next(r for r in get(url + "/api/robots")[1]["robots"] if r["robot_id"] == "r2")["pose"]
                      or {}).get("stamp") == 902.0, what="r2's poses")
    rep = syn.make_report("r2", "front", 901, 901.25, syn.base_pose(-79.75, 10.0, 0.0), [syn.Box(-76.0, 10.0)],
                          located=False)
    assert rep.camera_pose is None and rep.intrinsics is None
    put_report(session, keys.anomalies(SITE, "r2", "front"), messages.encode(rep))
    (i,) = wait_for(lambda: get(url + f"/api/incidents?robot=r2&since={t}")[1]["incidents"], what="located incident")
    assert i["method"] == "ground"
    assert i["position"]["x"] == pytest.approx(-76.2, abs=0.15) and i["position"]["y"] == pytest.approx(10.0, abs=0.1)


def test_a_crashed_monitor_loses_nothing(tmp_path):
    """Killed without closing (WAL and shared-memory files left behind): the next start has everything."""
    p = tmp_path / "m.sqlite"
    code = (
        "import os, sys\n"
        "from monitor import incidents, server, synthetic as syn\n"
        "from monitor.db import Database\n"
        f"db = Database.open({str(p)!r})\n"
        "b = incidents.IncidentBuilder(db, dict(server.default_conf))\n"
        "rep = syn.make_report('r1', 'front', 1, 5.0, syn.base_pose(0, 0, 0), [syn.Box(3.0, 0.0)])\n"
        "(e,) = b.add_report(rep)\n"
        "db.apply_action(e['incident']['id'], 'ack', 'ana')\n"
        "os._exit(9)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 9, r.stderr
    assert (tmp_path / "m.sqlite-wal").exists()
    with Database.open(p) as db:
        (i,) = db.incidents()
        assert i["state"] == "acknowledged" and i["n_sightings"] == 1
        assert db.image(i["best"]["sighting_id"], "frame")[:2] == b"\xff\xd8"
