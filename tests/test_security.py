"""Only the fleet on the bus (issue 11): mTLS, user/password and the roles the hub's router enforces.

Everything runs on loopback with real Zenoh routers and sessions (no mocks): the router is opened from a
``fleet.toml`` exactly as ``fleetwatch up`` opens it (``fleet.roles.access_control``), on a port the
system picks (read back from the router), and each member joins as its identity (``roles.as_member``)
with certificates made by ``fleetwatch certs``'s own code.

Absence is shown without fixed sleeps: the forger sends first and a legitimate message follows, round
after round, until the legitimate one has arrived several times; a forged message that got through would
have arrived in one of those rounds (over one link Zenoh keeps the order).
"""

from __future__ import annotations

import contextlib
import io
import queue
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import diff_pipeline, fleet_toml, wait_until

from fleet import bus, config, keys, messages, roles
from fleet.conf import ConfigError
from fleet.config import FleetConfig
from fleet.geometry import Pose

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="`fleetwatch certs` needs openssl")

SITE = "sec"
ROBOTS = ["r1", "r2"]
TLS = """
[bus.tls]
root_ca_certificate = "{pki}/ca.pem"
enable_mtls = true
certificates = "{certs}"
"""
ACL = """
[bus.acl]
enabled = true
detectors = ["d1", "d2"]
"""
USRPWD = """
[bus.usrpwd]
credentials_file = "{creds}"
{env}
"""
MONITOR = """
[monitor]
port = 0
database = "monitor.sqlite"
"""
PASSWORDS = {"robot-r1": "pw-r1", "robot-r2": "pw-r2", "detector-d1": "pw-d1", "detector-d2": "pw-d2",
             "store": "pw-store", "monitor": "pw-mon"}


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> dict[str, Path]:
    """Our CA with a certificate per identity (+ ``guest``: our CA, no role), and another CA's robot-r1."""
    from fleetwatch import certs

    root = tmp_path_factory.mktemp("pki")
    ours, other = root / "ours", root / "other"
    (root / "fleet.toml").write_text(fleet_toml("tls/127.0.0.1:7447", ROBOTS, site=SITE,
                                                extra=ACL.replace("enabled = true", "enabled = false")))
    conf = config.load(root / "fleet.toml", check_files=False)
    made = certs.make_all(conf, ours, extra=["guest"])
    assert {p.stem for p in made} == {"ca", "hub", "guest", *roles.identities(conf)}
    ca = certs.make_ca(other, "another CA")
    certs.make_leaf(other, "robot-r1", ca)
    creds = root / "bus-users"
    creds.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    return {"ours": ours, "other": other, "creds": creds}


def write_conf(tmp_path: Path, pki: dict[str, Path], *, mtls: bool = True, acl: bool = True,
               usrpwd: bool = False, env: str | None = None, certificates: Path | None = None,
               size: tuple[int, int] = (640, 480), detector: str = "") -> FleetConfig:
    """A fleet.toml for this test (router at a port the system picks) and the config it loads into."""
    extra = MONITOR
    if mtls:
        extra += TLS.format(pki=pki["ours"], certs=certificates or pki["ours"])
    if acl:
        extra += ACL
    if usrpwd:
        extra += USRPWD.format(creds=pki["creds"], env=f'password_env = "{env}"' if env else "")
    endpoint = "tls/127.0.0.1:0" if mtls else "tcp/127.0.0.1:0"
    p = tmp_path / "fleet.toml"
    p.write_text(fleet_toml(endpoint, ROBOTS, site=SITE, size=size, extra=extra, detector=detector))
    return config.load(p)


@contextlib.contextmanager
def hub(conf: FleetConfig) -> Iterator[FleetConfig]:
    """The hub's router as ``fleetwatch up`` opens it; yields the config members join it with."""
    from fleetwatch.up import router_conf

    acl = roles.access_control(conf) if conf.bus.acl.enabled else None
    with bus.open_router(conf.bus, access_control=acl) as router:
        yield router_conf(conf, bus.bound_endpoints(router))


def member(conf: FleetConfig, identity: str) -> Any:
    return bus.join(roles.as_member(conf, identity).bus)


