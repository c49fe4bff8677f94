"""CPU cost of one comparison on real frames, presets interleaved frame by frame (a benchmark, not a test).

    python benchmarks/bench_real_cost.py ../shared/data/obchange_livingarea --presets default,homography

Each query frame of the dataset (runs mode: its reference chosen by pose, as ``fleetwatch eval`` does) is
compared by every preset in turn, one torch / OpenCV thread, and the process CPU time of each ``compare``
call is recorded. What the detector service has before it compares is prepared beforehand, so the times are
matching plus everything after it: the features of both images, and for a preset that uses dense maps the
query's map (the service gets it from the query's one extraction pass, ``Pipeline.extract``) and the
reference's raw map (the store sends it with the keyframe, ``ref_dense``). Without the maps, the default
would run XFeat twice more per comparison, which the service does not. Presets alternate frame by frame
so that load on a shared machine hits them alike; the table gives the median and mean CPU ms per frame
and the ratio to the first preset.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--presets", default="default,homography")
    ap.add_argument("--rounds", type=int, default=2, help="passes over the frames; each call's lowest time is kept")
    args = ap.parse_args(argv)
    import cv2
    import numpy as np
    import torch

    from detector.evaluate import build_jobs, default_conf
    from detector.features import get_backend
    from detector.pipeline import Pipeline
    from detector.presets import DEFAULT_CONF
    from fleet.dataset import load_dataset

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    backend = get_backend(DEFAULT_CONF["backend"])
    presets = [p for p in args.presets.split(",") if p]
    pipes = {p: Pipeline(p, backend=backend) for p in presets}
    jobs = [j for j in build_jobs(load_dataset(args.dataset), dict(default_conf))[0] if j.ref_key is not None]
    dense = next((pipe for pipe in pipes.values() if pipe.wants_dense), None)
    frames = []
    for j in jobs:
        ref, query = j.load_ref(), j.load_query()
        if dense is None:
            frames.append((ref, query, backend.extract(ref), backend.extract(query), None, None))
        else:  # one pass each for features and raw dense map, as the service and the store compute them
            (rf, r_blob), (qf, q_blob) = dense.extract_with_dense(ref), dense.extract_with_dense(query)
            frames.append((ref, query, rf, qf, r_blob, q_blob))
    cpu: dict[str, list[float]] = {p: [float("inf")] * len(frames) for p in presets}
    for _ in range(max(1, args.rounds)):
        for i, (ref, query, rf, qf, r_blob, q_blob) in enumerate(frames):
            for p in presets:
                pipe = pipes[p]
                if pipe.wants_dense:  # the query's map as its extraction left it (untimed, as in the service)
                    pipe.remember_dense(query, backend.dense_map(q_blob))
                t = time.process_time()
                pipe.compare(ref, query, ref_feats=rf, query_feats=qf, delta=0.7,
                             ref_dense=r_blob if pipe.wants_dense else None)
                cpu[p][i] = min(cpu[p][i], (time.process_time() - t) * 1e3)
    base = float(np.median(cpu[presets[0]]))
    print(f"`python benchmarks/bench_real_cost.py {args.dataset} --presets {args.presets} --rounds {args.rounds}`, "
          f"{len(frames)} frames, Δ = 0.7, one thread\n")
    print("| preset | CPU ms / frame, median | mean | ratio to " + presets[0] + " (median) |\n|---|---|---|---|")
    for p in presets:
        med = float(np.median(cpu[p]))
        print(f"| {p} | {med:.0f} | {float(np.mean(cpu[p])):.0f} | {med / base:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
