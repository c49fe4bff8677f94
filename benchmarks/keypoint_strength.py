"""Are XFeat's weaker keypoints evidence? Static-match share of the strongest half against the rest.

    python benchmarks/keypoint_strength.py ../shared/data/obchange_livingarea [DATASET ...] [--keypoints 1024]

For each comparison of a dataset (runs mode: reference by pose, as ``fleetwatch eval``; pairs mode: the
listed pairs) the default pipeline extracts ``--keypoints`` XFeat keypoints per image and registers the pair;
the query's keypoints are then split by detection score into the strongest ``--keypoints / 2`` and the rest,
and the share of each that is statically matched (``detector.registration``: consistent with the pair's
geometry at any depth) is printed. On change-free content nearly every keypoint has a counterpart, so a
lower share means keypoints that go unmatched for want of texture, not because something changed: the
reason the default keeps 512 (``detector.learned.XFeatLighterGlue.default_conf``, BENCHMARKS.md).
Δ is fixed (``--delta``, 0.7: the self-calibrated Δ of both shared real sets at 1024 keypoints).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="+", type=Path, help="fleetwatch datasets (docs/dataset.md)")
    ap.add_argument("--keypoints", type=int, default=1024, help="XFeat keypoints extracted per image")
    ap.add_argument("--delta", type=float, default=0.7)
    args = ap.parse_args(argv)
    import cv2
    import torch

    from detector.evaluate import build_jobs, default_conf
    from detector.pipeline import Pipeline
    from fleet.dataset import load_dataset

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    pipe = Pipeline("default", {"backend_conf": {"max_keypoints": args.keypoints}})
    half = args.keypoints // 2
    print(f"`python benchmarks/keypoint_strength.py {' '.join(str(d) for d in args.datasets)} --keypoints "
          f"{args.keypoints}`: XFeat, Δ {args.delta:g}\n")
    print(f"| dataset | comparisons | query keypoints | statically matched: strongest {half} | the rest |")
    print("|---|---|---|---|---|")
    for path in args.datasets:
        jobs, _, _ = build_jobs(load_dataset(path), dict(default_conf))
        strong, weak, n, kps = [0, 0], [0, 0], 0, 0
        for job in jobs:
            if job.load_ref is None:
                continue
            query, ref = job.load_query(), job.load_ref()
            qf = pipe.extract(query)
            _, trace = pipe.compare_traced(ref, query, pipe.extract(ref), qf, args.delta)
            if trace.query_matched is None:
                continue
            matched = np.asarray(trace.query_matched, bool)
            order = np.argsort(-qf.scores, kind="stable")
            for acc, idx in ((strong, order[:half]), (weak, order[half:])):
                acc[0] += int(matched[idx].sum())
                acc[1] += len(idx)
            n += 1
            kps += len(qf)
        share = [f"{a / b:.1%} of {b}" if b else "–" for a, b in (strong, weak)]
        print(f"| {path.name} | {n} | {kps / max(n, 1):.0f} per frame | {share[0]} | {share[1]} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