def with_certificates(conf: FleetConfig, folder: Path) -> FleetConfig:
    import msgspec

    tls = msgspec.structs.replace(conf.bus.tls, certificates=str(folder))
    return msgspec.structs.replace(conf, bus=msgspec.structs.replace(conf.bus, tls=tls))


class Heard:
    """Raw samples on a key expression: (key, payload) in arrival order."""

    def __init__(self, session: Any, key: str) -> None:
        self.items: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._cb)

    def _cb(self, sample: Any) -> None:
        with self.lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def keys(self) -> list[str]:
        with self.lock:
            return [k for k, _ in self.items]

    def count(self, key: str) -> int:
        return self.keys().count(key)

    def close(self) -> None:
        self.sub.undeclare()


def rounds(forge: Callable[[], None], legit: Callable[[], None], arrived: Callable[[], int], n: int = 3,
           timeout: float = 10.0) -> None:
    """Forge then send a legitimate message, every 50 ms, until the legitimate one arrived ``n`` times."""
    end = time.monotonic() + timeout
    while arrived() < n:
        if time.monotonic() > end:
            raise AssertionError(f"the legitimate message arrived {arrived()} times in {timeout} s (wanted {n})")
        forge()
        legit()
        time.sleep(0.05)


def put(session: Any, key: str, msg: Any) -> None:
    import zenoh

    session.put(key, messages.encode(msg), congestion_control=zenoh.CongestionControl.BLOCK)


def pose(robot_id: str, seq: int = 0) -> messages.PoseMsg:
    return messages.PoseMsg(robot_id, 100.0 + seq, seq, Pose((0.0, float(seq), 0.0), (0.0, 0.0, 0.0, 1.0)))


def frame(robot_id: str) -> messages.Frame:
    return messages.Frame(robot_id, "front", 100.0, 0, "jpeg", 640, 480, b"\xff\xd8 painted")


def report(robot_id: str, seq: int = 0, claimed: str | None = None) -> messages.AnomalyReport:
    """What a detector publishes for a frame with one added object in view (``claimed``: the payload's
    robot id, when it lies about the key's)."""
    import msgspec

    from monitor import synthetic as syn

    rep = syn.make_report(robot_id, "front", seq, time.time(), syn.base_pose(30.0, 0.0, 0.0), [syn.Box(33.0, 0.0)])
    return msgspec.structs.replace(rep, robot_id=claimed) if claimed else rep


# ------------------------------------------------------------------------------------------------ mTLS
def test_mtls_lets_the_fleet_in_and_refuses_a_client_without_a_certificate(tmp_path, pki):
    conf = write_conf(tmp_path, pki, acl=False)
    with hub(conf) as c:
        with member(c, "robot-r1") as s:  # the fleet's own certificate joins
            assert s.info.routers_zid()
        import msgspec

        bare = msgspec.structs.replace(c.bus.tls, certificates=None)  # trusts the hub, shows no certificate
        with pytest.raises(bus.BusError, match="cannot join the bus"):
            bus.join(msgspec.structs.replace(c.bus, tls=bare, identity="robot-r1"))
        plain = msgspec.structs.replace(c.bus, tls=None, listen=[c.bus.listen[0].replace("tls/", "tcp/")])
        with pytest.raises(bus.BusError, match="cannot join the bus"):  # no TLS at all on the TLS port
            bus.join(plain)


def test_mtls_refuses_a_certificate_from_another_ca(tmp_path, pki):
    conf = write_conf(tmp_path, pki, acl=False)
    with hub(conf) as c:
        with member(c, "robot-r1"):
            pass
        with pytest.raises(bus.BusError, match="cannot join the bus.*certificate or credentials"):
            member(with_certificates(c, pki["other"]), "robot-r1")


# ------------------------------------------------------------------------------------------------- ACL
@pytest.mark.parametrize("auth", ["mtls", "usrpwd"])
def test_a_robot_cannot_publish_as_another_robot(tmp_path, pki, auth):
    conf = write_conf(tmp_path, pki, mtls=auth == "mtls", usrpwd=auth == "usrpwd")
    with hub(conf) as c, member(c, "robot-r1") as r1, member(c, "detector-d1") as det:
        frames, poses = Heard(det, keys.all_images(SITE)), Heard(det, keys.all_poses(SITE))
        try:
            mine = keys.pose(SITE, "r1")
            rounds(lambda: (put(r1, keys.image(SITE, "r2", "front"), frame("r2")), put(r1, keys.pose(SITE, "r2"),
                                                                                       pose("r2"))),
                   lambda: put(r1, mine, pose("r1")), lambda: poses.count(mine))
            assert frames.keys() == [] and set(poses.keys()) == {mine}
            # its own frames do pass (the rule is per robot, not "robots cannot send frames")
            rounds(lambda: None, lambda: put(r1, keys.image(SITE, "r1", "front"), frame("r1")),
                   lambda: frames.count(keys.image(SITE, "r1", "front")), n=1)
        finally:
            frames.close()
            poses.close()


