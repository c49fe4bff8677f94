"""CPU per frame as the detector service spends it, the slow path against the fast one (a benchmark, not a test).

    python benchmarks/bench_frame_cost.py [--frames 40] [--rounds 2] [--method store|preset]

The frames are the simulated query pass that ``bench_fleet.py`` replays (sim site ``demo``, 640×480,
rendered once under ``runs/bench/``); the store runs in this process over the clean pass (features and
dense maps prepared, i.e. "reference features cached"), answers each frame's reference query by its camera
pose, and each frame is processed by the service's own call (``detector.compare.against_references``, as
``FrameComparison.process`` makes it): the query's features, the comparison with the best reference, and the
multi-reference confirmation against the next one when the first comparison found regions, by the method the
store calibrated for the camera (``ReferenceReply.method``, as the service does by default; ``--method
preset``: always the preset's). One torch / OpenCV thread; CPU time of this thread (``time.thread_time``).

- **slow path** (before issue 10): the query's features from ``backend.extract``, and every comparison runs
  XFeat again for the dense maps it needs (the query's once, each reference's);
- **fast path** (now): the query's features and dense map from one network pass (``Pipeline.extract``),
  each reference's dense map from the store (computed once per keyframe, ``ReferenceQuery.dense``).

The two paths alternate frame by frame (machine load hits both alike), and their reports are compared:
they must be identical (the speed-up changes no output). One OpenCV SIFT extraction of the same frame is
timed beside them, because hosts of this machine kind differ by 2.5× (issue 10): the 120 ms target is
about 1.7× one SIFT extraction on the host that set it, and the ✓/✗ line reads it so (``bench_fleet.against_host``).
Prints a markdown table and the ✓/✗ line, and
how many of the confirmation's second comparisons stopped after matching (``detector.compare.NeedsRegions``).
``--onnx`` adds the fast path with XFeat's network in ONNX Runtime (``runtime = "onnxruntime"``, the
``[onnx]`` extra; the store and the other two paths then run torch), its reports compared with the torch
fast path's. ``--contiguous`` adds the fast path as it was before XFeat's backbone went channels_last with
its BatchNorms folded and its non-maximum suppression to OpenCV (``detector.learned.strict_maxima``), so the
three are measured in one process. ``--ahead`` adds the service's matching ahead (``detector.compare.Spares``):
two worker processes, the frame compared on one while the other matches the next reference, against the same
worker alone — wall ms from the query's features to the report (what the frame waits), reports compared.
Every path's confirmation matches the service's ``confirm_keypoints`` strongest keypoints of each side;
``--confirm-all`` adds the fast path with the confirmation at every keypoint (as before 2026-12-17, 19:30 UTC),
whose reports differ where the fewer points change the second comparison's verdict (counted).
The fast path's row "in its two networks alone" is the CPU of the backend's own calls (XFeat's pass with its
dense map, each LighterGlue matching; each frame's lowest of the rounds): the floor of a frame with these
networks at these settings, were registration, evidence, proposals and verification free.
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40, help="query frames, spread over the pass")
    ap.add_argument("--rounds", type=int, default=2, help="passes over the frames; each frame's lowest CPU is kept")
    ap.add_argument("--backend", default="xfeat-lighterglue")
    ap.add_argument("--method", choices=("store", "preset"), default="store",
                    help="the comparison method: the one the store calibrated for the camera on the clean run (as "
                         "the service's default [detector] method = \"store\"), or always the preset's")
    ap.add_argument("--contiguous", action="store_true",
                    help="also the fast path as it was before channels_last, the folded BatchNorms and the OpenCV "
                         "non-maximum suppression (reports compared with the fast path's)")
    ap.add_argument("--onnx", action="store_true",
                    help="also the fast path with XFeat's network in ONNX Runtime (backend runtime = \"onnxruntime\", "
                         "the [onnx] extra); its reports are compared with the torch fast path's")
    ap.add_argument("--confirm-all", action="store_true",
                    help="add the fast path with the confirmation at every keypoint (confirm_keypoints = 0)")
    ap.add_argument("--ahead", action="store_true",
                    help="also the comparisons in two worker processes, the next reference matched ahead on the "
                         "idle one, against one worker alone: wall ms per frame, reports compared")
    args = ap.parse_args(argv)

    import cv2
    import msgspec
    import numpy as np
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    import bench_fleet as bf

    from detector.compare import against_references
    from detector.features import get_backend
    from detector.pipeline import Pipeline
    from detector.service import default_conf as SERVICE_CONF
    from fleet import images, messages
    from fleet.geometry import interpolate
    from store.serve import ReferenceStore, load_run

    conf = bf.fleet_conf("tcp/127.0.0.1:1", 1, args.backend)
    if args.onnx:  # the store's and the slow / fast paths' backend in torch, whatever is installed
        conf = msgspec.structs.replace(conf, detector=msgspec.structs.replace(
            conf.detector, backend_conf={**conf.detector.backend_conf, "runtime": "torch"}))
    clean, query = bf.sim_runs(conf, None)
    frames, poses = bf.load_query(query)
    store = ReferenceStore(load_run(clean, conf), conf)
    store.prepare(args.backend)
    st = store.backend(args.backend)
    be = st.pipeline.backend
    cam = conf.robots[0].cameras[0]
    sift = get_backend("sift", {"threads": 1})
    slow, fast = Pipeline(conf.detector.preset, backend=be), Pipeline(conf.detector.preset, backend=be)
    paths = {"slow": slow, "fast": fast}
    if args.onnx:
        paths["onnx"] = Pipeline(conf.detector.preset, backend=get_backend(
            args.backend, {**st.pipeline.backend.conf, "threads": 1, "runtime": "onnxruntime"}))
    if args.contiguous:
        from kornia.feature import XFeat

        before = get_backend(args.backend, {**st.pipeline.backend.conf, "threads": 1, "channels_last": False,
                                            "fold_batchnorm": False})
        before._extractor._nms = XFeat._nms
        paths["contiguous"] = Pipeline(conf.detector.preset, backend=before)
    if args.confirm_all:
        paths["all"] = Pipeline(conf.detector.preset, backend=be)
    n_confirm = int(SERVICE_CONF["confirm_keypoints"])
    jobs = []
    for f in frames[:: max(1, len(frames) // args.frames)][: args.frames]:
        base = interpolate(poses, f.stamp, max_gap=1.0)
        if base is None:
            continue
        q = messages.ReferenceQuery("r1", cam.name, base.compose(cam.extrinsics), top_k=conf.store.top_k,
                                    backend=args.backend, dense=2)
        reply = messages.decode(messages.encode(store.answer(q)), messages.ReferenceReply)  # as on the bus
        if reply.candidates:
            jobs.append((images.frame_image(f), reply))

    # The fast path's time in the two networks (the backend's XFeat pass with its dense map, and each
    # LighterGlue matching, pre- and post-processing included): what is left of a frame if everything else
    # (registration, evidence, proposals, verification, the confirmation's glue) cost nothing.
    in_nets = [0.0]
    timing = [False]

    def timed(f: Any) -> Any:
        def call(*a: Any, **k: Any) -> Any:
            if not timing[0]:
                return f(*a, **k)
            c0 = time.thread_time()
            try:
                return f(*a, **k)
            finally:
                in_nets[0] += (time.thread_time() - c0) * 1e3
        return call

    for name in ("extract_dense", "match"):
        setattr(be, name, timed(getattr(be, name)))

    def run(pipe: Pipeline, img: np.ndarray, reply: messages.ReferenceReply, fast_path: bool):
        c0 = time.thread_time()
        qf = pipe.extract(img) if fast_path else be.extract(img)
        rep, _, _, _, _ = against_references(  # the service's own call (FrameComparison.process)
            pipe, img, qf, reply, reply.delta, lambda kf: images.decode(kf.jpeg, "jpeg"),
            float(SERVICE_CONF["confirm_iou"]), use_method=args.method == "store", use_dense=fast_path,
            confirm_keypoints=0 if pipe is paths.get("all") else n_confirm)
        return (time.thread_time() - c0) * 1e3, msgspec.structs.replace(rep, timings_ms={})

    from detector import compare as compare_mod

    asked = {True: 0, False: 0}  # the confirmation's second comparisons: regions needed / stopped after matching
    needs = compare_mod.NeedsRegions.__call__

    def counting(self: Any, overlap: Any, matched: Any) -> bool:
        out = needs(self, overlap, matched)
        asked[out] += 1
        return out

    compare_mod.NeedsRegions.__call__ = counting
    cpu = {k: [np.inf] * len(jobs) for k in (*paths, "sift", "nets")}
    same = same_onnx = same_contiguous = same_all = 0
    for _ in range(max(1, args.rounds)):
        for i, (img, reply) in enumerate(jobs):
            reps = {}
            for k, pipe in paths.items():
                pipe._dense_cache.clear()  # no maps of this frame's images yet (the slow path's premise)
                in_nets[0], timing[0] = 0.0, k == "fast"
                t, reps[k] = run(pipe, img, reply, k != "slow")
                timing[0] = False
                cpu[k][i] = min(cpu[k][i], t)
                if k == "fast":
                    cpu["nets"][i] = min(cpu["nets"][i], in_nets[0])
            c0 = time.thread_time()
            sift.extract(img)
            cpu["sift"][i] = min(cpu["sift"][i], (time.thread_time() - c0) * 1e3)
            same += reps["slow"] == reps["fast"]
            same_onnx += "onnx" in reps and reps["onnx"] == reps["fast"]
            same_contiguous += "contiguous" in reps and reps["contiguous"] == reps["fast"]
            same_all += "all" in reps and reps["all"] == reps["fast"]
    n = len(jobs) * max(1, args.rounds)
    ahead_rows = _ahead(conf, jobs, args.rounds, float(SERVICE_CONF["confirm_iou"]), args.method == "store",
                        n_confirm) if args.ahead else None
    chosen = {r.method for _, r in jobs}
    preset_s = f"the preset's ({conf.detector.preset})"
    method = (f"the store's for this camera: {', '.join(sorted(m or preset_s for m in chosen))}"
              if args.method == "store" else preset_s)
    med = {k: float(np.median(v)) for k, v in cpu.items()}
    mean = {k: float(np.mean(v)) for k, v in cpu.items()}
    print(f"`python benchmarks/bench_frame_cost.py {' '.join(argv if argv is not None else sys.argv[1:])}`: "
          f"{len(jobs)} frames × {args.rounds} rounds, backend {be.name} {be.settings()}, one thread, "
          f"load average {os.getloadavg()[0]:.2f}; method {method}; reports identical in {same} of {n} frame runs"
          + (f"; the ONNX Runtime path's reports equal to the torch fast path's in {same_onnx} of {n}" if args.onnx
             else "")
          + (f"; the contiguous path's reports equal to the fast path's in {same_contiguous} of {n}" if args.contiguous
             else "")
          + (f"; the confirmation at every keypoint gives the fast path's reports in {same_all} of {n}"
             if args.confirm_all else "")
          + f"; the confirmation's comparisons at the {n_confirm} strongest keypoints per side; second comparisons "
          f"(confirmation) stopped after matching in {asked[False]} of "
          f"{asked[False] + asked[True]}\n")
    print("| path | CPU ms / frame, median | mean | ÷ one SIFT extraction (median) |\n|---|---|---|---|")
    labels = (("slow", "slow path (before)"), ("fast", "fast path (now)"),
              ("contiguous", "fast path, XFeat as loaded (contiguous, BatchNorm apart) and kornia's NMS (before)"),
              ("onnx", "fast path, XFeat in ONNX Runtime"),
              ("all", "fast path, the confirmation at every keypoint (before)"),
              ("nets", "… of the fast path, in its two networks alone (XFeat's pass, LighterGlue's matchings)"),
              ("sift", "one OpenCV SIFT extraction"))
    for k, label in labels:
        if k not in cpu:
            continue
        print(f"| {label} | {med[k]:.0f} | {mean[k]:.0f} | {med[k] / med['sift']:.2f} |")
    if ahead_rows is not None:
        wall, same_ahead, used, ahead_cpu = ahead_rows
        print(f"\nIn worker processes (`--ahead`): wall ms from the query's features to the report, one worker alone "
              f"against two with the next reference matched ahead on the idle one; reports identical in "
              f"{same_ahead} of {n}; matchings ahead used by the confirmation in {used} of {n}, CPU of a matching "
              f"ahead {np.median(ahead_cpu):.0f} ms (median)\n")
        print("| path | wall ms / frame, median | mean | p90 |\n|---|---|---|---|")
        for k, label in (("alone", "one worker"), ("ahead", "two workers, the next reference matched ahead")):
            print(f"| {label} | {np.median(wall[k]):.0f} | {np.mean(wall[k]):.0f} | {np.percentile(wall[k], 90):.0f} |")
    ok, shown = bf.against_host(med["fast"], bf.CPU_TARGET_MS, (med["sift"],), "of the same frames")  # as the issue
    print(f"\n{'✓' if ok else '✗'} CPU per frame ≤ {bf.CPU_TARGET_MS:.0f} ms (fast path, median): {shown}; fast ÷ slow "
          f"{med['fast'] / med['slow']:.2f}; its two networks alone {med['nets']:.0f} ms "
          f"({med['nets'] / med['sift']:.2f}×), everything else {med['fast'] - med['nets']:.0f} ms (difference of the "
          "medians)")
    return 0 if same == n and (ahead_rows is None or ahead_rows[1] == n) else 1


def _ahead(conf: Any, jobs: list, rounds: int, iou: float, use_method: bool, keypoints: int
           ) -> tuple[dict, int, int, list]:
    """The comparisons of each frame in a worker process, alone and with the next reference matched ahead on a
    second one (as the service does when a worker is idle): wall ms per frame, identical reports, uses."""
    import msgspec
    import numpy as np

    from detector.compare import Spares, against_references
    from detector.pool import start_pool
    from fleet import images

    pool = start_pool(conf, 2, "bench-worker")
    spares = Spares(pool)
    wall: dict[str, list[float]] = {"alone": [np.inf] * len(jobs), "ahead": [np.inf] * len(jobs)}
    same = used = 0
    ahead_cpu: list[float] = []
    try:
        own = pool[0]
        for _ in range(max(1, rounds)):
            for i, (img, reply) in enumerate(jobs):
                qf = own.extract(img)
                reps = {}
                for k in ("alone", "ahead"):
                    spares.working(own, True)
                    t0 = time.perf_counter()
                    rep, _, _, _, _ = against_references(
                        own, img, qf, reply, reply.delta, lambda kf: images.decode(kf.jpeg, "jpeg"), iou,
                        use_method=use_method, confirm_keypoints=keypoints,
                        ahead=(lambda rf, q: spares.match_ahead(own, rf, q)) if k == "ahead" else None)
                    wall[k][i] = min(wall[k][i], (time.perf_counter() - t0) * 1e3)
                    spares.working(own, False)
                    reps[k] = rep
                t = reps["ahead"].timings_ms
                used += t.get("ahead_used", 0.0) > 0
                if "ahead_cpu_ms" in t:
                    ahead_cpu.append(t["ahead_cpu_ms"])
                same += (msgspec.structs.replace(reps["alone"], timings_ms={})
                         == msgspec.structs.replace(reps["ahead"], timings_ms={}))
    finally:
        spares.close()
        for w in pool:
            w.close()
    return wall, same, used, ahead_cpu or [float("nan")]


if __name__ == "__main__":
    sys.exit(main())
