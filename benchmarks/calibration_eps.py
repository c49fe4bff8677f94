"""DBSCAN eps calibrated once per camera vs the per-frame knee, on change-free simulated pairs.

A change-free pair: frame i of the simulator's clean reference run against frame i of a query run with no
change and no nuisance (same pose, new sensor noise). On such a pair every DBSCAN cluster of the paper
preset is a false alarm. Compared, per backend: eps calibrated once from the reference run's frames
(``calibrate`` → ``Calibration.eps``, the mean of per-image k-distance knees) and used for every frame, vs
the knee recomputed on each frame from the query's own unmatched points (the old behaviour).

    python benchmarks/calibration_eps.py --backends orb sift xfeat-lighterglue
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # this checkout's code, not the fleetwatch the venv has installed

from detector.calibrate import calibrate, dbscan_eps  # noqa: E402
from detector.homography import dbscan as _dbscan  # noqa: E402
from detector.pipeline import Pipeline  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--backends", nargs="+", default=["orb", "sift", "xfeat-lighterglue"])
    ap.add_argument("--site", default="office")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    import torch

    from agents.sim import make_site
    from fleet.geometry import CameraModel

    torch.set_num_threads(a.threads)
    cv2.setNumThreads(a.threads)
    warnings.simplefilter("ignore", UserWarning)
    cam = CameraModel(width=320, height=240, fx=250.0, fy=250.0, cx=160.0, cy=120.0)
    site = make_site(a.site, a.seed)
    ref = site.run("reference", n_frames=a.frames, camera=cam)
    query = site.run("query", seed=3, n_frames=a.frames, camera=cam, changes="none", nuisances="none")
    rf = [ref.frame(i).image for i in range(a.frames)]
    qf = [query.frame(i).image for i in range(a.frames)]
    print(f"# eps on change-free pairs — {time.strftime('%Y-%m-%d')}, site {a.site} seed {a.seed}, 320×240, "
          f"{a.frames} frames, threads {a.threads}\n")
    print("| backend | Δ* | calibrated eps px | clusters per pair, calibrated eps | clusters per pair, per-frame knee "
          "| per-frame eps px |")
    print("|---|---|---|---|---|---|")
    for name in a.backends:
        pipe = Pipeline("paper", backend=name, conf={"segmenter": None})
        cal = calibrate(pipe.backend, list(zip(rf[:-1], rf[1:], strict=True)), camera="front")
        pipe.conf["eps"] = cal.eps
        ours, old, old_eps = [], [], []
        for i in range(0, a.frames, 2):
            rep, tr = pipe.compare_traced(rf[i], qf[i], delta=cal.delta)
            if rep.status != "ok":
                continue
            ours.append(sum(r.source == "cluster" for r in rep.regions))
            # the old rule: the knee of this frame's own unmatched points in the overlap
            unm = tr.query_kp[~tr.query_matched]
            if tr.overlap_mask is not None:
                xi = np.clip(np.round(unm[:, 0]).astype(int), 0, tr.overlap_mask.shape[1] - 1)
                yi = np.clip(np.round(unm[:, 1]).astype(int), 0, tr.overlap_mask.shape[0] - 1)
                unm = unm[tr.overlap_mask[yi, xi] > 0]
            e = dbscan_eps(unm, k=pipe.conf["min_pts"])
            old_eps.append(e)
            old.append(len(set(_dbscan(unm, e, pipe.conf["min_pts"])) - {-1}))
        print(f"| {name} | {cal.delta:g} | {cal.eps:.2f} | {' '.join(map(str, ours))} (mean {np.mean(ours):.1f}) "
              f"| {' '.join(map(str, old))} (mean {np.mean(old):.1f}) | {np.mean(old_eps):.1f} |", flush=True)


if __name__ == "__main__":
    main()
