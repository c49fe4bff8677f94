"""Faults an attacker or a bad day brings (issue 11): each is a clear, counted rejection — never a crash, a
traceback, a hang or a multi-GB allocation. Grouped as the issue lists them: bounded decoding, the monitor's
operator authentication and connection handling, process lifecycle, validation, corrupt MCAP, a full disk.
"""

from __future__ import annotations

import contextlib
import errno
import http.client
import json
import os
import queue
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time
import zlib
from pathlib import Path

import msgspec
import numpy as np
import pytest
from conftest import alive, descendants, open_router, wait_until

from fleet import config, images, keys, messages
from fleet.conf import ConfigError
from fleet.config import BusConf, CameraConf, FleetConfig, MonitorConf, RobotConf
from fleet.geometry import Pose
from monitor import server
from monitor import synthetic as syn
from monitor.db import Database

ROOT = Path(__file__).resolve().parents[1]
SITE = "faults"


# ------------------------------------------------------------------------------------------ bounded decoding
def png_bomb(width: int, height: int) -> bytes:
    """A real, valid PNG of ``width``×``height`` black pixels: zlib squeezes it to a few hundred KB."""
    c = zlib.compressobj(9)
    row = b"\0" * (1 + 3 * width)
    idat = b"".join(c.compress(row) for _ in range(height)) + c.flush()

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


@pytest.fixture(scope="module")
def bomb(tmp_path_factory) -> Path:
    """The issue's bomb: a ~560 KB PNG that decodes to 16000×12000 (576 MB as BGR)."""
    p = tmp_path_factory.mktemp("bomb") / "bomb.png"
    p.write_bytes(png_bomb(16000, 12000))
    return p


def small_image(w: int = 64, h: int = 48) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 255, (h, w, 3), dtype=np.uint8)


def test_a_bomb_is_rejected_from_its_header_with_memory_flat(bomb):
    """Peak RSS (VmHWM) of a fresh process barely moves while it refuses the bomb."""
    assert 400_000 < bomb.stat().st_size < 700_000
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(ROOT)!r})
        import cv2, numpy
        from fleet import images
        def hwm():
            return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM"))
        data = open({str(bomb)!r}, "rb").read()
        before = hwm()
        try:
            images.decode(data, "png")
            print("DECODED")
        except images.ImageRejected as e:
            print("REJECTED", e)
        print("DELTA_KB", hwm() - before)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "REJECTED" in r.stdout and "16000×12000" in r.stdout and "pixel cap" in r.stdout, r.stdout
    delta_kb = int(r.stdout.split("DELTA_KB")[1])
    assert delta_kb < 10_000, f"peak RSS grew {delta_kb} kB while refusing a bomb"


def test_headers_are_read_without_decoding_and_checked_against_the_camera():
    img = small_image()
    jpeg, png = images.encode(img, "jpeg"), images.encode(img, "png")
    assert images.probe(jpeg) == ("jpeg", 64, 48) and images.probe(png) == ("png", 64, 48)
    with pytest.raises(images.ImageRejected, match="labelled jpeg is png"):
        images.decode(png, "jpeg")  # never accepted (or served) as a type it is not
    frame = messages.Frame("r1", "front", 1.0, 0, "jpeg", 64, 48, jpeg)
    assert images.frame_image(frame, (64, 48)).shape == (48, 64, 3)
    with pytest.raises(images.ImageRejected, match="intrinsics are 640×480"):
        images.frame_image(frame, (640, 480))
    lying = messages.Frame("r1", "front", 1.0, 0, "jpeg", 32, 24, jpeg)  # says 32×24, header says 64×48
    with pytest.raises(images.ImageRejected, match="expected 32×24"):
        images.frame_image(lying)
    with pytest.raises(images.ImageError, match="truncated"):
        images.probe(jpeg[:6])
    assert not images.is_jpeg(png) and images.is_jpeg(jpeg)


