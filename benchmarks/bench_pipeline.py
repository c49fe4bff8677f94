"""Pipeline cost beyond extraction + matching: ``compare`` stage times at 640×480 (a benchmark, not a test).

Usage: ``python benchmarks/bench_pipeline.py [--pairs N] [--backend sift] [--presets default,paper]``.
Features are extracted once per generated pair (``detector.synth``: added, removed, replaced and
change-free pairs over four scenes), so the timed calls measure matching plus everything after it; the
table gives the median and 90th percentile of each stage (``timings_ms``) and the process CPU time per
call. The target: the default preset's ``compare`` (everything after matching) ≤ 150 ms of CPU. Prints a
markdown table.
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
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # this checkout's code, not the fleetwatch the venv has installed

STAGES = ("match", "overlap", "photometric", "regions", "compare")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=24, help="generated pairs (spread over kinds and scenes)")
    ap.add_argument("--backend", default="sift")
    ap.add_argument("--presets", default="default,paper")
    ap.add_argument("--rounds", type=int, default=2, help="timing rounds; the lowest median is kept")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    from detector.features import get_backend
    from detector.pipeline import Pipeline
    from detector.synth import make_pair

    backend = get_backend(args.backend, None)
    kinds, scenes = ("added", "removed", "replaced", "none"), ("astronaut", "coffee", "chelsea", "procedural")
    pairs = []
    for i in range(args.pairs):
        p = make_pair(kinds[i % 4], scene=scenes[(i // 4) % 4], seed=i)
        pairs.append((p.ref, p.query, backend.extract(p.ref), backend.extract(p.query)))
    print(f"# bench_pipeline: {args.pairs} pairs 640×480, backend {args.backend}, 1 thread, "
          f"opencv {cv2.__version__}, numpy {np.__version__}\n")
    print("| preset | " + " | ".join(f"{s} ms (med / p90)" for s in STAGES) + " | CPU ms / call (med) |")
    print("|---" * (len(STAGES) + 2) + "|")
    for preset in args.presets.split(","):
        pipe = Pipeline(preset, backend=backend)
        best: dict[str, list[float]] | None = None
        for _ in range(args.rounds):
            stage: dict[str, list[float]] = {s: [] for s in STAGES}
            stage["cpu"] = []
            for ref, query, rf, qf in pairs:
                c = time.process_time()
                r = pipe.compare(ref, query, ref_feats=rf, query_feats=qf)
                stage["cpu"].append((time.process_time() - c) * 1e3)
                for s in STAGES:
                    if s in r.timings_ms:
                        stage[s].append(r.timings_ms[s])
            if best is None or np.median(stage["cpu"]) < np.median(best["cpu"]):
                best = stage
        assert best is not None

        def cell(v: list[float]) -> str:
            return f"{np.median(v):.1f} / {np.percentile(v, 90):.1f}" if v else "–"

        print(f"| {preset} | " + " | ".join(cell(best[s]) for s in STAGES) + f" | {np.median(best['cpu']):.1f} |")


if __name__ == "__main__":
    main()
