"""Soak: a simulated fleet for N minutes, the router killed (-9) and restarted twice, memory watched.

What runs (``fleetwatch up``'s pieces, through ``fleetwatch.procs``): a router in its own process (so it can
be killed alone — in ``fleetwatch up`` it lives in the parent), the store with a short simulated clean run,
one detector, the monitor and ``--robots`` simulated robots whose camera publishes at ``--rate-hz``. This
script is one more client: it counts every frame and every report on the bus.

Printed every minute: RSS (MB) of every process. At the end: frames seen, reports received, frames that
never got a report ("lost", excluding the last 15 s still in flight), the detector's own drops (newest-frame
policy under load), and the restarts survived (every process still alive, frames and reports flowing again
after each router restart, with the time it took).

    .venv/bin/python benchmarks/soak.py --minutes 30            # the issue's run: 8 robots at 1 Hz
    .venv/bin/python benchmarks/soak.py --minutes 4 --robots 4  # a short check

Not in CI (minutes of wall time, and the numbers depend on the host's load).
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ROUTER = """
import sys, time, json
sys.path.insert(0, {root!r})
from fleet import bus
from fleet.config import BusConf
with bus.open_router(BusConf(mode="router", listen=[{ep!r}])):
    print("ready", flush=True)
    while True:
        time.sleep(1)