def test_a_robot_cannot_keep_another_robot_alive(tmp_path, pki):
    """The monitor's view of who is alive comes from liveliness tokens: r1 (and a guest) announcing r2
    changes nothing; r1's own token, declared after its forgery on the same link, is seen."""
    conf = write_conf(tmp_path, pki)
    with hub(conf) as c, member(c, "robot-r1") as r1, member(c, "guest") as guest, member(c, "monitor") as mon:
        seen: list[str] = []
        sub = mon.liveliness().declare_subscriber(keys.all_robots_alive(SITE), lambda s: seen.append(str(s.key_expr)),
                                                  history=True)
        tokens = [guest.liveliness().declare_token(keys.robot_alive(SITE, "r2")),
                  r1.liveliness().declare_token(keys.robot_alive(SITE, "r2")),
                  r1.liveliness().declare_token(keys.robot_alive(SITE, "r1"))]
        try:
            wait_until(lambda: keys.robot_alive(SITE, "r1") in seen, 10, "r1's own token")
            assert seen == [keys.robot_alive(SITE, "r1")]
        finally:
            for t in tokens:
                t.undeclare()
            sub.undeclare()


def test_with_mtls_and_usrpwd_both_a_member_must_match_both(tmp_path, pki):
    """robot-r1's certificate logged in as user robot-r2 is neither robot: no rights at all."""
    import msgspec

    conf = write_conf(tmp_path, pki, mtls=True, usrpwd=True)
    with hub(conf) as c, member(c, "detector-d1") as det, member(c, "robot-r1") as good:
        b = msgspec.structs.replace(c.bus, identity="robot-r2")  # user robot-r2, its password…
        r1_cert = msgspec.structs.replace(b.tls, connect_certificate=str(pki["ours"] / "robot-r1.pem"),
                                          connect_private_key=str(pki["ours"] / "robot-r1.key"))
        poses = Heard(det, keys.all_poses(SITE))
        try:
            with bus.join(msgspec.structs.replace(b, tls=r1_cert)) as mixed:  # …and robot-r1's certificate

                def forge() -> None:
                    put(mixed, keys.pose(SITE, "r2"), pose("r2", 1))
                    put(mixed, keys.pose(SITE, "r1"), pose("r1", 2))

                rounds(forge, lambda: put(good, keys.pose(SITE, "r1"), pose("r1", 3)),
                       lambda: poses.count(keys.pose(SITE, "r1")))
            assert {messages.decode(p, messages.PoseMsg).seq for _, p in poses.items} == {3}
        finally:
            poses.close()


def test_a_monitor_certificate_cannot_publish_anomalies_or_stats(tmp_path, pki):
    conf = write_conf(tmp_path, pki)
    key = keys.anomalies(SITE, "r1", "front")
    with hub(conf) as c, member(c, "monitor") as mon, member(c, "detector-d1") as det, member(c, "store") as st:
        heard = Heard(st, keys.all_anomalies(SITE))  # the store's recorder hears every report
        stats = Heard(st, keys.all_stats(SITE))
        try:
            forged = messages.encode(report("r1", seq=99))

            def forge() -> None:
                mon.put(key, forged)
                mon.put(keys.stats(SITE, "r1"), b"fps 99")

            rounds(forge, lambda: put(det, key, report("r1", seq=1)), lambda: heard.count(key))
            assert all(messages.decode(p, messages.AnomalyReport).seq == 1 for _, p in heard.items)
            assert stats.keys() == []
        finally:
            heard.close()
            stats.close()


