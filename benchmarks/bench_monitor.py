"""Monitor benchmark: report → incident latency through SSE, and CPU / memory under a fleet's load.

The monitor runs in a spawned process, as under ``fleetwatch up``. This process holds the router session
and plays ``--robots`` robots orbiting their own patch of the site: poses at ``--pose-hz``, one
``AnomalyReport`` per robot per second (``--report-hz``, with real JPEG query/reference frames, 0–2
regions of boxes at fixed places, so most sightings merge into existing incidents and a few start new
ones), one ``Stats`` per robot per second. An SSE client on ``/api/events`` times each report from
publish to its ``incident`` event. Every ``--sample-s`` the monitor's RSS and CPU are printed: memory
must stay flat (bounded caches), whatever the run length.

    /work/venv/bin/python benchmarks/bench_monitor.py --minutes 10
"""

from __future__ import annotations

import argparse
import http.client
import json
import math
import multiprocessing as mp
import os
import signal
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgspec

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # this checkout's code, not the fleetwatch the venv has installed

from fleet import bus, keys, messages  # noqa: E402
from fleet.config import BusConf, CameraConf, FleetConfig, MonitorConf, RobotConf  # noqa: E402
from monitor import server  # noqa: E402
from monitor import synthetic as syn  # noqa: E402

SITE = "bench"
CLK = os.sysconf("SC_CLK_TCK")