"""


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_router(ep: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", ROUTER.format(root=str(ROOT), ep=ep)], stdout=subprocess.PIPE,
                         text=True)
    assert p.stdout.readline().strip() == "ready", "router did not start"
    return p


class Counter:
    """Frames and reports seen on the bus, by (robot, seq); the detector's Stats (drops)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.frames: dict[tuple[str, int], float] = {}
        self.reports: set[tuple[str, int]] = set()
        self.stats: dict[str, dict] = {}
        self.last_frame = self.last_report = 0.0

    def on_frame(self, sample) -> None:
        from fleet import messages

        try:
            f = messages.decode(sample.payload.to_bytes(), messages.Frame)
        except messages.MessageError:
            return
        with self.lock:
            self.frames[(f.robot_id, f.seq)] = time.monotonic()
            self.last_frame = time.monotonic()

    def on_report(self, sample) -> None:
        from fleet import messages

        try:
            r = messages.decode(sample.payload.to_bytes(), messages.AnomalyReport)
        except messages.MessageError:
            return
        with self.lock:
            self.reports.add((r.robot_id, r.seq))
            self.last_report = time.monotonic()

    def on_stats(self, sample) -> None:
        from fleet import messages

        try:
            s = messages.decode(sample.payload.to_bytes(), messages.Stats)
        except messages.MessageError:
            return
        with self.lock:
            self.stats[s.robot_id] = {"frames": s.frames, "reports": s.reports, "drops": s.drops,
                                      "errors": s.errors, "cannot_compare": s.cannot_compare}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="duration (default: %(default)s)")
    ap.add_argument("--robots", type=int, default=8, help="simulated robots (default: %(default)s)")
    ap.add_argument("--rate-hz", type=float, default=1.0, help="camera rate per robot (default: %(default)s)")
    ap.add_argument("--backend", default="orb", help="detector backend (default: %(default)s)")
    ap.add_argument("--size", default="320x240", help="camera size (default: %(default)s)")
    ap.add_argument("--kills", type=int, default=2, help="router kill -9 + restarts during the run")
    ap.add_argument("--down-s", type=float, default=3.0, help="seconds the router stays dead each time")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = ap.parse_args()

    import logging

    from agents import agent
    from detector import service
    from fleet import bus, config, keys
    from fleetwatch import procs
    from fleetwatch.sources import open_source, write_sim_run
    from fleetwatch.up import router_conf
    from monitor import server
    from store import serve

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(processName)s %(name)s: %(message)s")
    w, h = (int(v) for v in args.size.split("x"))
    tmp = Path(tempfile.mkdtemp(prefix="fleetwatch-soak-"))
    ep = f"tcp/127.0.0.1:{free_port()}"
    robots = "\n".join(f"""
[[robots]]
robot_id = "r{i + 1}"
pose_rate_hz = 10.0
  [[robots.cameras]]
  name = "front"
  rate_hz = {args.rate_hz}
  intrinsics = {{ width = {w}, height = {h}, fx = {w * 500 / 640}, fy = {w * 500 / 640}, cx = {w / 2}, cy = {h / 2} }}
  extrinsics = {{ position = [0.2, 0.0, 1.2], orientation = [-0.5, 0.5, -0.5, 0.5] }}
""" for i in range(args.robots))
    (tmp / "fleet.toml").write_text(f"""site = "soak"
[bus]
mode = "router"
listen = ["{ep}"]
[store]
root = "runs"
runs = ["clean.mcap"]
[detector]
backend = "{args.backend}"
delta = 0.2
[monitor]
port = 0
database = "monitor.sqlite"
{robots}""")
    conf = config.load(tmp / "fleet.toml")
    (tmp / "runs").mkdir()
    r1 = conf.robots[0]
    print(f"soak: {args.robots} robots at {args.rate_hz} Hz ({w}×{h}, {args.backend}) for {args.minutes} min, "
          f"{args.kills} router kills; work dir {tmp}", flush=True)
    write_sim_run(tmp / "runs" / "clean.mcap", "demo", 0, r1.robot_id, list(r1.cameras), kind="reference",
                  duration=60.0)
    conf = router_conf(conf, [ep])
    router = start_router(ep)
    children: list = []
    counter = Counter()
    results: dict = {"robots": args.robots, "rate_hz": args.rate_hz, "minutes": args.minutes, "rss_mb": [],
                     "restarts": []}
    try:
        ready = procs.SPAWN.Event()
        children.append(procs.spawn(serve.main, conf, [str(tmp / "runs" / "clean.mcap")], name="store",
                                    ready_event=ready))
        assert ready.wait(600), "store not ready"
        ready = procs.SPAWN.Event()
        children.append(procs.spawn(service.main, conf, "d1", None, name="detector-d1", ready_event=ready))
        assert ready.wait(300), "detector not ready"
        ready, url = procs.SPAWN.Event(), procs.SPAWN.Queue(1)
        children.append(procs.spawn(server.main, conf, name="monitor", ready_event=ready, url_out=url))
        assert ready.wait(60), "monitor not ready"
        for i, r in enumerate(conf.robots):
            children.append(procs.spawn(agent.main, conf, r.robot_id,
                                        f"sim:demo:seed=0:kind=query:path={'main' if i % 2 == 0 else 'second'}",
                                        name=f"agent-{r.robot_id}", agent_conf={"loop": True}, opener=open_source))
        with bus.join(conf.bus) as sess:
            subs = [sess.declare_subscriber(keys.all_images(conf.site), counter.on_frame),
                    sess.declare_subscriber(keys.all_anomalies(conf.site), counter.on_report),
                    sess.declare_subscriber(keys.all_stats(conf.site), counter.on_stats)]
            t0 = time.monotonic()
            end = t0 + args.minutes * 60
            kill_at = [t0 + (k + 1) * (end - t0) / (args.kills + 1) for k in range(args.kills)]
            next_rss = t0
            kills: list[float] = []
            names = ["router", *[p.name for p, _ in children]]
            print("minute  " + "  ".join(f"{n:>11}" for n in names) + "   frames  reports", flush=True)
            while True:
                now = time.monotonic()
                last_row = now >= end
                if now >= next_rss or last_row:
                    pids = [router.pid, *[p.pid for p, _ in children]]
                    row = [rss_mb(pid) for pid in pids]
                    minute = round((now - t0) / 60, 1)
                    results["rss_mb"].append({"minute": minute, **dict(zip(names, row, strict=True))})
                    with counter.lock:
                        nf, nr = len(counter.frames), len(counter.reports)
                    print(f"{(now - t0) / 60:6.1f}  " + "  ".join(f"{v:11.0f}" if v else f"{'dead':>11}" for v in row)
                          + f"  {nf:7d}  {nr:7d}", flush=True)
                    next_rss += 60
                if last_row:
                    break
                if kill_at and now >= kill_at[0]:
                    kill_at.pop(0)
                    router.send_signal(signal.SIGKILL)
                    router.wait(10)
                    killed = time.monotonic()
                    kills.append(killed)
                    print(f"  router killed (-9) at {(killed - t0) / 60:.1f} min; down {args.down_s:.0f} s", flush=True)
                    time.sleep(args.down_s)
                    router = start_router(ep)
                    restarted = time.monotonic()
                    back = {"frames": None, "reports": None}
                    while time.monotonic() - restarted < 120 and None in back.values():
                        with counter.lock:
                            if back["frames"] is None and counter.last_frame > restarted:
                                back["frames"] = counter.last_frame - restarted
                            if back["reports"] is None and counter.last_report > restarted:
                                back["reports"] = counter.last_report - restarted
                        time.sleep(0.1)
                    dead = [p.name for p, _ in children if not p.is_alive()]
                    ok = None not in back.values() and not dead
                    results["restarts"].append({"at_min": round((killed - t0) / 60, 2), "survived": ok,
                                                "frames_back_s": back["frames"], "reports_back_s": back["reports"],
                                                "dead": dead})
                    fmt = {k: "never" if v is None else f"{v:.1f} s" for k, v in back.items()}
                    print(f"  router restarted: frames back after {fmt['frames']}, reports after {fmt['reports']}, "
                          f"dead children: {dead or 'none'}", flush=True)
                dead = [p.name for p, _ in children if not p.is_alive()]
                if dead:
                    print(f"  children died: {dead}", flush=True)
                    results["died"] = dead
                    break
                time.sleep(0.5)
            time.sleep(3)  # reports of the last frames
            for s in subs:
                s.undeclare()
        with counter.lock:
            cutoff = time.monotonic() - 15
            settled = {k for k, t in counter.frames.items() if t < cutoff}
            lost = sorted(settled - counter.reports)
            near = sum(any(abs(counter.frames[k] - t) < 15 for t in kills) for k in lost)
            stats = dict(counter.stats)
        drops = sum(s["drops"] for s in stats.values())
        results.update(frames=len(counter.frames), reports=len(counter.reports), settled_frames=len(settled),
                       lost=len(lost), lost_within_15s_of_a_kill=near, detector_drops=drops, detector_stats=stats,
                       restarts_survived=sum(r["survived"] for r in results["restarts"]))
        print(f"frames seen {len(counter.frames)}, reports {len(counter.reports)}; of {len(settled)} frames older "
              f"than 15 s, {len(lost)} got no report ({near} of them within 15 s of a router kill; detector drops "
              f"by its newest-frame policy: {drops})")
        print(f"restarts survived: {results['restarts_survived']}/{len(results['restarts'])}")
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=1))
    finally:
        order = sorted(children, key=lambda pe: not pe[0].name.startswith("agent"))  # agents first
        codes = procs.stop([pe for pe in order if pe[0].name.startswith("agent")], timeout=15)
        codes += procs.stop([pe for pe in order if not pe[0].name.startswith("agent")], timeout=20)
        router.kill()
        router.wait(10)
        print(f"children exited {dict(zip([p.name for p, _ in order], codes, strict=True))}")
    return 0 if results.get("restarts_survived", 0) == args.kills and "died" not in results else 1


if __name__ == "__main__":
    sys.exit(main())