def test_an_unknown_client_cannot_read_frames_or_query_the_store_and_nobody_else_can_be_the_store(tmp_path, pki):
    conf = write_conf(tmp_path, pki)
    ref = keys.store_reference(SITE)
    with hub(conf) as c, member(c, "guest") as guest, member(c, "robot-r1") as r1, \
            member(c, "detector-d1") as det, member(c, "store") as st:
        # impostor stores (a guest, a robot) first, so their declarations precede everything below
        fakes = [s.declare_queryable(ref, lambda q: q.reply(q.key_expr, b"FAKE keyframes")) for s in (guest, r1)]
        queryable = st.declare_queryable(ref, lambda q: q.reply(q.key_expr, b"keyframes of the clean run"))
        sniffed = Heard(guest, f"fleet/@v1/{SITE}/**")
        frames = Heard(det, keys.all_images(SITE))
        try:
            image = keys.image(SITE, "r1", "front")
            rounds(lambda: None, lambda: put(r1, image, frame("r1")), lambda: frames.count(image))
            assert sniffed.keys() == []
            # the detector's query (to every queryable, every reply kept) is answered by the store alone
            import zenoh

            every = {"target": zenoh.QueryTarget.ALL, "consolidation": zenoh.ConsolidationMode.NONE}
            answer = wait_until(lambda: [r.ok.payload.to_bytes() for r in det.get(ref + "?robot=r1", timeout=2, **every)
                                         if r.ok is not None], 10, "the store's reply to the detector")
            assert answer == [b"keyframes of the clean run"]
            # (the guest's own impostor answers it locally, inside its session: never the store)
            heard = [r.ok.payload.to_bytes() for r in guest.get(ref + "?robot=r1", timeout=1.0, **every)
                     if r.ok is not None]
            assert heard == [b"FAKE keyframes"]
            assert list(guest.get(keys.store_calibration(SITE), timeout=0.5)) == []
        finally:
            sniffed.close()
            frames.close()
            queryable.undeclare()
            for f in fakes:
                f.undeclare()


def _owner_stealing(members: set[str]) -> str:
    """A detector id that, were its token believed, would take a robot from the present members."""
    from detector.ownership import rendezvous_owner

    for i in range(1000):
        cand = f"x{i}"
        if any(rendezvous_owner(r, sorted(members | {cand})) == cand for r in ROBOTS):
            return cand
    raise AssertionError("no stealing id found")


def test_a_fake_detector_token_changes_no_ownership(tmp_path, pki):
    from detector.ownership import rendezvous_owner
    from detector.service import DetectorService

    conf = write_conf(tmp_path, pki)
    sc = {"store_wait_s": 0.2, "handover_s": 0.2, "stats_period_s": 0.5}
    with hub(conf) as c, member(c, "detector-d1") as d1s, member(c, "robot-r1") as r1, \
            member(c, "detector-d2") as d2s:
        svc = DetectorService(roles.as_member(c, "detector-d1"), "d1", None, sc, diff_pipeline)
        stop, ready = threading.Event(), threading.Event()
        th = threading.Thread(target=svc.run, args=(d1s, stop, ready), daemon=True)
        th.start()
        tokens = []
        poses = Heard(d1s, keys.pose(SITE, "r1"))
        try:
            assert ready.wait(20), "detector did not start"
            wait_until(lambda: svc.ownership.owned_robots() == ROBOTS, 10, "d1 owning both robots")
            thief = _owner_stealing({"d1"})
            # a robot certificate announces a detector; the detector d2 announces another one than itself
            tokens.append(r1.liveliness().declare_token(keys.detector_alive(SITE, thief)))
            tokens.append(d2s.liveliness().declare_token(keys.detector_alive(SITE, _owner_stealing({"d1", "d2"}))))
            # r1's later poses reach d1 after its token would have (one link, in order)
            rounds(lambda: None, lambda: put(r1, keys.pose(SITE, "r1"), pose("r1")),
                   lambda: poses.count(keys.pose(SITE, "r1")))
            assert svc.ownership.members == {"d1"} and svc.ownership.owned_robots() == ROBOTS
            # d2's own token, declared after its forged one on the same link, is believed
            tokens.append(d2s.liveliness().declare_token(keys.detector_alive(SITE, "d2")))
            wait_until(lambda: svc.ownership.members == {"d1", "d2"}, 10, "d2 joining d1's membership")
            want = [r for r in ROBOTS if rendezvous_owner(r, ["d1", "d2"]) == "d1"]
            wait_until(lambda: svc.ownership.owned_robots() == want, 10, "the hand-over to d2")
        finally:
            for t in tokens:
                t.undeclare()
            poses.close()
            stop.set()
            th.join(15)
    assert not th.is_alive()