def proc_sample(pid: int) -> tuple[float, float]:
    """(CPU seconds user+system, RSS MiB) of a process, from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    cpu = (int(parts[11]) + int(parts[12])) / CLK
    rss = 0.0
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1]) / 1024
    return cpu, rss


def precompute(robots: int, frames: int) -> dict[str, list[messages.AnomalyReport]]:
    """One orbit of reports per robot (the publisher only restamps them: its CPU stays out of the way)."""
    out = {}
    for r in range(robots):
        cx, cy = (r % 4) * 12.0, (r // 4) * 12.0
        boxes = [syn.Box(cx, cy, label="box"), syn.Box(cx + 1.5, cy - 1.0, kind="missing"),
                 syn.Box(cx - 1.2, cy + 1.4, source="cluster")]
        reps = []
        for i in range(frames):
            base = syn.orbit(cx, cy, 4.0, float(i), period=float(frames), phase=r)
            # a box is reported on half the frames it is visible in (detectors are not perfect)
            vis = [b for k, b in enumerate(boxes) if (i + k) % 2 == 0][:2]
            reps.append(syn.make_report(f"r{r}", "front", i, 0.0, base, vis))
        out[f"r{r}"] = reps
    return out


class SseTimer(threading.Thread):
    """Reads /api/events and records, per (robot, seq), when its incident event arrived."""

    def __init__(self, host: str, port: int):
        super().__init__(daemon=True)
        self.host, self.port = host, port
        self.arrived: dict[tuple[str, int], float] = {}
        self.stop = threading.Event()
        self.lock = threading.Lock()

    def run(self) -> None:
        conn = http.client.HTTPConnection(self.host, self.port, timeout=30)
        conn.request("GET", "/api/events")
        resp = conn.getresponse()
        event = None
        try:
            while not self.stop.is_set():
                line = resp.readline()
                if not line:
                    break
                line = line.decode().rstrip("\n")
                if line.startswith("event:"):
                    event = line[6:].strip()
                elif line.startswith("data:") and event == "incident":
                    t = time.time()
                    s = json.loads(line[5:]).get("sighting")
                    if s:
                        with self.lock:
                            self.arrived.setdefault((s["robot_id"], s["seq"]), t)
        finally:
            conn.close()


_PROBE_JS = """() => {
  window.__cards = {};
  window.__events = {};
  new MutationObserver((muts) => {
    const t = Date.now();
    for (const m of muts) for (const n of m.addedNodes)
      if (n.dataset && n.dataset.incidentId && !(n.dataset.incidentId in window.__cards))
        window.__cards[n.dataset.incidentId] = t;
  }).observe(document.getElementById("feed"), {childList: true});
  const es = new EventSource("/api/events");
  es.addEventListener("incident", (ev) => {
    const d = JSON.parse(ev.data);
    if (d.sighting) window.__events[d.sighting.seq] = [Date.now(), d.id];
  });
}"""


def browser_latency(url: str, session, samples: int) -> list[tuple[float, float]]:
    """(publish → SSE event in the page, publish → card in the DOM) in ms, for brand-new incidents.

    Times are ``Date.now()`` in chromium against ``time.time()`` here: the same machine clock.
    """
    chromium = "/usr/bin/chromium"
    if not Path(chromium).exists():
        return []
    from playwright.sync_api import sync_playwright

    out = []
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium, headless=True, args=[
            "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
            "--disable-sync", "--no-first-run", "--disable-quic"])
        try:
            page = b.new_page(viewport={"width": 1440, "height": 900})
            page.goto(url)
            page.wait_for_selector("[data-testid=conn-status][data-state=open]")
            page.evaluate(_PROBE_JS)
            time.sleep(0.5)
            for i in range(samples):
                x = 3.0 * i  # a row of new objects south of the patrols
                seq = 10_000 + i
                rep = syn.make_report("probe", "front", seq, time.time(), syn.base_pose(x, -12.0, math.pi / 2),
                                      [syn.Box(x, -9.0, label=f"probe{i}")])
                data = messages.encode(rep)
                t0 = time.time()
                session.put(keys.anomalies(SITE, "probe", "front"), data)
                page.wait_for_function(
                    f"window.__events[{seq}] && window.__cards[window.__events[{seq}][1]]", timeout=10_000)
                ev, inc_id = page.evaluate(f"window.__events[{seq}]")
                card = page.evaluate(f"window.__cards[{inc_id}]")
                out.append((ev - t0 * 1000, card - t0 * 1000))
                time.sleep(0.3)
        finally:
            b.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--robots", type=int, default=8)
    ap.add_argument("--report-hz", type=float, default=1.0)
    ap.add_argument("--pose-hz", type=float, default=10.0)
    ap.add_argument("--sample-s", type=float, default=30.0, help="print RSS / CPU every this many seconds")
    ap.add_argument("--browser-samples", type=int, default=10, help="publish → card visible in chromium (0: skip)")
    args = ap.parse_args()

    interrupted = threading.Event()  # Ctrl-C / SIGTERM end the run early, still printing the results
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: interrupted.set())
    tmp = Path(tempfile.mkdtemp(prefix="bench_monitor_"))
    print(f"precomputing reports for {args.robots} robots …", flush=True)
    frames = 60
    reports = precompute(args.robots, frames)
    ctx = mp.get_context("spawn")
    # the router and the page on ports the system picks (bound, not probed), read back from each
    with bus.open_router(BusConf(mode="router", listen=["tcp/127.0.0.1:0"])) as s:
        conf = FleetConfig(
            site=SITE,
            robots=[RobotConf(f"r{r}", [CameraConf("front", syn.INTRINSICS, syn.EXTRINSICS)])
                    for r in range(args.robots)],
            bus=BusConf(mode="router", listen=bus.bound_endpoints(s)),
            monitor=MonitorConf(port=0, database=str(tmp / "monitor.sqlite")),
        )
        tokens = [s.liveliness().declare_token(keys.robot_alive(SITE, f"r{r}")) for r in range(args.robots)]
        stop, ready, url_out = ctx.Event(), ctx.Event(), ctx.Queue(1)
        proc = ctx.Process(target=server.main, args=(conf, stop, ready), kwargs={"url_out": url_out}, daemon=True)
        proc.start()
        if not ready.wait(60):
            raise SystemExit("monitor did not start")
        url = url_out.get(timeout=5).rstrip("/")
        hport = int(url.rsplit(":", 1)[1])
        timer = SseTimer("127.0.0.1", hport)
        timer.start()
        time.sleep(0.5)
        browser = browser_latency(url, s, args.browser_samples) if args.browser_samples else []

        published: dict[tuple[str, int], float] = {}
        rows = []
        t_start = time.monotonic()
        cpu0, rss0 = proc_sample(proc.pid)
        last_sample = (t_start, cpu0)
        rows.append((0.0, rss0, 0.0))
        head = f"{'t [s]':>7} {'RSS [MiB]':>10} {'CPU [%]':>8} {'reports':>8} {'incidents':>9} {'DB [MiB]':>9}"
        print("\n" + head, flush=True)
        print(f"{0:7.0f} {rss0:10.1f} {'':>8} {0:8d} {0:9d} {0:9.1f}", flush=True)
        pose_dt = 1.0 / args.pose_hz
        report_every = max(1, round(args.pose_hz / args.report_hz))
        tick = 0
        n_reports = 0
        next_t = time.monotonic()
        end = t_start + args.minutes * 60
        while time.monotonic() < end and not interrupted.is_set():
            now_wall = time.time()
            for r in range(args.robots):
                rid = f"r{r}"
                i = (tick // report_every) % frames
                cx, cy = (r % 4) * 12.0, (r // 4) * 12.0
                base = syn.orbit(cx, cy, 4.0, (tick % (report_every * frames)) / report_every, period=float(frames),
                                 phase=r)
                s.put(keys.pose(SITE, rid), messages.encode(messages.PoseMsg(rid, now_wall, tick, base)))
                if tick % report_every == r % report_every:
                    seq = tick
                    rep = msgspec.structs.replace(reports[rid][i], seq=seq, stamp=now_wall)
                    if rep.report.regions:
                        published[(rid, seq)] = time.time()
                    s.put(keys.anomalies(SITE, rid, "front"), messages.encode(rep))
                    n_reports += 1
                    s.put(keys.stats(SITE, rid), messages.encode(messages.Stats(
                        rid, "det", now_wall, 1.0, 80.0, 120.0, tick, n_reports, 0, 0, 0, {"front": 0.6})))
            tick += 1
            next_t += pose_dt
            now = time.monotonic()
            if now - last_sample[0] >= args.sample_s:
                cpu, rss = proc_sample(proc.pid)
                cpu_pct = 100 * (cpu - last_sample[1]) / (now - last_sample[0])
                st = _status(hport)
                db_mb = sum(f.stat().st_size for f in tmp.glob("monitor.sqlite*")) / 2**20
                n_inc = sum(st["incidents"].values())
                print(f"{now - t_start:7.0f} {rss:10.1f} {cpu_pct:8.1f} {st['counters']['reports']:8d} {n_inc:9d} "
                      f"{db_mb:9.1f}", flush=True)
                rows.append((now - t_start, rss, cpu_pct))
                last_sample = (now, cpu)
            time.sleep(max(0.0, next_t - time.monotonic()))
        time.sleep(2.0)
        cpu1, rss1 = proc_sample(proc.pid)
        st = _status(hport)
        timer.stop.set()
        stop.set()
        proc.join(20)
        for t in tokens:
            t.undeclare()

    with timer.lock:
        lat = [(timer.arrived[k] - t0) * 1000 for k, t0 in published.items() if k in timer.arrived]
    missing = len(published) - len(lat)
    dur = time.monotonic() - t_start
    after_warm = [r for r in rows if r[0] >= 60] or rows
    cpus = [r[2] for r in rows[1:]]
    print("\n## Monitor benchmark\n")
    print(f"`python benchmarks/bench_monitor.py --minutes {args.minutes:g} --robots {args.robots}` — "
          f"{args.robots} robots, reports at {args.report_hz:g} Hz each (640×480 JPEG query + reference), poses "
          f"at {args.pose_hz:g} Hz, stats at 1 Hz; {dur / 60:.1f} min, {st['counters']['reports']} reports, "
          f"{st['counters']['sightings']} sightings → {sum(st['incidents'].values())} incidents; dropped "
          f"{st['counters']['dropped']}, errors {st['counters']['errors']}.\n")
    print("| metric | value |")
    print("|---|---|")
    if lat:
        q = statistics.quantiles(lat, n=100)
        print(f"| report published → `incident` SSE event, p50 / p95 / max | {q[49]:.1f} / {q[94]:.1f} / "
              f"{max(lat):.1f} ms ({len(lat)} reports, {missing} without an event) |")
    if browser:
        ev = [b[0] for b in browser]
        card = [b[1] for b in browser]
        print(f"| report published → `incident` event in chromium's EventSource, median / max | "
              f"{statistics.median(ev):.0f} / {max(ev):.0f} ms ({len(browser)} new incidents, idle fleet) |")
        print(f"| report published → incident card in the page's DOM, median / max | "
              f"{statistics.median(card):.0f} / {max(card):.0f} ms |")
    print(f"| monitor CPU, mean / max over {args.sample_s:g} s windows | {statistics.mean(cpus) if cpus else 0:.1f} / "
          f"{max(cpus) if cpus else 0:.1f} % of one core |")
    print(f"| monitor CPU total | {cpu1 - cpu0:.1f} s in {dur:.0f} s ({100 * (cpu1 - cpu0) / dur:.1f} %) |")
    print(f"| monitor RSS start → after 1 min → end | {rss0:.0f} → {after_warm[0][1]:.0f} → {rss1:.0f} MiB "
          f"(max {max(r[1] for r in rows + [(0, rss1, 0)]):.0f}) |")
    print(f"\ndatabase: {tmp / 'monitor.sqlite'}")


def _status(port: int) -> dict:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.request("GET", "/api/status")
        return json.loads(conn.getresponse().read())
    finally:
        conn.close()


if __name__ == "__main__":
    main()
