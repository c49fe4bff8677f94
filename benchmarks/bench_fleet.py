"""Fleet benchmark: bus overhead per frame, robots one detector sustains, scale-out, store lookup at 100 k.

    python benchmarks/bench_fleet.py [--backend xfeat-lighterglue] [--seconds 20] [--quick]

Everything runs as in ``fleetwatch up``: a router in this process, the store and the detector(s) as
``spawn`` children, robots published from this process (a simulated query pass of sim site ``demo``,
rendered once and cached under ``runs/bench/``, replayed with wall-clock stamps: its recorded 20 Hz poses and
the frame nearest in time at ``--hz``; the robots' loop sleeps until its next message, so it takes ~1 % of a
core with eight robots and leaves the two cores to the detector it measures).

1. **Latency**: one robot at 1 Hz. ``latency_ms`` (frame put → report put, the publisher's clock) against
   ``pipeline_ms`` (the detector's own time in extract + compare, measured in the service): the rest is
   bus + codecs + pose sync + the store query. Target: ≤ 2 % of the per-frame cost.
2. **Robots sustained** by one detector at ``--hz`` per robot: N robots for ``--seconds`` each; sustained
   while ≥ 95 % of frames get a report and p95 latency ≤ 1 s. ``--workers`` sets the detector's comparison
   workers (default ``auto``: one process per core); ``--baseline`` runs each load with ``workers = 1`` (the
   single-process path) just before, for the ratio.
3. **Scale-out** (a ramp of several counts, or ``--scaleout``): the same saturating load served by one and by
   two detectors (rendezvous-shared), one worker each.

``python benchmarks/bench_fleet.py --robots 8 --hz 1`` is the acceptance run of issue 10: it ends with one
✓/✗ line per target (8 robots at 1 Hz: ≥ 95 % reported and p95 ≤ 1 s; CPU per frame ≤ 120 ms and latency
≤ 250 ms at one robot). The detector matches the next reference ahead on an idle worker (``[detector]
match_ahead``, ``detector.compare.Spares``); the CPU line counts the frame's own work, the table shows both,
and ``--no-ahead`` runs the same without it. One OpenCV SIFT extraction of the query frames is timed before
and after the loads (``sift_probe``): hosts of this kind differ by 2.5× and a host's state moves, so the CPU
and the one-robot latency lines are read as the issue reads every target, as ratios to it (the 120 ms stood for
~1.7×, so the 250 ms for ~3.5×; ``against_host``); the eight-robot lines stay absolute (a fixed load).
4. **Store lookup** at 100 k keyframes (a 10 km patrol, one every 0.1 m): ``KeyframeIndex.query`` and
   ``ReferenceStore.answer`` (no features), in-process, median of 2000 queries near the path.

Prints a markdown table (paste into BENCHMARKS.md, section "Fleet").
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CAMERA = """
  [[robots.cameras]]
  name = "front"
  rate_hz = 1.0
  intrinsics = { width = 640, height = 480, fx = 500.0, fy = 500.0, cx = 320.0, cy = 240.0 }
  extrinsics = { position = [0.2, 0.0, 1.2], orientation = [-0.5, 0.5, -0.5, 0.5] }
