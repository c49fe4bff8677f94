"""The monitor page in a real browser (Debian's chromium through Playwright), fed over a real Zenoh bus.

The monitor runs in a spawned process (as ``fleetwatch up`` runs it); the test holds the router session
and publishes what robots and detectors would. Screenshots go to ``tests/artifacts/``. The tests share
one fleet and run in file order (each builds on the incidents of the ones before, like an operator's shift).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
import urllib.request
from pathlib import Path

import msgspec
import pytest
from conftest import open_router

CHROMIUM = "/usr/bin/chromium"
pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(),
                                reason=f"{CHROMIUM} not installed (apt-get install -y chromium)")

from playwright.sync_api import expect, sync_playwright  # noqa: E402

from fleet import keys, messages  # noqa: E402
from fleet.config import BusConf, CameraConf, FleetConfig, MonitorConf, RobotConf  # noqa: E402
from monitor import server  # noqa: E402
from monitor import synthetic as syn  # noqa: E402

SITE = "web"
ARTIFACTS = Path(__file__).parent / "artifacts"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--disable-quic"]


class MonitorProcess:
    """``monitor.server.main`` in a spawned child (never fork after zenoh.open)."""

    def __init__(self, conf: FleetConfig):
        self.conf = conf
        self.ctx = mp.get_context("spawn")
        self.proc = None

    def start(self) -> str:
        """Start it; returns the page's URL (the port the monitor bound: ``[monitor] port = 0``); ``login_url``
        is the link it prints, with its one-time operator token (no accounts file: loopback token mode)."""
        self.stop_event, ready, url = self.ctx.Event(), self.ctx.Event(), self.ctx.Queue(1)
        self.proc = self.ctx.Process(target=server.main, args=(self.conf, self.stop_event, ready),
                                     kwargs={"url_out": url}, daemon=True)
        self.proc.start()
        end = time.monotonic() + 30
        while not ready.wait(0.1):
            if not self.proc.is_alive() or time.monotonic() > end:
                raise RuntimeError(f"monitor did not start (exit code {self.proc.exitcode})")
        self.login_url = url.get(timeout=5)
        page = self.login_url.partition("#")[0].rstrip("/")
        # a restart serves the same page (the browser reconnects to it): keep the port it bound
        port = int(page.rsplit(":", 1)[1])
        self.conf = msgspec.structs.replace(self.conf, monitor=msgspec.structs.replace(self.conf.monitor, port=port))
        return page

    def stop(self) -> None:
        if self.proc is None:
            return
        self.stop_event.set()
        self.proc.join(15)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)
            raise RuntimeError("monitor did not stop within 15 s")
        assert self.proc.exitcode == 0, f"monitor exited with {self.proc.exitcode}"
        self.proc = None


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    with open_router() as router:  # the router and the page on ports the system picks, read back
        conf = FleetConfig(
            site=SITE,
            robots=[RobotConf(r, [CameraConf("front", syn.INTRINSICS, syn.EXTRINSICS)]) for r in ("r1", "r2")],
            bus=BusConf(mode="router", listen=[router.endpoint]),
            monitor=MonitorConf(port=0, database=str(tmp_path_factory.mktemp("web") / "monitor.sqlite")),
        )
        session = router.session
        tokens = {r: session.liveliness().declare_token(keys.robot_alive(SITE, r)) for r in ("r1", "r2")}
        mon = MonitorProcess(conf)
        url = mon.start()
        try:
            yield {"session": session, "tokens": tokens, "monitor": mon, "url": url}
        finally:
            mon.stop()
            for t in tokens.values():
                try:
                    t.undeclare()
                except Exception:  # noqa: BLE001 — already undeclared by a test
                    pass


@pytest.fixture(scope="module")
def browser():
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def page(browser, fleet):
    ctx = browser.new_context(viewport={"width": 1440, "height": 900})
    pg = ctx.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(fleet["monitor"].login_url)  # the printed link: the page logs in with its token by itself
    expect(pg.get_by_test_id("conn-status")).to_have_attribute("data-state", "open", timeout=10_000)
    expect(pg.get_by_test_id("whoami")).to_have_text("local", timeout=5_000)
    assert "token" not in pg.url  # the token leaves the address bar (and the history)
    yield pg
    ctx.close()
    assert not errors, f"JavaScript errors on the page: {errors}"


def shot(pg, name: str) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / name
    pg.screenshot(path=str(path))
    print(f"screenshot: {path}")


def publish_patrol(session, robot: str, boxes, n: int, phase: float = 0.0, seq0: int = 0, centre=(0.0, 0.0)):
    t0 = time.time()
    for i in range(n):
        base = syn.orbit(centre[0], centre[1], 4.0, i * 2.0, period=60.0, phase=phase)
        pose = messages.PoseMsg(robot, t0 + i * 0.1, seq0 + i, base)
        put_report(session, keys.pose(SITE, robot), messages.encode(pose))
        rep = syn.make_report(robot, "front", seq0 + i, t0 + i * 0.1, base, boxes)
        put_report(session, keys.anomalies(SITE, robot, "front"), messages.encode(rep))


def put_report(session, key: str, data: bytes) -> None:
    """Reports (and the test's poses) travel with congestion control BLOCK, as the detector service sends
    reports and agents send poses (DROP loses bursts)."""
    import zenoh

    session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)


def api(url: str):
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.loads(r.read())


def test_incidents_appear_live_and_repeated_sightings_merge(page, fleet):
    s = fleet["session"]
    expect(page.get_by_test_id("empty-feed")).to_be_visible()
    publish_patrol(s, "r1", [syn.Box(0.0, 0.0, label="box")], 6)
    publish_patrol(s, "r2", [syn.Box(0.0, 0.0, label="box")], 3, phase=2.0, seq0=100)
    published = time.monotonic()
    cards = page.get_by_test_id("incident-card")
    expect(cards).to_have_count(1, timeout=10_000)
    expect(cards.first.get_by_test_id("incident-sightings")).to_have_text("9", timeout=10_000)
    assert time.monotonic() - published < 10.0  # "within a few seconds" (latency itself: bench_monitor.py)
    expect(cards.first.get_by_test_id("incident-method")).to_have_text("triangulated")
    expect(cards.first).to_contain_text("r1, r2")
    # before/after thumbnails loaded from the API
    for alt in ("reference", "query"):
        img = cards.first.locator(f"img[alt={alt}]")
        expect(img).to_be_visible()
        page.wait_for_function("(el) => el.complete && el.naturalWidth > 0", arg=img.element_handle())

    publish_patrol(s, "r2", [syn.Box(7.0, 2.0, kind="missing")], 2, centre=(7.0, 2.0), seq0=200)
    expect(cards).to_have_count(2, timeout=5_000)
    expect(cards.first).to_have_attribute("data-kind", "missing")  # newest first
    expect(page.get_by_test_id("map-incident")).to_have_count(2)
    expect(page.get_by_test_id("map-robot")).to_have_count(2)
    # live trails, not just the last pose
    expect(page.get_by_test_id("map-trajectory")).to_have_count(2, timeout=10_000)
    expect(page.get_by_test_id("count-open")).to_have_text("2")
    shot(page, "monitor-feed.png")


def test_detail_view_shows_all_sightings_with_frames(page, fleet):
    card = page.locator("[data-testid=incident-card][data-kind=added]")
    expect(card).to_have_count(1, timeout=5_000)
    card.click()
    detail = page.get_by_test_id("incident-detail")
    expect(detail).to_be_visible()
    expect(detail.get_by_test_id("sighting-row")).to_have_count(9)
    frames = detail.get_by_test_id("frame-view").locator("img")
    expect(frames).to_have_count(2)
    for i in range(2):
        page.wait_for_function("(el) => el.complete && el.naturalWidth === 640", arg=frames.nth(i).element_handle())
    expect(detail.get_by_test_id("frame-view").locator("svg rect").first).to_be_visible()
    shot(page, "monitor-detail.png")
    detail.get_by_test_id("detail-close").click()
    expect(detail).to_be_hidden()
    # the map: markers open their incident; wheel zooms, "fit" brings everything back
    iid = card.get_attribute("data-incident-id")
    page.locator(f"[data-testid=map-incident][data-incident-id='{iid}']").click()
    expect(detail).to_be_visible()
    expect(detail).to_have_attribute("data-incident-id", iid)
    page.keyboard.press("Escape")
    expect(detail).to_be_hidden()
    box = page.get_by_test_id("site-map").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.wheel(0, -600)
    expect(page.get_by_test_id("map-fit")).to_be_visible()
    page.get_by_test_id("map-fit").click()
    expect(page.get_by_test_id("map-fit")).to_be_hidden()


def test_filters_and_dismiss(page, fleet):
    cards = page.get_by_test_id("incident-card")
    expect(cards).to_have_count(2, timeout=5_000)
    page.get_by_test_id("filter-kind").select_option("missing")
    expect(cards).to_have_count(1)
    cards.first.get_by_test_id("btn-dismiss").click()
    expect(cards).to_have_count(0)  # the default view hides dismissed incidents
    page.get_by_test_id("filter-state").select_option("dismissed")
    expect(cards).to_have_count(1)
    expect(cards.first.get_by_test_id("incident-state")).to_have_text("dismissed")
    page.get_by_test_id("filter-kind").select_option("")
    page.get_by_test_id("filter-state").select_option("")
    page.get_by_test_id("filter-robot").select_option("r1")
    expect(cards).to_have_count(1)
    expect(cards.first).to_have_attribute("data-kind", "added")
    missing = [i for i in api(fleet["url"] + "/api/incidents")["incidents"] if i["kind"] == "missing"]
    assert [i["state"] for i in missing] == ["dismissed"]


def test_acknowledge_survives_a_monitor_restart(page, fleet):
    card = page.locator("[data-testid=incident-card][data-kind=added]")
    expect(card).to_have_count(1, timeout=5_000)
    iid = card.get_attribute("data-incident-id")
    # log out, then in again under a name: the operator recorded is the session's
    page.get_by_test_id("logout").click()
    page.get_by_test_id("operator").fill("ana")
    page.get_by_test_id("operator").press("Enter")
    expect(page.get_by_test_id("whoami")).to_have_text("ana")
    card.get_by_test_id("btn-ack").click()
    expect(card.get_by_test_id("incident-state")).to_have_text("acknowledged")
    expect(card.get_by_test_id("btn-ack")).to_be_hidden()

    fleet["monitor"].stop()
    expect(page.get_by_test_id("conn-status")).to_have_attribute("data-state", "closed", timeout=10_000)
    fleet["monitor"].start()
    # the page reconnects by itself and reloads its state
    expect(page.get_by_test_id("conn-status")).to_have_attribute("data-state", "open", timeout=15_000)
    page.reload()
    card = page.locator(f"[data-testid=incident-card][data-incident-id='{iid}']")
    expect(card.get_by_test_id("incident-state")).to_have_text("acknowledged", timeout=5_000)
    expect(card.get_by_test_id("incident-sightings")).to_have_text("9")
    card.click()
    expect(page.get_by_test_id("action-history")).to_contain_text("ack")
    expect(page.get_by_test_id("action-history")).to_contain_text("ana")
    expect(page.get_by_test_id("detail-state")).to_have_text("acknowledged")
    d = api(fleet["url"] + f"/api/incidents/{iid}")
    assert d["state"] == "acknowledged" and [(a["action"], a["operator"]) for a in d["actions"]] == [("ack", "ana")]
    # a new sighting after the restart still merges into the same incident
    publish_patrol(fleet["session"], "r1", [syn.Box(0.0, 0.0, label="box")], 1, seq0=300)
    expect(page.get_by_test_id("detail-state")).to_have_text("acknowledged")
    expect(page.get_by_test_id("sighting-row")).to_have_count(10, timeout=5_000)


def test_robot_whose_agent_stops_shows_lost(page, fleet):
    s = fleet["session"]
    s.put(keys.stats(SITE, "r1"), messages.encode(messages.Stats(
        "r1", "det-a", time.time(), 4.8, 120.0, 190.0, 100, 10, 2, 0, 1, {"front": 0.612})))
    r1 = page.locator("[data-testid=robot-card][data-robot-id=r1]")
    r2 = page.locator("[data-testid=robot-card][data-robot-id=r2]")
    expect(r1).to_have_attribute("data-status", "alive", timeout=5_000)
    expect(r2).to_have_attribute("data-status", "alive")
    expect(r1.get_by_test_id("robot-fps")).to_have_text("4.8", timeout=5_000)
    expect(r1.get_by_test_id("robot-drops")).to_have_text("2")
    expect(r1.get_by_test_id("robot-deltas")).to_contain_text("front 0.612")
    fleet["tokens"]["r2"].undeclare()  # r2's agent stops: its liveliness token goes away
    expect(r2).to_have_attribute("data-status", "lost", timeout=5_000)
    expect(r2.get_by_test_id("robot-status")).to_have_text("lost")
    expect(r1).to_have_attribute("data-status", "alive")
    shot(page, "monitor-robot-lost.png")


def test_a_full_disk_at_the_store_shows_as_an_alarm_until_it_clears(page, fleet):
    s = fleet["session"]
    banner = page.get_by_test_id("store-alarm")
    expect(banner).to_be_hidden()

    def status(alarm: str, pending: int) -> None:
        s.put(keys.store_status(SITE), messages.encode(messages.StoreStats(
            time.time(), 10, 5, 0, recording="runs/anomalies.mcap", reports=3, write_errors=int(bool(alarm)),
            pending=pending, alarm=alarm)))

    status("cannot write anomaly recordings: No space left on device", 4)
    expect(banner).to_be_visible(timeout=5_000)
    expect(banner).to_contain_text("No space left on device")
    expect(banner).to_contain_text("4 reports waiting")
    shot(page, "monitor-store-alarm.png")
    status("", 0)  # space is back: the store writes again
    expect(banner).to_be_hidden(timeout=5_000)
