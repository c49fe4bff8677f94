"""The speed levers of issue 10 that change or may change outputs, timed in one run (a benchmark, not a test).

    python benchmarks/bench_levers.py [--pairs 8] [--rounds 2]

On reference/query pairs of the simulated pass ``bench_fleet.py`` replays (sim site ``demo``, 640×480; each
query frame with its nearest clean-run keyframe by camera position), one torch thread, CPU time of this
thread (``time.thread_time``), variants interleaved pair by pair:

1. XFeat extraction and LighterGlue matching per backend setting: the default (fp32); bf16 "auto"; LighterGlue's
   early exit (``depth_confidence`` 0.95); no point pruning (``width_confidence`` -1); 1024 keypoints; XFeat's
   mutual nearest neighbour (``matcher = "mnn"``). "matches" = median matches above Δ = 0.7.
2. Extracting many keyframes (the store's first start): one at a time with two torch threads against two at
   a time (Python threads) with one torch thread each — wall time, 16 frames.
3. Matching only inside the overlap (the issue's "match only inside the region the pose says overlaps"): per
   pair, the default preset's comparison (Δ = the backend's default) gives the overlap polygon its matches show,
   the part of the query the reference sees; a pose can only predict that region less tightly (it knows no
   depth), so the share of the query's keypoints outside it bounds what such matching could leave out. Printed
   per set (the simulated pairs above, and each ``--dataset``: a fleetwatch dataset's query frames with the
   reference ``fleetwatch eval`` selects by pose) with the reference's distance and angle, and LighterGlue's CPU
   for all of the query's keypoints against only those inside (the reference's side kept whole).

Whether a lever may become a default is decided on quality, side by side (``real_benchmark.py --conf``,
``sim_benchmark.py --conf``; BENCHMARKS.md), not here.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

VARIANTS: dict[str, dict] = {
    "default (fp32, LighterGlue, pruning 0.95)": {},
    "bf16 auto (bfloat16 where the CPU computes it)": {"bf16": "auto"},
    "early exit (depth_confidence 0.95)": {"depth_confidence": 0.95},
    "no pruning (width_confidence -1)": {"width_confidence": -1},
    "1024 keypoints (the default until 2026-12-16)": {"max_keypoints": 1024},
    "mutual nearest neighbour (matcher mnn)": {"matcher": "mnn"},
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--dataset", type=Path, action="append", default=[],
                    help="a fleetwatch dataset whose frames join measurement 3 (repeatable)")
    ap.add_argument("--dataset-frames", type=int, default=30, help="frames per --dataset, spread over it")
    args = ap.parse_args(argv)
    from concurrent.futures import ThreadPoolExecutor

    import cv2
    import numpy as np
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    import bench_fleet as bf

    from detector.features import get_backend
    from fleet import images
    from fleet.geometry import angle_between, interpolate
    from store.serve import load_run

    conf = bf.fleet_conf("tcp/127.0.0.1:1", 1, "xfeat-lighterglue")
    clean, query = bf.sim_runs(conf, None)
    frames, poses = bf.load_query(query)
    refs = load_run(clean, conf)
    ref_pos = np.array([r.camera_pose.position for r in refs])
    cam = conf.robots[0].cameras[0]
    pairs, chosen = [], []
    for f in frames[:: max(1, len(frames) // args.pairs)][: args.pairs]:
        base = interpolate(poses, f.stamp, max_gap=1.0)
        if base is None:
            continue
        pose = base.compose(cam.extrinsics)
        p = np.array(pose.position)
        k = int(np.argmin(np.linalg.norm(ref_pos - p, axis=1)))
        pairs.append((images.decode(refs[k].jpeg, "jpeg"), images.frame_image(f)))
        chosen.append({"distance_m": float(np.linalg.norm(ref_pos[k] - p)),
                       "angle_deg": angle_between(pose, refs[k].camera_pose)})
    backends = {name: get_backend("xfeat-lighterglue", {**vc, "threads": 1}) for name, vc in VARIANTS.items()}
    feats = {name: [(be.extract(r), be.extract(q)) for r, q in pairs] for name, be in backends.items()}
    ext: dict[str, list[float]] = {n: [] for n in VARIANTS}
    mat: dict[str, list[float]] = {n: [] for n in VARIANTS}
    nm: dict[str, list[int]] = {n: [] for n in VARIANTS}
    for _ in range(max(1, args.rounds)):
        for i, (_r, q) in enumerate(pairs):
            for name, be in backends.items():
                c = time.thread_time()
                be.extract(q)
                ext[name].append((time.thread_time() - c) * 1e3)
                rf, qf = feats[name][i]
                c = time.thread_time()
                m = be.match(rf, qf)
                mat[name].append((time.thread_time() - c) * 1e3)
                nm[name].append(len(m.above(0.7)))
    from detector.runtime import cpu_has_bf16

    be = backends[next(iter(VARIANTS))]
    print(f"`python benchmarks/bench_levers.py {' '.join(argv if argv is not None else sys.argv[1:])}`: "
          f"{len(pairs)} sim pairs 640×480 × {args.rounds} rounds, one thread, "
          f"bf16 'auto' → {cpu_has_bf16()} on this CPU, "
          f"load average {os.getloadavg()[0]:.2f}\n")
    print("| variant | extract CPU ms (median) | match CPU ms (median) | matches above Δ 0.7 |\n|---|---|---|---|")
    for name in VARIANTS:
        print(f"| {name} | {np.median(ext[name]):.1f} | {np.median(mat[name]):.1f} | {np.median(nm[name]):.0f} |")

    imgs = [q for _, q in pairs] * max(1, 16 // max(1, len(pairs)))
    walls: dict[str, list[float]] = {"serial": [], "parallel": []}
    for _ in range(max(1, args.rounds)):
        torch.set_num_threads(2)
        t = time.perf_counter()
        for img in imgs:
            be.extract(img)
        walls["serial"].append(time.perf_counter() - t)
        torch.set_num_threads(1)
        t = time.perf_counter()
        with ThreadPoolExecutor(2) as ex:
            list(ex.map(be.extract, imgs))
        walls["parallel"].append(time.perf_counter() - t)
    s, p = min(walls["serial"]), min(walls["parallel"])
    print(f"\nextracting {len(imgs)} frames: one at a time with 2 torch threads {s:.2f} s, two at a time with 1 torch "
          f"thread each {p:.2f} s (× {s / p:.2f})")

    sets = {"simulated pairs (above; the nearest keyframe)": [(r, q, c) for (r, q), c in
                                                              zip(pairs, chosen, strict=True)]}
    for d in args.dataset:
        sets[d.name] = dataset_pairs(d, args.dataset_frames)
    print("\n| pairs | compared | reference distance m / angle ° (p50, p95) | query keypoints outside the overlap "
          "(p50, p95, max) | LighterGlue CPU ms, all / inside only (median) |\n|---|---|---|---|---|")
    for name, ps in sets.items():
        print(overlap_row(name, ps, be, args.rounds))
    return 0


def dataset_pairs(root: Path, n: int) -> list[tuple[Any, Any, dict[str, float]]]:
    """(reference, query, selection) of ``n`` of the dataset's frames, the references as ``fleetwatch eval``
    selects them by pose."""
    from detector.evaluate import _spread, build_jobs
    from detector.evaluate import default_conf as eval_conf
    from fleet.dataset import load_dataset

    jobs, _, _ = build_jobs(load_dataset(root), dict(eval_conf))
    jobs = _spread([j for j in jobs if j.load_ref is not None], n)
    return [(j.load_ref(), j.load_query(), j.selection) for j in jobs]


def overlap_row(name: str, pairs: list[tuple[Any, Any, dict[str, float]]], be: Any, rounds: int) -> str:
    """Measurement 3 for one set of pairs, as a table row."""
    import cv2
    import msgspec
    import numpy as np

    from detector.pipeline import Pipeline

    pipe = Pipeline("default", backend=be)
    outside, t_all, t_in, dist, ang = [], [], [], [], []
    for ref, query, sel in pairs:
        rf, qf = be.extract(ref), be.extract(query)
        rep = pipe.compare(ref, query, rf, qf)
        if rep.status != "ok" or len(rep.overlap) < 3:
            continue
        dist.append(sel.get("distance_m", float("nan")))
        ang.append(sel.get("angle_deg", float("nan")))
        poly = np.asarray(rep.overlap, np.float32).reshape(-1, 1, 2)
        inside = np.array([cv2.pointPolygonTest(poly, (float(x), float(y)), False) >= 0 for x, y in qf.keypoints])
        outside.append(100.0 * (1.0 - inside.mean()) if len(inside) else 0.0)
        sub = msgspec.structs.replace(qf, keypoints=qf.keypoints[inside], scores=qf.scores[inside],
                                      descriptors=qf.descriptors[inside])
        for _ in range(max(1, rounds)):
            c = time.thread_time()
            be.match(rf, qf)
            t_all.append((time.thread_time() - c) * 1e3)
            c = time.thread_time()
            be.match(rf, sub)
            t_in.append((time.thread_time() - c) * 1e3)
    if not outside:
        return f"| {name} | 0 of {len(pairs)} | | | |"

    def pct(v: list[float], digits: int) -> str:
        if np.isnan(v).all():
            return "—"
        return f"{np.nanpercentile(v, 50):.{digits}f}, {np.nanpercentile(v, 95):.{digits}f}"

    return (f"| {name} | {len(outside)} of {len(pairs)} | {pct(dist, 3)} m / {pct(ang, 1)}° | "
            f"{np.percentile(outside, 50):.1f} / {np.percentile(outside, 95):.1f} / {max(outside):.1f} % | "
            f"{np.median(t_all):.1f} / {np.median(t_in):.1f} |")


if __name__ == "__main__":
    sys.exit(main())