def test_a_forged_report_never_reaches_the_monitor(tmp_path, pki):
    """The real monitor (joined as ``monitor``): reports from a guest, a robot and the monitor's own role
    are stopped by the router; a detector's report filed under another robot's key is stopped at ingest
    (counted malformed); the detector's genuine report becomes the only incident."""
    import json
    import urllib.request

    from monitor import server

    conf = write_conf(tmp_path, pki)
    key = keys.anomalies(SITE, "r1", "front")
    with hub(conf) as c, member(c, "guest") as guest, member(c, "robot-r1") as r1, \
            member(c, "detector-d1") as det:
        stop, ready, url = threading.Event(), threading.Event(), queue.Queue()
        th = threading.Thread(target=server.main, args=(roles.as_member(c, "monitor"), stop, ready),
                              kwargs={"url_out": url}, daemon=True)
        th.start()

        def api(path: str) -> Any:
            with urllib.request.urlopen(base + path, timeout=5) as r:
                return json.loads(r.read())

        try:
            assert ready.wait(30), "monitor did not start"
            base = url.get_nowait().partition("#")[0].rstrip("/")  # the printed link carries a login token
            forged = messages.encode(report("r1", seq=66))
            mislabelled = report("r1", seq=77, claimed="r2")  # passes the ACL (a detector may report anomalies)

            def forge() -> None:
                guest.put(key, forged)
                r1.put(key, forged)
                put(det, key, mislabelled)

            sent: list[int] = []

            def genuine() -> None:
                sent.append(1000 + len(sent))
                put(det, key, report("r1", seq=sent[-1]))

            # two genuine arrivals: the second round's forgeries were sent after the monitor's subscription
            # was surely in place, and on the detector's link its mislabelled report came first
            rounds(forge, genuine, lambda: api("/api/status")["counters"]["reports"], n=2)
            counters = api("/api/status")["counters"]
            assert counters["malformed"] >= 1, counters  # the mislabelled report: dropped and counted
            incidents = api("/api/incidents")["incidents"]
            assert [i["robots"] for i in incidents] == [["r1"]]  # nothing filed under r2
            seqs = {s["seq"] for i in incidents for s in api(f"/api/incidents/{i['id']}")["sightings"]}
            assert seqs and seqs <= set(sent), (seqs, sent)  # no sighting from a forged report (seq 66, 77)
        finally:
            stop.set()
            th.join(15)
    assert not th.is_alive()