def test_every_component_refuses_the_bomb(bomb, tmp_path, capsys):
    from fleet.source import ImageEvent, make_frame
    from fleetwatch import cli
    from monitor import incidents as inc
    from store import record

    data = bomb.read_bytes()
    # agent: a bag's already-encoded frame is checked before it is published
    with pytest.raises(images.ImageRejected, match="pixel cap"):
        make_frame(ImageEvent(1.0, "front", encoding="png", data=data, width=16000, height=12000), "r1", "front", 0,
                   1.0, encoding="png")
    # store recorder: a frame is refused before it is written into a run others will decode
    frame = messages.Frame("r1", "front", 1.0, 0, "png", 16000, 12000, data)
    with pytest.raises(images.ImageRejected):
        record._decode_sample(keys.image("s", "r1", "front"), messages.encode(frame), "r1")
    with pytest.raises(images.ImageRejected, match="intrinsics"):  # and against the camera's intrinsics
        record._decode_sample(keys.image("s", "r1", "front"), messages.encode(frame), "r1",
                              {("r1", "front"): (640, 480)})
    # detector: the frame it would decode, checked against the camera (as detector.compare does)
    with pytest.raises(images.ImageRejected):
        images.frame_image(frame, (640, 480))
    # monitor: the report's images are refused and counted; the sighting is kept without them
    with Database.open(tmp_path / "m.sqlite") as db:
        builder = inc.IncidentBuilder(db, dict(server.default_conf))
        rep = syn.make_report("r1", "front", 1, 100.0, syn.base_pose(0, 0, 0), [syn.Box(3.0, 0.0)])
        t0 = time.monotonic()
        events = builder.add_report(msgspec.structs.replace(rep, query_jpeg=data,
                                                            reference_jpeg=images.encode(small_image(), "png")))
        assert time.monotonic() - t0 < 1.0
        assert len(events) == 1 and builder.rejected_images == 2
        assert db.query("SELECT COUNT(*) FROM frames")[0][0] == 0
    # CLI: `fleetwatch detect` on files
    ref = tmp_path / "ref.png"
    ref.write_bytes(images.encode(small_image(640, 480), "png"))
    assert cli.main(["detect", str(ref), str(bomb)]) != 0
    err = capsys.readouterr().err
    assert "pixel cap" in err and str(bomb) in err and "Traceback" not in err


# ------------------------------------------------------------------------------------------ monitor
@contextlib.contextmanager
def running_monitor(tmp_path: Path, accounts: Path | None = None, overrides: dict | None = None):
    """The monitor in a thread on a free port, beside a router; yields (router session, host, port, token)."""
    with open_router() as router:
        conf = FleetConfig(
            site=SITE, robots=[RobotConf("r1", [CameraConf("front", syn.INTRINSICS, syn.EXTRINSICS)])],
            bus=BusConf(mode="router", listen=[router.endpoint]),
            monitor=MonitorConf(port=0, database=str(tmp_path / "m.sqlite"),
                                accounts=str(accounts) if accounts else None))
        stop, ready, url = threading.Event(), threading.Event(), queue.Queue()
        th = threading.Thread(target=server.main, args=(conf, stop, ready, overrides), kwargs={"url_out": url},
                              daemon=True)
        th.start()
        try:
            assert ready.wait(20), "monitor did not start"
            printed = url.get_nowait()
            base, _, token = printed.partition("#token=")
            port = int(base.rstrip("/").rsplit(":", 1)[1])
            yield router.session, "127.0.0.1", port, token
        finally:
            stop.set()
            th.join(10)
    assert not th.is_alive()


def request(port: int, method: str, path: str, body: bytes | None = None, headers: dict | None = None,
            timeout: float = 5.0) -> tuple[int, dict, dict]:
    """(status, headers, JSON body) of one request on a fresh connection; ``headers`` may replace Host."""
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        h = {"Host": f"127.0.0.1:{port}", **(headers or {})}
        if body is not None:
            h.setdefault("Content-Type", "application/json")
        c.request(method, path, body=body, headers=h)
        r = c.getresponse()
        raw = r.read()
        try:
            data = json.loads(raw)
        except ValueError:
            data = {"raw": raw[:200]}
        return r.status, {k.lower(): v for k, v in r.getheaders()}, data
    finally:
        c.close()


def login(port: int, operator: str, secret: str) -> tuple[str, str, dict]:
    """(cookie header, csrf token, response headers) of a successful login."""
    st, h, d = request(port, "POST", "/api/login", json.dumps({"operator": operator, "password": secret}).encode())
    assert st == 200, d
    return h["set-cookie"].split(";")[0], d["csrf"], h


def one_incident(session, port: int) -> int:
    """Publish a report until the monitor has made an incident of it (its subscription may take a moment to
    reach the router after start-up; repeats merge into the same incident)."""
    rep = syn.make_report("r1", "front", 1, time.time(), syn.base_pose(0, 0, 0), [syn.Box(3.0, 0.0)])
    data = messages.encode(rep)
    end = time.monotonic() + 10
    while time.monotonic() < end:
        session.put(keys.anomalies(SITE, "r1", "front"), data)
        got = request(port, "GET", "/api/incidents")[2]["incidents"]
        if got:
            return got[0]["id"]
        time.sleep(0.3)
    raise AssertionError("no incident 10 s after publishing a report")