"""


def fleet_conf(endpoint: str, n_robots: int, backend: str):
    from fleet import config

    text = [f'site = "bench"\n[bus]\nmode = "router"\nlisten = ["{endpoint}"]\n',
            f'[store]\nroot = "{ROOT / "runs" / "bench"}"\nrecord_anomalies = false\n',
            f'[detector]\nbackend = "{backend}"\n']
    for i in range(n_robots):
        text.append(f'[[robots]]\nrobot_id = "r{i + 1}"\npose_rate_hz = 20.0\n{CAMERA}')
    return config.loads("\n".join(text), "bench fleet.toml", str(ROOT))


def sim_runs(conf, seconds: float | None) -> tuple[Path, Path]:
    from fleetwatch.sources import write_sim_run

    root = conf.path(conf.store.root)
    cams = list(conf.robots[0].cameras)
    out = []
    for kind in ("reference", "query"):
        p = root / f"bench-demo-{kind}.mcap"
        if not p.is_file():
            t0 = time.perf_counter()
            tmp = p.with_suffix(".partial.mcap")
            write_sim_run(tmp, "demo", 0, "r1", cams, kind=kind, duration=seconds)
            tmp.replace(p)
            print(f"rendered {p} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        out.append(p)
    return out[0], out[1]


def load_query(path: Path):
    from fleet.geometry import StampedPose
    from fleet.messages import Frame, PoseMsg
    from store.mcap_io import read_messages

    frames, poses = [], []
    for m in read_messages(path):
        if isinstance(m, Frame):
            frames.append(m)
        elif isinstance(m, PoseMsg):
            poses.append(StampedPose(m.stamp, m.pose))
    return frames, poses


class Robots:
    """N robots replaying the query pass at ``rate`` Hz (staggered), poses at 20 Hz, wall-clock stamps."""

    def __init__(self, session, conf, frames, poses, n: int, rate: float) -> None:
        import zenoh

        from fleet import bus, keys

        enc = zenoh.Encoding(bus.MSGPACK)
        self.ids = [f"r{i + 1}" for i in range(n)]
        self.img = {r: session.declare_publisher(keys.image(conf.site, r, "front"), encoding=enc, express=True,
                                                 congestion_control=zenoh.CongestionControl.BLOCK) for r in self.ids}
        self.pose = {r: session.declare_publisher(keys.pose(conf.site, r), encoding=enc) for r in self.ids}
        self.frames, self.poses, self.rate = frames, poses, rate
        self.sent: dict[str, list[tuple[int, float]]] = {r: [] for r in self.ids}
        self.cpu_share = float("nan")  # their thread's CPU time over their run ÷ wall time (zenoh's threads not in it)
        self.stop = threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self) -> None:
        """Each robot replays the recorded pass from its own offset: every recorded pose and the frame nearest
        in time, stamped on the wall clock with the recorded spacing. The recorded poses are sent as they are
        (no resampling here: the detector interpolates, as for a real robot), and the loop sleeps until its
        next message, so the simulated robots take little of the two cores the detector is measured on."""
        import bisect

        import msgspec

        from fleet import messages

        run_t0 = self.frames[0].stamp
        span = self.frames[-1].stamp - run_t0
        frame_t = [f.stamp for f in self.frames]
        pose_t = [p.stamp for p in self.poses]
        wall0 = time.time()
        cpu0 = time.thread_time()
        n = len(self.ids)
        next_frame = {r: wall0 + 0.3 + i / (self.rate * n) for i, r in enumerate(self.ids)}  # poses first
        seqs = dict.fromkeys(self.ids, 0)
        pseqs = dict.fromkeys(self.ids, 0)
        offsets = {r: i * span / max(1, n) for i, r in enumerate(self.ids)}  # robots spread along the path
        last_rt: dict[str, float] = {}  # the recorded time each robot's poses were sent up to
        next_pose = wall0
        while not self.stop.is_set():
            now = time.time()
            if now >= next_pose:  # 20 Hz: the recorded poses each robot has passed since the last round
                for r in self.ids:
                    rt = run_t0 + (now - wall0 + offsets[r]) % span
                    after = last_rt.get(r)
                    if after is None or rt < after:  # the start, or the pass begins again: its latest pose
                        first = max(0, bisect.bisect_right(pose_t, rt) - 1)
                    else:
                        first = bisect.bisect_right(pose_t, after)
                    for k in range(first, bisect.bisect_right(pose_t, rt)):
                        self.pose[r].put(messages.encode(messages.PoseMsg(r, now + (pose_t[k] - rt), pseqs[r],
                                                                          self.poses[k].pose)))
                        pseqs[r] += 1
                    last_rt[r] = rt
                next_pose += 0.05
            for r in self.ids:
                if now >= next_frame[r] and now < next_pose - 0.01:  # a pose after the frame follows soon
                    rt = run_t0 + (now - wall0 + offsets[r]) % span
                    k = bisect.bisect_left(frame_t, rt)
                    if k == len(frame_t) or (k > 0 and rt - frame_t[k - 1] <= frame_t[k] - rt):
                        k -= 1  # the nearest recorded frame
                    f = self.frames[k]
                    stamp = now + (f.stamp - rt)
                    msg = msgspec.structs.replace(f, robot_id=r, stamp=stamp, seq=seqs[r])
                    self.img[r].put(messages.encode(msg), attachment=messages.attachment(seqs[r], r))
                    self.sent[r].append((seqs[r], time.monotonic()))
                    seqs[r] += 1
                    next_frame[r] += 1.0 / self.rate
            # the next pose round, or a frame's time (a frame due now waits for the round: see above)
            wake = min(next_pose, *(t for t in next_frame.values() if t > now))
            self.stop.wait(max(0.0, wake - time.time()))
        self.cpu_share = (time.thread_time() - cpu0) / max(1e-9, time.time() - wall0)

    def close(self) -> None:
        self.stop.set()
        self.t.join(5)
        for p in (*self.img.values(), *self.pose.values()):
            p.undeclare()


def run_load(conf, frames, poses, n_robots: int, n_detectors: int, rate: float, seconds: float,
             warm: float = 4.0, threads: int = 0, workers: int | str | None = None, ahead: bool = True) -> dict:
    """Start ``n_detectors`` detectors, publish ``n_robots`` at ``rate`` for ``warm + seconds``; measure.

    ``threads``: the backend's compute threads per detector (0 = library default: all cores); ``workers``:
    the service's comparison workers (None = fleet.toml's ``[detector] workers``, "auto": one process per core);
    ``ahead``: the service's ``match_ahead`` (an idle worker matches the next reference meanwhile).
    """
    import msgspec

    from detector import service
    from fleet import bus, keys, messages
    from fleetwatch import procs

    if threads:
        bconf = dict(conf.detector.backend_conf, threads=threads)
        conf = msgspec.structs.replace(conf, detector=msgspec.structs.replace(conf.detector, backend_conf=bconf))

    reps: list = []
    lock = threading.Lock()

    def cb(sample) -> None:
        try:
            r = messages.decode(sample.payload.to_bytes(), messages.AnomalyReport)
        except messages.MessageError:
            return
        with lock:
            reps.append((time.monotonic(), r))

    dets = []
    for i in range(n_detectors):
        ready = procs.SPAWN.Event()
        dets.append(procs.spawn(service.main, conf, f"d{i + 1}", None, name=f"d{i + 1}", ready_event=ready,
                                service_conf={"handover_s": 0.5, "workers": workers, "match_ahead": ahead}))
        if not ready.wait(300):
            raise RuntimeError("detector did not start")
    with bus.open_session(bus.client_of(conf.bus)) as s:
        sub = s.declare_subscriber(keys.all_anomalies(conf.site), cb)
        robots = Robots(s, conf, frames, poses, n_robots, rate)
        time.sleep(warm)
        t0 = time.monotonic()
        time.sleep(seconds)
        t1 = time.monotonic()
        robots.close()
        time.sleep(2.0)
        sub.undeclare()
    procs.stop(dets, timeout=20)
    sent = {(r, q) for r, v in robots.sent.items() for q, w in v if t0 <= w < t1}
    with lock:
        got = [r for t, r in reps if (r.robot_id, r.seq) in sent]
        in_window = [r for t, r in reps if t0 <= t < t1]
    ok = [r for r in got if r.report.status == "ok"]
    lat = [r.latency_ms for r in got]
    pipe = [r.report.timings_ms.get("pipeline_ms", float("nan")) for r in ok]
    cpu = [r.report.timings_ms["cpu_ms"] for r in ok if "cpu_ms" in r.report.timings_ms]
    own = [r.report.timings_ms["cpu_ms"] - r.report.timings_ms.get("ahead_cpu_ms", 0.0) for r in ok
           if "cpu_ms" in r.report.timings_ms]  # without a matching ahead on an idle worker
    early = [r for r in ok if "ahead_cpu_ms" in r.report.timings_ms]
    confirmed = [r for r in ok if r.report.timings_ms.get("confirm_ms", 0.0) > 1.0]
    over = [r.latency_ms - r.report.timings_ms["pipeline_ms"] for r in ok if "pipeline_ms" in r.report.timings_ms]
    tm = [r.report.timings_ms for r in ok if "service_ms" in r.report.timings_ms]
    in_service = [t["service_ms"] - t["pipeline_ms"] for t in tm]  # decode, pose, store wait, report build
    transit = [r.latency_ms - r.report.timings_ms["service_ms"] for r in ok if "service_ms" in r.report.timings_ms]
    return {
        "offered_fps": len(sent) / (t1 - t0), "reported_fps": len(in_window) / (t1 - t0),
        "share_reported": len(got) / max(1, len(sent)), "n": len(got), "ok": len(ok),
        "lat_p50": float(np.percentile(lat, 50)) if lat else float("nan"),
        "lat_p95": float(np.percentile(lat, 95)) if lat else float("nan"),
        "pipe_p50": float(np.nanmedian(pipe)) if pipe else float("nan"),
        "cpu_p50": float(np.median(cpu)) if cpu else float("nan"),
        "cpu_mean": float(np.mean(cpu)) if cpu else float("nan"),
        "own_p50": float(np.median(own)) if own else float("nan"),
        "share_ahead": len(early) / max(1, len(ok)),
        "share_ahead_used": sum(r.report.timings_ms.get("ahead_used", 0.0) > 0 for r in early) / max(1, len(ok)),
        "share_confirmed": len(confirmed) / max(1, len(ok)),
        "over_p50": float(np.median(over)) if over else float("nan"),
        "in_service_p50": float(np.median(in_service)) if in_service else float("nan"),
        "store_wait_p50": float(np.median([t["store_wait_ms"] for t in tm])) if tm else float("nan"),
        "transit_p50": float(np.median(transit)) if transit else float("nan"),
        "robots_cpu": robots.cpu_share,  # this benchmark's simulated robots, on the detector's cores
        "reasons": sorted({r.report.reason.split(':')[0] for r in got if r.report.status != 'ok'})[:3],
    }


def sift_probe(frames, n: int = 20, rounds: int = 2) -> float:
    """CPU ms of one OpenCV SIFT extraction (one thread; each of ``n`` query frames' lowest of ``rounds``, as
    ``bench_frame_cost.py`` takes it; their median): the host's speed now.

    Hosts of this machine kind differ by 2.5× and one host's state moves between runs, so the per-frame targets
    are read as ratios to this (``against_host``; issue 10: 120 ms stood for ~1.7× one SIFT extraction on the
    host that set it), measured before and after the loads of the same run."""
    import cv2

    from detector.features import get_backend
    from fleet import images

    cv2.setNumThreads(1)
    sift = get_backend("sift", {"threads": 1})
    imgs = [images.frame_image(f) for f in frames[:: max(1, len(frames) // n)][:n]]
    sift.extract(imgs[0])  # the first call also allocates
    cpu = [np.inf] * len(imgs)
    for _ in range(rounds):
        for i, img in enumerate(imgs):
            c0 = time.thread_time()
            sift.extract(img)
            cpu[i] = min(cpu[i], (time.thread_time() - c0) * 1e3)
    return float(np.median(cpu))


# The targets as ratios to one SIFT extraction (its own reading: "120 ms is about 1.7× that", so its
# host extracted SIFT in ~70.6 ms); a frame's cost and a lone frame's latency scale with the host, and hosts
# of this kind differ by 2.5×. The eight-robot lines stay absolute: a fixed load is a heavier one on a slower
# host, so a queue's share reported and p95 do not scale with its speed.
SIFT_MS_OF_TARGETS = 120.0 / 1.7
CPU_TARGET_MS, LATENCY_TARGET_MS = 120.0, 250.0


def against_host(value_ms: float, target_ms: float, sift_ms: Sequence[float],
                 probes: str = "before / after the loads") -> tuple[bool, str]:
    """Is ``value_ms`` within ``target_ms``, read as the issue reads its targets: as a ratio to one SIFT
    extraction on this host (``sift_probe``, before and after the loads)? Met when the ratio to the *faster*
    probe (the stricter reading) is within the target's ratio, whatever the milliseconds: a fast host can be
    under the milliseconds and over the ratio. ``probes`` names the SIFT timings in the text. Returns the
    verdict and the figures it stands on."""
    ratios = [value_ms / s for s in sift_ms]
    limit = target_ms / SIFT_MS_OF_TARGETS
    ok = max(ratios) <= limit
    shown = " / ".join(f"{r:.2f}×" for r in ratios)
    return ok, (f"{value_ms:.0f} ms = {shown} one SIFT extraction {probes} (the target "
                f"stands for ~{limit:.2f}×)")


def store_lookup(n: int = 100_000, queries: int = 2000) -> tuple[float, float]:
    """Median ms of ``KeyframeIndex.query`` and of ``ReferenceStore.answer`` at ``n`` keyframes."""
    from fleet.geometry import OPTICAL_FROM_BASE_FORWARD, Pose
    from fleet.index import KeyframeIndex
    from fleet.messages import ReferenceQuery
    from store.serve import ReferenceStore, RefFrame

    rng = np.random.default_rng(0)
    # a 10 km patrol: keyframes every 0.1 m along a wandering path (the density of a 5 Hz camera at 0.5 m/s)
    yaw = np.cumsum(rng.normal(0.0, 0.05, n))
    pos = np.stack([np.cumsum(0.1 * np.cos(yaw)), np.cumsum(0.1 * np.sin(yaw)), np.full(n, 1.2)], 1)
    from scipy.spatial.transform import Rotation

    rots = Rotation.from_euler("z", yaw[:, None]) * OPTICAL_FROM_BASE_FORWARD
    poses = [Pose.from_rt(rots[i], pos[i]) for i in range(n)]
    jpeg = b"\xff\xd8" + bytes(30_000)
    frames = [RefFrame(f"k{i}", "r1", "front", float(i), p, jpeg) for i, p in enumerate(poses)]
    conf = fleet_conf("tcp/127.0.0.1:1", 1, "orb")
    store = ReferenceStore(frames, conf, {"cache": False})
    idx = KeyframeIndex(poses)
    qs = [Pose(tuple(poses[i].position + rng.normal(0, 0.2, 3) * [1, 1, 0]), poses[i].orientation)
          for i in rng.integers(0, n, queries)]
    t_idx, t_ans = [], []
    for q in qs:
        t0 = time.perf_counter()
        idx.query(q, 1.0, 30.0, 3)
        t1 = time.perf_counter()
        store.answer(ReferenceQuery("r1", "front", q, top_k=3))
        t2 = time.perf_counter()
        t_idx.append((t1 - t0) * 1e3)
        t_ans.append((t2 - t1) * 1e3)
    return statistics.median(t_idx), statistics.median(t_ans)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", default="xfeat-lighterglue")
    ap.add_argument("--seconds", type=float, default=20.0, help="measurement window per load point")
    ap.add_argument("--robots", default="2,4,6,8,10",
                    help="robot counts for the sustained-load ramp; one number (e.g. 8) = the acceptance run only")
    ap.add_argument("--hz", type=float, default=1.0, help="frame rate of each robot (default: %(default)s)")
    ap.add_argument("--workers", default="auto",
                    help="detector comparison workers: auto (one process per core) or N (1 = in process)")
    ap.add_argument("--baseline", action="store_true",
                    help="also run the load with workers = 1 (the single-process path), interleaved, for the ratio")
    ap.add_argument("--scaleout", action="store_true", help="also measure one vs two detector processes")
    ap.add_argument("--quick", action="store_true", help="store lookup only (no fleet)")
    ap.add_argument("--no-ahead", action="store_true",
                    help="the detector without matching ahead ([detector] match_ahead = false), for the ratio")
    args = ap.parse_args()
    workers = args.workers if args.workers == "auto" else int(args.workers)

    import os

    import torch

    torch.set_num_threads(2)
    load0 = f"{os.getloadavg()[0]:.2f}"
    accept: list[tuple[str, bool, str]] = []
    rows = []
    t_idx, t_ans = store_lookup()
    rows.append(("store lookup, 100 k keyframes: KeyframeIndex.query / ReferenceStore.answer (median)",
                 f"{t_idx:.3f} ms / {t_ans:.3f} ms", "≤ 1 ms"))
    if not args.quick:
        import os

        from fleet import bus
        from fleet.config import BusConf
        from fleetwatch import procs
        from store import serve

        cores = os.cpu_count() or 1
        counts = [int(x) for x in args.robots.split(",")]
        nmax = max(counts + [12])
        # a router on a port the system picks (bound, not probed); the fleet joins the one it reports
        with bus.open_router(BusConf(mode="router", listen=["tcp/127.0.0.1:0"])) as router:
            ep = bus.bound_endpoints(router)[0]
            conf = fleet_conf(ep, nmax, args.backend)
            clean, query = sim_runs(conf, None)
            frames, poses = load_query(query)
            sift_before = sift_probe(frames)
            ready = procs.SPAWN.Event()
            st = procs.spawn(serve.main, conf, [str(clean)], name="store", ready_event=ready)
            try:
                if not ready.wait(900):
                    raise RuntimeError("store did not start")
                ahead = not args.no_ahead
                lat = run_load(conf, frames, poses, 1, 1, args.hz, args.seconds, workers=workers, ahead=ahead)
                share = lat["over_p50"] / lat["pipe_p50"] * 100
                rows.append(("latency frame → report, 1 robot at 1 Hz (p50 / p95)",
                             f"{lat['lat_p50']:.0f} / {lat['lat_p95']:.0f} ms", ""))
                rows.append(("pipeline's own time per frame (p50, in the service)", f"{lat['pipe_p50']:.0f} ms", ""))
                rows.append(("CPU per frame, 1 robot (p50 / mean; the worker's CPU time in extract + compare + "
                             "confirmation, and a matching ahead on the idle worker)",
                             f"{lat['cpu_p50']:.0f} / {lat['cpu_mean']:.0f} ms", ""))
                rows.append(("… without the matching ahead (p50); frames with one / whose confirmation used it",
                             f"{lat['own_p50']:.0f} ms; {lat['share_ahead'] * 100:.0f} % / "
                             f"{lat['share_ahead_used'] * 100:.0f} %", "≤ 120 ms"))
                rows.append(("bus + codec + sync + store query (p50 of latency − pipeline)",
                             f"{lat['over_p50']:.1f} ms = {share:.1f} %", "≤ 2 %"))
                rows.append(("… of which: bus in + out and mailbox / in the service besides the pipeline "
                             "(JPEG decode, pose, store wait, report) / of that, store wait after extraction (p50)",
                             f"{lat['transit_p50']:.1f} / {lat['in_service_p50']:.1f} / "
                             f"{lat['store_wait_p50']:.1f} ms", ""))
                sustained = 0
                ramp = []
                by_n: dict[int, dict] = {}
                for n in counts:
                    if args.baseline:  # the single-process path under the same load, just before
                        b = run_load(conf, frames, poses, n, 1, args.hz, args.seconds, workers=1)
                        print(f"{n} robots, workers = 1: {b}", file=sys.stderr)
                        rows.append((f"baseline: {n} robots at {args.hz:g} Hz, one worker in process (workers = 1): "
                                     "reported / p95 latency / CPU per frame p50",
                                     f"{b['share_reported'] * 100:.0f} % / {b['lat_p95']:.0f} ms / "
                                     f"{b['cpu_p50']:.0f} ms", ""))
                    r = by_n[n] = run_load(conf, frames, poses, n, 1, args.hz, args.seconds, workers=workers,
                                           ahead=ahead)
                    ramp.append(f"{n}: {r['share_reported'] * 100:.0f} %, p95 {r['lat_p95']:.0f} ms")
                    print(f"{n} robots: {r}", file=sys.stderr)
                    if r["share_reported"] >= 0.95 and r["lat_p95"] <= 1000:
                        sustained = n
                    else:
                        break
                rows.append((f"robots sustained by one detector at {args.hz:g} Hz each (≥ 95 % reported, "
                             f"p95 ≤ 1 s), workers = {args.workers}", f"{sustained}  ({'; '.join(ramp)})", "≥ 8"))
                target_n = counts[-1]
                if target_n not in by_n:  # the ramp stopped early: the acceptance load is measured all the same
                    by_n[target_n] = run_load(conf, frames, poses, target_n, 1, args.hz, args.seconds, workers=workers,
                                              ahead=ahead)
                    print(f"{target_n} robots: {by_n[target_n]}", file=sys.stderr)
                last = by_n[target_n]
                rows.append((f"{target_n} robots at {args.hz:g} Hz, workers = {args.workers}: reported / p50 / p95 "
                             "latency / CPU per frame p50 and mean / share of frames confirmed against a 2nd reference"
                             " / with a matching ahead / the simulated robots' CPU (their thread in this process, on "
                             "the same cores; the bus's own threads not counted)",
                             f"{last['share_reported'] * 100:.0f} % ({last['reported_fps']:.2f} reports/s) / "
                             f"{last['lat_p50']:.0f} / {last['lat_p95']:.0f} ms / {last['cpu_p50']:.0f} and "
                             f"{last['cpu_mean']:.0f} ms / {last['share_confirmed'] * 100:.0f} % / "
                             f"{last['share_ahead'] * 100:.0f} % / {last['robots_cpu'] * 100:.1f} % of a core", ""))
                accept = [
                    (f"{target_n} robots at {args.hz:g} Hz: ≥ 95 % of frames reported", last["share_reported"] >= 0.95,
                     f"{last['share_reported'] * 100:.1f} %"),
                    (f"{target_n} robots at {args.hz:g} Hz: p95 latency ≤ 1 s", last["lat_p95"] <= 1000,
                     f"{last['lat_p95']:.0f} ms"),
                ]
                n_sat = nmax
                if args.scaleout or len(counts) > 1:
                    one = run_load(conf, frames, poses, n_sat, 1, args.hz, args.seconds, workers=1)
                    two = run_load(conf, frames, poses, n_sat, 2, args.hz, args.seconds, threads=max(1, cores // 2),
                                   workers=1)
                    print(f"one: {one}\ntwo: {two}", file=sys.stderr)
                    rows.append((f"throughput, {n_sat} robots at {args.hz:g} Hz: one detector, one worker (all "
                                 f"{cores} cores) → two detectors ({max(1, cores // 2)} thread(s) each)",
                                 f"{one['reported_fps']:.2f} → {two['reported_fps']:.2f} reports/s "
                                 f"(× {two['reported_fps'] / max(1e-9, one['reported_fps']):.2f})",
                                 "≥ 1.8 where cores allow"))
            finally:
                procs.stop([st], timeout=20)
            sift_after = sift_probe(frames)
            rows.append(("host speed: one OpenCV SIFT extraction of the query frames (CPU ms, one thread, median of "
                         "20 frames' lowest of 2), before / after the loads",
                         f"{sift_before:.0f} / {sift_after:.0f} ms", ""))
            if accept:  # the per-frame lines as the issue reads them: ratios to the host's speed, before and after
                sift = (sift_before, sift_after)
                ok, shown = against_host(lat["own_p50"], CPU_TARGET_MS, sift)
                accept.append(("CPU per frame ≤ 120 ms (1 robot, reference features cached, p50, without the "
                               "matching ahead on the idle worker)", ok, f"{shown}; with it {lat['cpu_p50']:.0f} ms"))
                accept.append(("latency frame → report at 1 robot ≤ 250 ms (p50)",
                               *against_host(lat["lat_p50"], LATENCY_TARGET_MS, sift)))
    import os

    print(f"\nbackend `{args.backend}`, {os.cpu_count()} CPU cores, load average before "
          f"{load0}, after {os.getloadavg()[0]:.2f}; `python benchmarks/bench_fleet.py {' '.join(sys.argv[1:])}`\n")
    print("| measure | value | target |\n|---|---|---|")
    for name, value, target in rows:
        print(f"| {name} | {value} | {target} |")
    if not args.quick:
        print("\nacceptance (issue 10):")
        for what, ok, value in accept:
            print(f"  {'✓' if ok else '✗'} {what}: {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