def test_the_fleet_works_under_its_roles(tmp_path, pki, collect):
    """Store, detector, robot and monitor joined as themselves: frames reach the detector, its queries
    reach the store and come back, its reports reach the monitor (ACL denies only what it should)."""
    import cv2
    from conftest import paste, view, write_clean_run
    from test_service import OBJ, Robot

    from detector.service import DetectorService
    from store import serve

    conf = write_conf(tmp_path, pki, size=(320, 240), detector="delta = 0.2")
    run = write_clean_run(tmp_path / "clean.mcap", "r1", conf)
    with hub(conf) as c, member(c, "detector-d1") as ds, member(c, "robot-r1") as rs, member(c, "monitor") as ms:
        stop, s_ready, d_ready = threading.Event(), threading.Event(), threading.Event()
        store = threading.Thread(target=serve.main, args=(roles.as_member(c, "store"), [run], stop),
                                 kwargs=dict(ready_event=s_ready, pipeline_factory=diff_pipeline,
                                             serve_conf={"calibration_pairs": 4}), daemon=True)
        svc = DetectorService(roles.as_member(c, "detector-d1"), "d1", ["r1"], {"store_wait_s": 30.0}, diff_pipeline)
        det = threading.Thread(target=svc.run, args=(ds, stop, d_ready), daemon=True)
        reports = collect(ms, keys.all_anomalies(SITE), messages.AnomalyReport)
        robot = Robot(rs, c)
        try:
            store.start()
            assert s_ready.wait(60), "store did not start"
            det.start()
            assert d_ready.wait(60), "detector did not start"
            end = time.monotonic() + 30
            i = 0
            while not reports.wait_for(lambda items: any(r.report.regions for r in items), 0.05):
                assert time.monotonic() < end, ([r.report.reason for r in reports.snapshot()], svc.stats)
                t = 100.0 + (i % 60) / 20.0
                robot.pose(t, 0.5 * (i % 60) / 20.0)
                if i % 4 == 2:
                    robot.frame(t - 0.05, paste(view(0.5 * ((i % 60) - 1) / 20.0), OBJ))
                i += 1
            got = [r for r in reports.snapshot() if r.report.regions]
            assert got[0].report.status == "ok" and got[0].reference_id.startswith("clean/r1/front/")
            assert cv2.imdecode(np.frombuffer(got[0].query_jpeg, np.uint8), cv2.IMREAD_COLOR) is not None
            # a monitor that subscribes after the detector's publisher exists hears it too
            late = collect(ms, keys.anomalies(SITE, "r1", "front"), messages.AnomalyReport)
            while not late.wait_for(bool, 0.05):
                assert time.monotonic() < end + 10, "a late subscriber heard no report"
                t = 100.0 + (i % 60) / 20.0
                robot.pose(t, 0.5 * (i % 60) / 20.0)
                if i % 4 == 2:
                    robot.frame(t - 0.05, view(0.5 * ((i % 60) - 1) / 20.0))
                i += 1
        finally:
            robot.close()
            stop.set()
            store.join(15)
            det.join(15)
    assert not store.is_alive() and not det.is_alive()


# --------------------------------------------------------------------------------------------- usrpwd
def test_usrpwd_lets_the_fleets_own_clients_in_and_refuses_a_wrong_password(tmp_path, pki, monkeypatch):
    import msgspec

    conf = write_conf(tmp_path, pki, mtls=False, acl=False, usrpwd=True)
    with hub(conf) as c:
        # on the hub: every member's password from the credentials file
        with member(c, "store") as st, member(c, "robot-r1") as r1:
            heard = Heard(st, keys.all_poses(SITE))
            try:
                rounds(lambda: None, lambda: put(r1, keys.pose(SITE, "r1"), pose("r1")),
                       lambda: heard.count(keys.pose(SITE, "r1")), n=1)
            finally:
                heard.close()
        # on a robot's host: its own password from the environment variable fleet.toml names
        env = msgspec.structs.replace(c.bus.usrpwd, credentials_file=None, password_env="FW_BUS_PASSWORD")
        robot_host = msgspec.structs.replace(c.bus, usrpwd=env, identity="robot-r2")
        monkeypatch.setenv("FW_BUS_PASSWORD", "pw-r2")
        with bus.join(robot_host):
            pass
        monkeypatch.setenv("FW_BUS_PASSWORD", "not-the-password")
        with pytest.raises(bus.BusError, match="cannot join the bus.*credentials"):
            bus.join(robot_host)
        with pytest.raises(bus.BusError, match="cannot join the bus"):  # a user the router does not know
            bus.join(msgspec.structs.replace(robot_host, identity="robot-r9"))
        with pytest.raises(bus.BusError, match="cannot join the bus"):  # no credentials at all
            bus.join(msgspec.structs.replace(c.bus, usrpwd=None))


def test_a_router_given_a_user_password_pair_refuses_its_own_clients():
    """The failure of issue 11, measured (why ``fleet.bus`` gives the router a dictionary file instead)."""
    import json
    import socket

    import zenoh

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"

    def cfg(mode: str) -> zenoh.Config:
        z = zenoh.Config()
        z.insert_json5("mode", json.dumps(mode))
        z.insert_json5("scouting/multicast/enabled", "false")
        z.insert_json5(("listen" if mode == "router" else "connect") + "/endpoints", json.dumps([ep]))
        z.insert_json5("transport/auth/usrpwd", json.dumps({"user": "u", "password": "p"}))
        return z

    with zenoh.open(cfg("router")), pytest.raises(Exception, match="Unable to connect"):
        zenoh.open(cfg("client"))