def test_state_changes_need_an_operator_session_with_csrf(tmp_path):
    with running_monitor(tmp_path) as (session, _host, port, token):
        assert token, "no accounts file on loopback: a one-time token is printed with the URL"
        iid = one_incident(session, port)
        ack = f"/api/incidents/{iid}/ack"
        st, _, d = request(port, "POST", ack, b"{}")
        assert st == 401 and "log in" in d["error"]
        assert request(port, "POST", "/api/login", b'{"operator": "ana", "password": "guess"}')[0] == 401
        cookie, csrf, h = login(port, "ana", token)
        attrs = h["set-cookie"]
        assert "HttpOnly" in attrs and "SameSite=Strict" in attrs and "Path=/" in attrs
        st, _, d = request(port, "POST", ack, b"{}", {"Cookie": cookie})
        assert st == 403 and "CSRF" in d["error"]
        st, _, d = request(port, "POST", ack, b"{}", {"Cookie": cookie, "X-CSRF-Token": "x" + csrf})
        assert st == 403
        st, _, d = request(port, "POST", ack, b'{"operator": "mallory"}', {"Cookie": cookie, "X-CSRF-Token": csrf})
        assert st == 200 and d["state"] == "acknowledged"
        acts = request(port, "GET", f"/api/incidents/{iid}")[2]["actions"]
        assert [(a["action"], a["operator"]) for a in acts] == [("ack", "ana")]  # the session's, not the body's
        st, _, d = request(port, "GET", "/api/session", headers={"Cookie": cookie})
        assert d["operator"] == "ana" and d["csrf"] == csrf and d["mode"] == "token"


def test_cross_site_requests_and_foreign_hosts_are_refused(tmp_path):
    with running_monitor(tmp_path) as (session, _host, port, token):
        iid = one_incident(session, port)
        cookie, csrf, _ = login(port, "ana", token)
        auth = {"Cookie": cookie, "X-CSRF-Token": csrf}
        path = f"/api/incidents/{iid}/dismiss"
        # even with a valid session, a request from another origin changes nothing
        assert request(port, "POST", path, b"{}", {**auth, "Origin": "http://evil.example"})[0] == 403
        assert request(port, "POST", path, b"{}", {**auth, "Origin": "null"})[0] == 403
        assert request(port, "POST", path, b"{}", {**auth, "Sec-Fetch-Site": "cross-site"})[0] == 403
        # what a cross-site <form> can send: text/plain "JSON" or a urlencoded body, no custom header
        st, _, d = request(port, "POST", path, b'{"x": 1}', {**auth, "Content-Type": "text/plain"})
        assert st == 415 and "application/json" in d["error"]
        assert request(port, "POST", path, b"", {**auth, "Content-Type": "application/x-www-form-urlencoded"})[0] \
            == 415
        assert request(port, "GET", f"/api/incidents/{iid}")[2]["state"] == "open"
        # DNS rebinding: a foreign name resolving to 127.0.0.1 gets nothing, not even the page
        st, _, d = request(port, "GET", "/", headers={"Host": f"evil.example:{port}"})
        assert st == 421 and "allowed_hosts" in d["error"]
        assert request(port, "GET", "/api/incidents", headers={"Host": f"localhost:{port}"})[0] == 200
        same = {**auth, "Origin": f"http://127.0.0.1:{port}"}
        assert request(port, "POST", path, b"{}", same)[2]["state"] == "dismissed"


def test_a_huge_or_odd_id_is_a_clear_404(tmp_path):
    with running_monitor(tmp_path) as (_session, _host, port, token):
        cookie, csrf, _ = login(port, "ana", token)
        for path in (f"/api/incidents/{10 ** 23}", f"/api/sightings/{10 ** 23}/query.jpg", "/api/incidents/%C2%B2",
                     "/api/incidents/-1"):
            st, _, d = request(port, "GET", path)
            assert st == 404 and "2^63" in d["error"] and "internal" not in d["error"], (path, d)
        st, _, d = request(port, "POST", f"/api/incidents/{10 ** 23}/ack", b"{}", {"Cookie": cookie,
                                                                                   "X-CSRF-Token": csrf})
        assert st == 404 and "2^63" in d["error"]


