"""Why objects are missed: every proposal of the default method with its cues, against the ground truth.

    python benchmarks/proposal_cues.py ../shared/data/obchange_livingarea [DATASET ...] [--out cues.json]

Runs ``fleetwatch eval``'s own flow (reference by pose, Δ self-calibrated, confirmation off) with the
default preset's verification relaxed so that every proposal is measured, then scores each cue against
the default thresholds (``detector.regions.DEFAULT_CONF``). Per dataset it prints how many ground-truth
boxes have a proposal at IoU ≥ 0.3 at all ("reachable": the ceiling of the verification), which cues the
best-fitting proposal of each reachable box fails, and the median cues of proposals on an object against
the others. Frames the method hands to the homography method (planar scenes) have no proposals here.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from detector.evaluate import build_jobs, default_conf, evaluate  # noqa: E402
from detector.pipeline import Pipeline  # noqa: E402
from detector.regions import DEFAULT_CONF  # noqa: E402
from fleet.dataset import load_dataset  # noqa: E402
from fleet.geometry import box_iou  # noqa: E402

RELAXED = {"min_unmatched": 0, "margin": 0, "ratio": 0, "min_change": 0, "max_ncc": 1.1, "min_descriptor": 0,
           "min_context": 0, "max_parallax": 0, "measure_all": 1}
CUES = ("keypoints", "change", "ncc", "descriptor", "context", "parallax")


def digest(img: np.ndarray) -> str:
    return hashlib.blake2b(np.ascontiguousarray(img).data, digest_size=12).hexdigest()


class Recording(Pipeline):
    """The default pipeline with relaxed verification that keeps every comparison's proposals."""

    def __init__(self) -> None:
        super().__init__("default", {"regions": RELAXED})
        self.seen: dict[tuple[str, str], list[dict[str, Any]]] = {}

    def compare(self, ref_image: Any, query_image: Any, *a: Any, **k: Any) -> Any:
        report, trace = self.compare_traced(ref_image, query_image, *a, **k)
        s = 1.0 / float(self.conf["photometric"]["scale"])
        self.seen[(digest(np.asarray(query_image)), digest(np.asarray(ref_image)))] = [
            {"box": [v * s for v in p.box], "n_unmatched": p.n_unmatched, "n_matched": p.n_matched,
             "change": p.change, "ncc": p.ncc, "descriptor": p.descriptor, "context": p.context,
             "parallax": p.parallax, "ring_changed": p.ring_changed}
            for p in trace.proposals]
        return report


def fails(p: dict[str, Any], c: dict[str, Any]) -> tuple[str, ...]:
    """The default thresholds' tests that proposal ``p`` fails (the soft cues all required: votes = 3)."""
    out = []
    if (p["n_unmatched"] < c["min_unmatched"] or p["n_unmatched"] - p["n_matched"] < c["margin"]
            or p["n_unmatched"] < c["ratio"] * p["n_matched"]):
        out.append("keypoints")
    if p["change"] < c["min_change"]:
        out.append("change")
    if p["ncc"] > c["max_ncc"]:
        out.append("ncc")
    if p["descriptor"] is not None and p["descriptor"] < c["min_descriptor"]:
        out.append("descriptor")
    seen_densely = 0 < c["max_ring_change"] and p["ring_changed"] <= c["max_ring_change"]
    if p["context"] < c["min_context"] and not seen_densely:
        out.append("context")
    if c["max_parallax"] > 0 and p["parallax"] >= c["max_parallax"]:
        out.append("parallax")
    return tuple(out)


def analyse(path: Path) -> dict[str, Any]:
    pipe = Recording()
    evaluate(path, None, {"preset": "default", "progress": False, "panels": 0, "confirm": False}, pipeline=pipe)
    jobs, _, _ = build_jobs(load_dataset(path), dict(default_conf))
    n_gt, best_iou, failed = 0, [], Counter()
    on_object: dict[str, list[float]] = defaultdict(list)
    other: dict[str, list[float]] = defaultdict(list)
    for job in jobs:
        if job.load_ref is None:
            continue
        props = pipe.seen.get((digest(job.load_query()), digest(job.load_ref())))
        gt = np.array([o.bbox for o in job.load_gt().objects], float).reshape(-1, 4)
        n_gt += len(gt)
        if not props:
            best_iou += [0.0] * len(gt)
            continue
        iou = box_iou(np.array([p["box"] for p in props], float), gt) if len(gt) else np.zeros((len(props), 0))
        for j in range(len(gt)):
            i = int(iou[:, j].argmax())
            best_iou.append(float(iou[i, j]))
            if iou[i, j] >= 0.3:
                failed[" + ".join(fails(props[i], DEFAULT_CONF)) or "(passes all)"] += 1
        for i, p in enumerate(props):
            into = on_object if len(gt) and iou[i].max() >= 0.3 else other
            for k in ("n_unmatched", "change", "ncc", "descriptor", "context", "parallax", "ring_changed"):
                if p[k] is not None:
                    into[k].append(float(p[k]))
    b = np.array(best_iou)
    med = {name: {k: round(float(np.median(v)), 3) for k, v in d.items() if v}
           for name, d in (("on_object", on_object), ("other", other))}
    return {"dataset": path.name, "boxes": n_gt, "reachable": int((b >= 0.3).sum()),
            "proposals": len(on_object["change"]) + len(other["change"]),
            "reachable_fail": dict(failed.most_common()), "median_cues": med}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, help="also write the results as JSON")
    a = ap.parse_args(argv)
    results = [analyse(d) for d in a.datasets]
    for r in results:
        print(f"\n{r['dataset']}: {r['boxes']} boxes, {r['reachable']} reachable (a proposal at IoU ≥ 0.3), "
              f"{r['proposals']} proposals")
        for k, v in r["reachable_fail"].items():
            print(f"  best proposal of {v:3d} reachable box(es) fails: {k}")
        for name, m in r["median_cues"].items():
            print(f"  median cues, proposals {name.replace('_', ' ')}: {m}")
    if a.out:
        a.out.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