def test_a_payload_must_name_its_keys_robot_and_camera():
    from fleet import origin

    assert origin.check(keys.pose(SITE, "r1"), pose("r1")).robot_id == "r1"
    with pytest.raises(messages.MessageError, match=r"message of 'r2' published on key .*/r1/pose \(robot 'r1'\)"):
        origin.check(keys.pose(SITE, "r1"), pose("r2"))
    f = frame("r1")
    assert origin.decode(keys.image(SITE, "r1", "front"), messages.encode(f), messages.Frame) == f
    with pytest.raises(messages.MessageError, match=r"'r1/front' published on key .*camera 'rear'"):
        origin.check(keys.image(SITE, "r1", "rear"), f)
    with pytest.raises(messages.MessageError, match="not a fleetwatch robot key"):
        origin.check(keys.store_reference(SITE), pose("r1"))
    with pytest.raises(messages.MessageError):  # undecodable: the same error type, so one except counts both
        origin.decode(keys.pose(SITE, "r1"), b"\x00garbage", messages.PoseMsg)


# -------------------------------------------------------------------------------- configuration, up
def test_the_acl_gives_each_role_only_its_keys(tmp_path, pki):
    acl = roles.access_control(write_conf(tmp_path, pki))
    rules = {r["id"]: r for r in acl["rules"]}
    assert acl["default_permission"] == "deny"
    assert all(len(r["flows"]) == 1 for r in rules.values())  # no kind is ever allowed both in and out
    assert rules["robot-r1-publish"]["key_exprs"] == [f"fleet/@v1/{SITE}/r1/camera/*/image",
                                                      f"fleet/@v1/{SITE}/r1/pose"]
    policies = {p["subjects"][0]: p["rules"] for p in acl["policies"]}
    ingress_puts = {who: [k for rid in granted for k in rules[rid]["key_exprs"]
                          if rules[rid]["flows"] == ["ingress"] and "put" in rules[rid]["messages"]]
                    for who, granted in policies.items()}
    assert ingress_puts["monitor"] == []  # the monitor only reads
    assert ingress_puts["store"] == [keys.store_status(SITE)]  # the store puts only its own health
    assert ingress_puts["detector-d1"] == [keys.all_anomalies(SITE), keys.all_stats(SITE)]
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["robot-r2"] == {"id": "robot-r2", "cert_common_names": ["robot-r2"]}


@pytest.mark.parametrize("extra, match", [
    ('[bus]\npassword = "hunter2"\n', r"bus\.password: a password in fleet\.toml is refused"),
    ('[bus.tls]\nroot_ca_certificate = "nowhere/ca.pem"\n',
     r"bus\.tls\.root_ca_certificate = 'nowhere/ca\.pem': no such file"),
    ('[bus.acl]\nenabled = true\n', r"bus\.acl\.enabled needs a way to tell members apart"),
    ('[bus.usrpwd]\npassword_env = "hunter2!"\n', r"bus\.usrpwd\.password_env must name an environment variable"),
    ('[bus.usrpwd]\n', r"\[bus\.usrpwd\] needs credentials_file .* or password_env"),
    ('[bus.tls]\nroot_ca_certificate = "{ca}"\nenable_mtls = true\n', r"non-TLS endpoints \['tcp/127\.0\.0\.1:7447'\]"),
    ('[bus.usrpwd]\npassword_env = "PW"\n[bus.acl]\nenabled = true\ndetectors = ["d 1"]\n',
     r"bus\.acl\.detectors\[0\] 'd 1' is not a valid key chunk"),
    ('[bus.usrpwd]\npassword_env = "PW"\n[bus.acl]\nenabled = true\ndetectors = []\n', r"bus\.acl\.detectors is empty"),
    ('[bus.tls]\nroot_ca_certificate = "{ca}"\nconnect_certificate = "{ca}"\n',
     r"bus\.tls\.connect_certificate and bus\.tls\.connect_private_key go together"),
])
def test_security_settings_are_checked_with_the_key_named(tmp_path, pki, extra, match):
    text = fleet_toml("tcp/127.0.0.1:7447", ROBOTS).replace("[store]", extra.format(ca=pki["ours"] / "ca.pem")
                                                            + "\n[store]", 1)
    if "detectors = []" in extra:  # and a peer bus: the router could not see what peers exchange
        peer = text.replace('mode = "router"', 'mode = "peer"')
        with pytest.raises(ConfigError, match=r"bus\.acl\.enabled needs bus\.mode = \"router\" or \"client\""):
            config.loads(peer, "fleet.toml", str(tmp_path))
    if extra.startswith("[bus]\n"):
        text = fleet_toml("tcp/127.0.0.1:7447", ROBOTS).replace('mode = "router"', 'mode = "router"\npassword = "x"')
    with pytest.raises(ConfigError, match=match):
        config.loads(text, "fleet.toml", str(tmp_path))