def test_half_open_connections_do_not_starve_a_real_client(tmp_path):
    with running_monitor(tmp_path, overrides={"request_timeout_s": 2.0}) as (_s, _h, port, _t):
        idle = []
        try:
            for i in range(300):
                s = socket.create_connection(("127.0.0.1", port), timeout=5)
                if i % 10 == 0:
                    s.sendall(b"GET / HTTP/1.1\r\nHo")  # slowloris: a request that never finishes
                idle.append(s)
            t0 = time.monotonic()
            for _ in range(5):
                st, _, _ = request(port, "GET", "/api/status", timeout=3)
                assert st == 200
            # (a thread per connection, even a pool of 80, makes this wait for the silent ones' timeouts: ≥ 2 s)
            assert time.monotonic() - t0 < 1.0, "a real client waited behind silent connections"
            # the silent ones are closed once their read timeout passes
            time.sleep(2.5)
            idle[1].settimeout(2)
            assert idle[1].recv(10) == b""
            # a slowloris that keeps trickling bytes is cut off at the same deadline
            slow = socket.create_connection(("127.0.0.1", port), timeout=5)
            idle.append(slow)
            t0 = time.monotonic()
            with contextlib.suppress(OSError):
                for ch in b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: " + b"a" * 40:
                    slow.sendall(bytes([ch]))
                    time.sleep(0.1)
            slow.settimeout(3)
            try:
                closed = slow.recv(10) == b""
            except ConnectionResetError:
                closed = True
            assert closed and time.monotonic() - t0 < 5.0
        finally:
            for s in idle:
                s.close()


def test_accounts_file_with_hashed_passwords(tmp_path):
    from monitor import auth

    accounts = tmp_path / "operators.txt"
    auth.add_account(accounts, "ana", "correct horse")
    text = accounts.read_text()
    assert "correct horse" not in text and "ana:scrypt$" in text
    assert oct(accounts.stat().st_mode & 0o777) == "0o600"
    with running_monitor(tmp_path, accounts) as (session, _h, port, token):
        assert token == ""  # accounts mode: no token is printed or accepted
        iid = one_incident(session, port)
        assert request(port, "POST", "/api/login", b'{"operator": "ana", "password": "wrong horse"}')[0] == 401
        assert request(port, "POST", "/api/login", b'{"operator": "bob", "password": "correct horse"}')[0] == 401
        cookie, csrf, _ = login(port, "ana", "correct horse")
        st, _, d = request(port, "POST", f"/api/incidents/{iid}/ack", b"{}", {"Cookie": cookie, "X-CSRF-Token": csrf})
        assert st == 200 and d["state"] == "acknowledged"
    with pytest.raises(ConfigError, match="operators.txt:2"):
        accounts.write_text("# ok\nana:plaintext\n")
        auth.read_accounts(accounts)


def test_add_operator_command_writes_a_hash(tmp_path, write_fleet, monkeypatch, capsys):
    import io

    from fleetwatch import cli
    from monitor import auth

    write_fleet("tcp/127.0.0.1:7447", ["r1"], extra='[monitor]\naccounts = "ops.txt"\n')
    monkeypatch.setattr(sys, "stdin", io.StringIO("s3cret-pass\n"))
    assert cli.main(["monitor", "--config", str(tmp_path / "fleet.toml"), "--add-operator", "ana"]) == 0
    accounts = auth.read_accounts(tmp_path / "ops.txt")
    assert auth.verify_password("s3cret-pass", accounts["ana"]) and not auth.verify_password("s3cret", accounts["ana"])
    monkeypatch.setattr(sys, "stdin", io.StringIO("short\n"))
    assert cli.main(["monitor", "--config", str(tmp_path / "fleet.toml"), "--add-operator", "bob"]) == 2
    assert "at least 8 characters" in capsys.readouterr().err


def test_serving_beyond_loopback_needs_accounts():
    conf = FleetConfig(site=SITE, robots=[], monitor=MonitorConf(host="0.0.0.0"))
    with pytest.raises(ConfigError, match="accounts"):
        server.monitor_conf(conf)
    assert server.monitor_conf(FleetConfig(site=SITE, robots=[], monitor=MonitorConf(host="127.0.0.1")))


