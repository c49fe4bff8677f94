"""Simulator speed: frames per second at 640×480 on one core, per site (a benchmark, not a test).

Usage: ``python benchmarks/bench_sim.py [--frames N] [--sites office,warehouse,plant]``.
Times a query run's ``frame(i)`` (render + camera effects + ground truth) after the scene is prepared,
and the bare render. Reports wall-clock and process CPU time (the CPU number is the one to compare on a
shared machine). Prints a markdown table.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # this checkout's code, not the fleetwatch the venv has installed

def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--sites", default="office,warehouse,plant")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    from agents.sim import make_site

    rows = []
    for name in args.sites.split(","):
        t = time.perf_counter()
        site = make_site(name, 1)
        run = site.run("query", seed=1, n_frames=args.frames * 4, nuisances="mild")
        run.frame(0)  # scene preparation: faces, textures, light maps of what is in view
        setup = time.perf_counter() - t
        idx = list(range(0, 4 * args.frames, 4))
        for label, fn in (("frame()", run.frame), ("render only", run.render)):
            w, c = time.perf_counter(), time.process_time()
            n_gt = 0
            for i in idx:
                out = fn(i)
                n_gt += len(getattr(out, "gt", []))
            wall, cpu = time.perf_counter() - w, time.process_time() - c
            rows.append((name, label, len(idx), 1000 * wall / len(idx), 1000 * cpu / len(idx), len(idx) / cpu, setup))
    print("| site | what | frames | wall ms/frame | CPU ms/frame | frames/s (CPU) | site+scene setup s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]:.1f} | {r[4]:.1f} | {r[5]:.1f} | {r[6]:.1f} |")


if __name__ == "__main__":
    main()