def test_up_says_the_bus_is_open_by_default_and_names_the_roles_when_configured(tmp_path, pki):
    open_conf = config.loads(fleet_toml("tcp/127.0.0.1:7447", ROBOTS), "fleet.toml", str(tmp_path))
    assert roles.describe(open_conf).startswith("bus: OPEN — no authentication, no access control")
    line = roles.describe(write_conf(tmp_path, pki))
    assert line.startswith("bus: mTLS; access control enforced by the router (default deny)")
    assert "robot-r1" in line and "detector-d2" in line and "monitor" in line


def test_up_refuses_a_missing_certificate_before_anything_slow_starts(tmp_path, pki):
    from fleetwatch import up

    partial = tmp_path / "certs"
    partial.mkdir()
    for name in ("ca.pem", "hub.pem", "hub.key", "store.pem", "store.key"):
        shutil.copy(pki["ours"] / name, partial / name)
    conf = write_conf(tmp_path, pki, certificates=partial)
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match=r"no detector-d1\.pem for identity 'detector-d1'.*fleetwatch certs"):
        up.main(conf, duration=1.0, out=io.StringIO())
    assert time.monotonic() - t0 < 2.0 and not (tmp_path / "runs").exists()  # no clean run simulated
    with pytest.raises(ConfigError, match=r"--detectors 3: detector ids \['d3'\] are not in bus\.acl\.detectors"):
        up.main(write_conf(tmp_path, pki), detectors=3)
    import msgspec

    full = write_conf(tmp_path, pki)  # `fleetwatch up --listen tcp/…` under mTLS: refused before the clean run
    plain = msgspec.structs.replace(full, bus=msgspec.structs.replace(full.bus, listen=["tcp/127.0.0.1:0"]))
    with pytest.raises(ConfigError, match=r"enable_mtls is on but \['tcp/127\.0\.0\.1:0'\] is not a tls/ endpoint"):
        up.main(plain, duration=1.0, out=io.StringIO())
    assert not (tmp_path / "runs").exists()


def test_certs_command_makes_a_ca_and_one_certificate_per_identity_and_keeps_them(tmp_path, capsys):
    import subprocess

    from fleetwatch import cli

    cfg = tmp_path / "fleet.toml"
    cfg.write_text(fleet_toml("tls/127.0.0.1:7447", ROBOTS, site=SITE, extra=TLS.format(pki="certs", certs="certs")))
    assert cli.main(["certs", "--config", str(cfg), "--host", "hub.plant-a", "--add", "detector-d7"]) == 0
    out = tmp_path / "certs"  # [bus.tls] certificates, which does not exist before the command
    names = {p.stem for p in out.glob("*.pem")}
    assert names == {"ca", "hub", "robot-r1", "robot-r2", "detector-d1", "detector-d7", "store", "monitor"}
    assert all((p.stat().st_mode & 0o077) == 0 for p in out.glob("*.key"))  # private keys: owner only
    text = subprocess.run(["openssl", "x509", "-in", str(out / "hub.pem"), "-noout", "-text"], capture_output=True,
                          text=True, check=True).stdout
    assert "DNS:hub.plant-a" in text and "IP Address:127.0.0.1" in text
    verify = subprocess.run(["openssl", "verify", "-CAfile", str(out / "ca.pem"), str(out / "robot-r1.pem")],
                            capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    before = (out / "robot-r1.pem").read_bytes()
    capsys.readouterr()
    assert cli.main(["certs", "--config", str(cfg)]) == 0  # a second run keeps what exists
    assert (out / "robot-r1.pem").read_bytes() == before and "wrote" not in capsys.readouterr().out
    assert cli.main(["certs", "--config", str(cfg), "--add", "robot:r1"]) == 2  # not an identity
    assert config.load(cfg).bus.tls.certificates == str(out)  # and now the config loads with its files