def test_the_monitor_serves_only_real_jpegs(tmp_path):
    """A PNG stored as a frame by an older build is not served labelled image/jpeg."""
    with running_monitor(tmp_path) as (session, _h, port, _t):
        one_incident(session, port)
        sid = request(port, "GET", "/api/incidents")[2]["incidents"][0]["best"]["sighting_id"]
        st, h, d = request(port, "GET", f"/api/sightings/{sid}/frame.jpg")
        assert st == 200 and h["content-type"] == "image/jpeg" and h["x-content-type-options"] == "nosniff", (st, d)
        import sqlite3

        c = sqlite3.connect(tmp_path / "m.sqlite", timeout=10)
        try:
            with c:
                n = c.execute("UPDATE frames SET query_jpeg=?", (images.encode(small_image(), "png"),)).rowcount
        finally:
            c.close()
        assert n >= 1
        st, h, d = request(port, "GET", f"/api/sightings/{sid}/frame.jpg")
        assert st == 404 and "not a JPEG" in d["error"], (st, h, d)


# ------------------------------------------------------------------------------------------ lifecycle
CHILDREN_SCRIPT = """
import os, sys, time
sys.path.insert(0, {root!r})
from fleetwatch import procs

def sleeper(stop_event=None):
    open(os.path.join({root_dir!r}, f"ready-{{os.getpid()}}"), "w").close()  # handlers are installed by now
    while not stop_event.wait(5):  # inside the event's condition: where a handler's set() deadlocked
        pass

if __name__ == "__main__":
    ps = [procs.spawn(sleeper, name=f"s{{i}}") for i in range({n})]
    print(" ".join(str(p.pid) for p, _ in ps), flush=True)
    time.sleep(120)
"""


@contextlib.contextmanager
def children(tmp_path: Path, n: int):
    script = tmp_path / "children.py"
    script.write_text(CHILDREN_SCRIPT.format(root=str(ROOT), n=n, root_dir=str(tmp_path)))
    p = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    pids: list[int] = []
    try:
        pids = [int(x) for x in p.stdout.readline().split()]
        assert len(pids) == n
        wait_until(lambda: all((tmp_path / f"ready-{pid}").exists() for pid in pids), 30, "children to start")
        yield p, pids
    finally:
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        p.kill()
        p.wait(10)


def test_children_exit_on_sigterm_and_sigint(tmp_path):
    with children(tmp_path, 6) as (_parent, pids):
        for i, pid in enumerate(pids):
            os.kill(pid, signal.SIGTERM if i % 2 == 0 else signal.SIGINT)
        wait_until(lambda: not any(alive(pid) for pid in pids), 10, "all 6 children to exit")


def test_kill_9_of_the_parent_leaves_no_child(tmp_path):
    with children(tmp_path, 3) as (parent, pids):
        assert all(alive(pid) for pid in pids)
        parent.kill()  # SIGKILL: no handler, no cleanup in the parent
        parent.wait(5)
        wait_until(lambda: not any(alive(pid) for pid in pids), 10, "orphans to exit")


RENDER_SCRIPT = """
import sys
sys.path.insert(0, {root!r})
from fleet import config
from fleetwatch.sources import write_sim_run

if __name__ == "__main__":
    conf = config.load({toml!r})
    cams = list(conf.robots[0].cameras)
    write_sim_run({out!r}, "demo", 0, "r1", cams, kind="reference", duration=600.0, workers=2,
                  progress=lambda d, n: print(d, flush=True))
"""


def test_kill_9_while_rendering_the_clean_run_leaves_no_worker(tmp_path):
    """The first start renders its clean run in spawned worker processes: they die with the parent."""
    script = tmp_path / "render.py"
    script.write_text(RENDER_SCRIPT.format(root=str(ROOT), toml=str(ROOT / "fleet.toml"),
                                           out=str(tmp_path / "run.partial.mcap")))
    p = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    pids: list[int] = []
    try:
        assert int(p.stdout.readline()) >= 0 and int(p.stdout.readline()) >= 1  # workers are rendering

        def cmdline(pid: int) -> str:
            with contextlib.suppress(OSError):
                return Path(f"/proc/{pid}/cmdline").read_text()
            return ""

        pids = [k for k in descendants(p.pid) if "spawn_main" in cmdline(k)]
        assert len(pids) == 2, pids
        p.kill()  # SIGKILL: no handler, no cleanup in the parent
        p.wait(10)
        wait_until(lambda: not any(alive(pid) for pid in pids), 10, "rendering workers to exit")
    finally:  # a failing run leaves nothing behind either
        p.kill()
        p.wait(10)
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def test_a_busy_port_names_the_process_holding_it(tmp_path, write_fleet, capsys):
    from fleetwatch import cli

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        write_fleet("tcp/127.0.0.1:0", ["r1"], extra=f"[monitor]\nport = {port}\n")
        t0 = time.monotonic()
        assert cli.main(["up", "--config", str(tmp_path / "fleet.toml")]) == 2
        assert time.monotonic() - t0 < 10  # before simulating a clean run
    err = capsys.readouterr().err
    assert f"port {port} (monitor.port)" in err and f"pid {os.getpid()}" in err, err
    assert not (tmp_path / "runs").exists()


# ------------------------------------------------------------------------------------------ validation
BASE = (ROOT / "fleet.toml").read_text()


@pytest.mark.parametrize("old, new, key", [
    ("rate_hz = 5.0", "rate_hz = inf", "rate_hz"),
    ("rate_hz = 5.0", "rate_hz = nan", "rate_hz"),
    ("pose_rate_hz = 20.0", "pose_rate_hz = -1.0", "pose_rate_hz"),
    ('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["garbage"]', "bus.listen[0]"),
    ('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["tcp/127.0.0.1:99999"]', "bus.listen[0]"),
    ("[store]", "[store]\ntop_k = -3", "store.top_k"),
    ("max_distance = 1.0", "max_distance = inf", "detector.max_distance"),
    ("max_angle_deg = 30.0", "max_angle_deg = 720.0", "detector.max_angle_deg"),
    ("fx = 500.0, fy", "fx = inf, fy", "intrinsics.fx"),
    ("width = 640, height = 480", "width = 160000, height = 120000", "intrinsics"),
    ("port = 8765", "port = 70000", "monitor.port"),
])
def test_bad_config_values_name_the_key(old, new, key):
    assert old in BASE
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        config.loads(BASE.replace(old, new, 1))


@pytest.mark.parametrize("setting, key", [
    ('ingest_queue = "abc"', "ingest_queue"), ("keep_images = -5", "keep_images"),
    ("sse_max_clients = -1", "sse_max_clients"), ("pose_push_hz = inf", "pose_push_hz"),
    ("jpeg_quality = true", "jpeg_quality"), ('allowed_hosts = "hub"', "allowed_hosts"),
    ("request_timeout_s = 0", "request_timeout_s"),
])
def test_bad_monitor_settings_name_the_key(setting, key):
    conf = config.loads(BASE + f"\n[monitor.settings]\n{setting}\n")
    with pytest.raises(ConfigError, match=key):
        server.monitor_conf(conf)


@pytest.mark.parametrize("old, new, key", [
    ('database = "runs/monitor.sqlite"', 'database = "runs/monitor.sqlite"\nsettings = { ingest_queue = "abc" }',
     "ingest_queue"),
    ('backend = "xfeat-lighterglue"', 'backend = "xfeat-lightglue"', "unknown backend"),
    ('preset = "default"', 'preset = "default"\npipeline = { min_matchez = 3 }', "min_matchez"),
])
def test_up_refuses_a_bad_setting_before_anything_slow(old, new, key, tmp_path, capsys):
    from fleetwatch import cli

    assert old in BASE
    text = BASE.replace(old, new).replace("port = 8765", "port = 0").replace("127.0.0.1:7447", "127.0.0.1:0")
    (tmp_path / "fleet.toml").write_text(text)
    t0 = time.monotonic()
    assert cli.main(["up", "--config", str(tmp_path / "fleet.toml")]) == 2
    assert time.monotonic() - t0 < 10
    assert key in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()  # no clean run simulated


@pytest.mark.parametrize("pose, why", [
    (Pose((1e308, 0.0, 0.0)), "beyond"), (Pose((float("nan"), 0.0, 0.0)), "non-finite"),
    (Pose(orientation=(0.0, 0.0, 0.0, 0.0)), "unit quaternion"), (Pose(orientation=(0.0, 0.0, 0.0, 2.0)), "unit"),
])
def test_bad_poses_are_rejected_at_decode_and_counted(pose, why, tmp_path):
    data = messages.encode(messages.PoseMsg("r1", 1.0, 0, pose))
    with pytest.raises(messages.MessageError, match=why):
        messages.decode(data, messages.PoseMsg)
    rep = syn.make_report("r1", "front", 1, 1.0, syn.base_pose(0, 0, 0), [syn.Box(3.0, 0.0)])
    with pytest.raises(messages.MessageError, match=why):
        messages.decode(messages.encode(msgspec.structs.replace(rep, camera_pose=pose)), messages.AnomalyReport)
    with Database.open(tmp_path / "m.sqlite") as db:
        mon = server.Monitor(db, dict(server.default_conf), {"r1": ["front"]}, SITE)
        mon.on_pose(keys.pose(SITE, "r1"), data)
        assert mon.counters["malformed"] == 1 and mon.robots["r1"].pose is None
        mon.on_pose(keys.pose(SITE, "r1"), messages.encode(messages.PoseMsg("r1", 1.0, 0, Pose())))
        assert mon.robots["r1"].pose is not None


def test_an_agent_skips_and_counts_poses_no_receiver_would_accept(router, write_fleet):
    from agents import agent
    from fleet.source import PoseEvent, Source

    class Poses(Source):
        live = False

        def events(self):
            yield PoseEvent(1.0, Pose())
            yield PoseEvent(1.1, Pose(orientation=(0.0, 0.0, 0.0, 0.0)))
            yield PoseEvent(1.2, Pose((1e308, 0.0, 0.0)))
            yield PoseEvent(1.3, Pose((1.0, 0.0, 0.0)))

    conf = write_fleet(router.endpoint, ["r1"])
    counts = agent.main(conf, "r1", Poses("test:poses"), agent_conf={"rate_scale": 100.0, "wait_subscribers_s": 0})
    assert (counts.poses, counts.bad_poses) == (2, 2)


# ------------------------------------------------------------------------------------------ corrupt MCAP
@pytest.fixture(scope="module")
def mcaps(tmp_path_factory) -> dict[str, Path]:
    """A small valid run (synthetic frames and poses) and its empty, garbage and bit-flipped versions."""
    from store.mcap_io import RunWriter

    d = tmp_path_factory.mktemp("mcap")
    good = d / "good.mcap"
    cam = syn.INTRINSICS
    with RunWriter(good, chunk_size=64 * 1024) as w:
        w.write_camera_info("r1", "front", cam, syn.EXTRINSICS, stamp=100.0)
        for i in range(40):
            w.write_pose(messages.PoseMsg("r1", 100.0 + i * 0.1, i, Pose((i * 0.1, 0.0, 0.0))))
            if i % 2 == 0:
                img = np.full((cam.height, cam.width, 3), i * 5, np.uint8)
                w.write_frame(messages.Frame("r1", "front", 100.0 + i * 0.1, i // 2, "jpeg", cam.width, cam.height,
                                             images.encode(img, "jpeg")))
    data = bytearray(good.read_bytes())
    (d / "empty.mcap").write_bytes(b"")
    (d / "garbage.mcap").write_bytes(b"\x00garbage" * 500)
    # flip bits across the first chunk's compressed records (opcode 0x06 after the 8-byte magic)
    pos = 8
    while data[pos] != 0x06:
        pos += 9 + struct.unpack("<Q", data[pos + 1:pos + 9])[0]
    for i in range(pos + 60, pos + 4000, 7):
        data[i] ^= 0xFF
    (d / "flipped.mcap").write_bytes(bytes(data))
    return {"good": good, **{k: d / f"{k}.mcap" for k in ("empty", "garbage", "flipped")}}


@pytest.mark.parametrize("kind", ["empty", "garbage", "flipped"])
@pytest.mark.parametrize("command", ["store serve", "replay", "agent"])
def test_corrupt_mcap_is_a_clear_error_naming_file_and_offset(kind, command, mcaps, router, write_fleet, tmp_path,
                                                              capsys):
    from fleetwatch import cli

    write_fleet(router.endpoint, ["r1"], size=(640, 480), detector='backend = "orb"\ndelta = 0.2')
    fleet, path = str(tmp_path / "fleet.toml"), mcaps[kind]
    argv = {"store serve": ["store", "serve", "--config", fleet, "--run", str(path)],
            "replay": ["replay", "--config", fleet, str(path)],
            "agent": ["agent", "--config", fleet, "--robot", "r1", "--source", f"mcap:{path}"]}[command]
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc != 0, err
    assert str(path) in err and "offset" in err and "Traceback" not in err, err


def test_up_with_a_corrupt_clean_run_stops_with_a_clear_error(mcaps, tmp_path, write_fleet):
    """The store child of ``fleetwatch up`` reports the damaged file and offset and the fleet stops (no traceback)."""
    import shutil

    write_fleet("tcp/127.0.0.1:0", ["r1"], detector='backend = "orb"\ndelta = 0.2', store='runs = ["clean.mcap"]',
                extra=f'[monitor]\nport = 0\ndatabase = "{tmp_path / "m.sqlite"}"')
    (tmp_path / "runs").mkdir()
    shutil.copy(mcaps["flipped"], tmp_path / "runs" / "clean.mcap")
    r = subprocess.run([sys.executable, "-m", "fleetwatch", "up", "--config", str(tmp_path / "fleet.toml")],
                       capture_output=True, text=True, timeout=120)
    out = r.stdout + r.stderr
    assert r.returncode == 1, out
    assert "clean.mcap: damaged recording near byte offset" in out and "store exited with code 1" in out, out
    assert "Traceback" not in out, out


def test_a_good_run_still_reads(mcaps):
    from store import mcap_io

    msgs = list(mcap_io.read_messages(mcaps["good"]))
    assert sum(isinstance(m, messages.Frame) for m in msgs) == 20 and sum(isinstance(m, messages.PoseMsg)
                                                                          for m in msgs) == 40


# ------------------------------------------------------------------------------------------ disk full
class _Disk:
    full = False


class _FlakyFile:
    """A file whose writes fail with ENOSPC while ``disk.full`` (what a full disk does to every write)."""

    def __init__(self, f, disk):
        self._f, self._disk = f, disk

    def write(self, b):
        if self._disk.full:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._f.write(b)

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()


def test_a_full_disk_is_a_visible_alarm_and_recording_resumes(tmp_path, monkeypatch):
    from store import mcap_io, record
    from store import serve as store_serve

    disk = _Disk()
    real_open = open
    monkeypatch.setattr(mcap_io, "open", lambda *a, **kw: _FlakyFile(real_open(*a, **kw), disk), raising=False)
    rec = record.ResilientRecording(tmp_path / "anomalies.mcap", {"kind": "anomalies"}, flush_s=0.0, retry_s=0.0)

    def report(seq: int) -> messages.AnomalyReport:
        return syn.make_report("r1", "front", seq, 100.0 + seq, syn.base_pose(0, 0, 0), [syn.Box(3.0, 0.0)])

    for s in range(3):
        rec.write(report(s))
    assert rec.status()["alarm"] == "" and rec.status()["reports"] == 3
    disk.full = True
    for s in range(3, 6):
        rec.write(report(s))
    st = rec.status()
    assert "No space left on device" in st["alarm"] and st["write_errors"] >= 1 and st["pending"] == 3, st
    rec.flush()  # a retry while still full: still an alarm, nothing lost
    assert rec.status()["alarm"] and rec.status()["pending"] == 3
    # the store publishes it and the monitor shows it
    pub = type("Pub", (), {"put": lambda self, b: setattr(self, "sent", b)})()
    store = type("Store", (), {"n_queries": 7, "n_errors": 0, "__len__": lambda self: 10})()
    store_serve._publish_status(pub, store, type("R", (), {"writer": rec})())
    with Database.open(tmp_path / "m.sqlite") as db:
        mon = server.Monitor(db, dict(server.default_conf), {}, SITE)
        mon.on_store(keys.store_status(SITE), pub.sent)
        shown = mon.status()["store"]
        assert "No space left" in shown["alarm"] and shown["pending"] == 3 and shown["queries"] == 7
        mon.on_store(keys.store_status(SITE), b"garbage")  # counted, the last good status kept, no phantom robot
        assert mon.counters["malformed"] == 1 and mon.status()["store"]["alarm"] and not mon.robots
    disk.full = False
    rec.flush()  # space is back: the buffered reports are written to a new part
    st = rec.status()
    assert st["alarm"] == "" and st["pending"] == 0 and st["reports"] == 6, st
    rec.write(report(6))
    rec.close()
    seqs = sorted(m.seq for p in sorted(tmp_path.glob("anomalies*.mcap")) for m in mcap_io.read_messages(p)
                  if isinstance(m, messages.AnomalyReport))
    assert seqs == list(range(7)), seqs  # nothing heard was lost, nothing written twice


def test_the_recorders_queue_is_bounded_and_a_full_one_drops_and_counts():
    """The subscriber callback runs on Zenoh's thread: with the disk far behind the bus it must neither block
    nor grow memory without bound — a sample that finds the queue full is dropped and counted."""
    import queue
    import types

    from store.record import RecordCounts, _enqueue

    q: queue.Queue = queue.Queue(2)
    counts = RecordCounts()
    cb = _enqueue(q, counts)
    sample = types.SimpleNamespace(key_expr="fleet/@v1/s/r1/pose",
                                   payload=types.SimpleNamespace(to_bytes=lambda: b"x"))
    for _ in range(5):
        cb(sample)
    assert q.qsize() == 2 and counts.dropped == 3
