"""Real-imagery benchmark: presets side by side on real revisits and on change-free real pairs with parallax.

    python benchmarks/real_benchmark.py ../shared/data/obchange_livingarea \\
        --tum ../shared/data/tum_fr3_long_office_household --out bench-out/real

Each DATASET (fleetwatch format, runs or pairs mode) is scored by ``fleetwatch eval``'s own code, fully
automatic (Δ self-calibrated from the reference run, reference chosen by pose). ``--tum DIR`` turns a folder
of consecutive frames of a static scene (the TUM office frames) into a pairs-mode dataset — frame i against
frame i + k for k = 1 … ``--tum-k`` — with empty ground truth, so every region there is a false one. Every
preset runs on every dataset in the same process and run, so timings compare as ratios. Writes
``OUT/results.md`` (the table for BENCHMARKS.md) and ``OUT/results.json``; each eval's report.md and
worst-frame panels are under ``OUT/<dataset>-<preset>/``. "found: added / missing" counts the kinds of the
regions paired with a box (``found_kinds``): on the ObChange dev set, whose reference visit shows none of the
boxed objects, every found object should say ``added``.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from detector.evaluate import evaluate, fmt, make_pipeline  # noqa: E402
from fleet.dataset import write_dataset_toml, write_ground_truth, write_pairs  # noqa: E402

PRESETS = ("default", "homography", "paper")


def tum_pairs(frames: Path, out: Path, k_max: int) -> Path:
    """A pairs-mode dataset of frame i vs i + k (k ≤ k_max) with empty ground truth (symlinked images)."""
    files = sorted(frames.glob("*.png"))
    if len(files) < 2:
        raise SystemExit(f"{frames}: fewer than 2 PNG frames")
    out.mkdir(parents=True, exist_ok=True)
    (out / "frames").mkdir(exist_ok=True)
    (out / "gt").mkdir(exist_ok=True)
    for f in files:
        link = out / "frames" / f.name
        if not link.exists():
            link.symlink_to(f.resolve())
    pairs = []
    for k in range(1, k_max + 1):
        for i in range(len(files) - k):
            gt = f"gt/k{k}_{i:03d}.json"
            write_ground_truth(out / gt, f"frames/{files[i + k].name}", [], k=k)
            pairs.append((f"frames/{files[i].name}", f"frames/{files[i + k].name}", gt))
    write_pairs(out, pairs)
    write_dataset_toml(out, f"{frames.name}-pairs-k{k_max}", mode="pairs")
    return out


def found_kinds(scores: list[Any]) -> Counter[str]:
    """The kinds (added / missing) of the regions paired with a ground-truth box. A dataset whose boxes carry
    no kind still says something here when its reference visit holds none of the boxed objects (every one
    of them is new, so ``missing`` is the wrong kind): the ObChange dev set is such a set."""
    return Counter(s.pred_kinds[p] for s in scores if len(s.pred_kinds) == s.n_pred for p, _, _ in s.pairs)


def row(name: str, preset: str, r: dict[str, Any], wall: float) -> dict[str, Any]:
    m = r["metrics"]
    t = r["timings_ms"].get("compare_total", {})
    kinds = found_kinds(r["_scores"])
    return {"dataset": name, "preset": preset, "backend": r["backend"], "delta": r["delta"],
            "frames": r["frames_scored"], "P": m["object"]["precision"], "R": m["object"]["recall"],
            "F1": m["object"]["f1"], "frame_acc": m["frame_accuracy"],
            "fa_free": m["false_alarms_per_change_free_frame"], "per_frame": m["predictions_per_frame"],
            "cannot": m["cannot_compare_frames"], "ms": t.get("mean"), "wall_s": wall,
            "found_added": kinds["added"], "found_missing": kinds["missing"]}


def table(rows: list[dict[str, Any]], command: str) -> str:
    lines = [f"`{command}`", "",
             "| dataset | preset | Δ | frames | P | R | F1 | frame acc. | false alarms / change-free frame | "
             "regions / frame | found: added / missing | cannot compare | compare ms / frame |", "|---" * 13 + "|"]
    for x in rows:
        ms = "–" if x["ms"] is None else f"{x['ms']:.0f}"
        lines.append(f"| {x['dataset']} | {x['preset']} | {x['delta']:.2f} | {x['frames']} | {fmt(x['P'])} | "
                     f"{fmt(x['R'])} | {fmt(x['F1'])} | {fmt(x['frame_acc'], True)} | {fmt(x['fa_free'])} | "
                     f"{x['per_frame']:.2f} | {x['found_added']} / {x['found_missing']} | {x['cannot']} | {ms} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="*", type=Path, help="fleetwatch datasets with ground truth")
    ap.add_argument("--tum", type=Path, default=None, help="folder of consecutive frames of a static scene")
    ap.add_argument("--tum-k", type=int, default=3, help="pairs frame i vs i + k for k = 1 … K")
    ap.add_argument("--out", type=Path, default=Path("bench-out/real"))
    ap.add_argument("--presets", default=",".join(PRESETS), help="comma-separated presets")
    ap.add_argument("--threads", type=int, default=1, help="torch / OpenCV threads")
    ap.add_argument("--panels", type=int, default=8, help="worst-frame panels per eval")
    ap.add_argument("--conf", default=None, metavar="JSON",
                    help="pipeline settings merged over each preset's (an ablation), e.g. "
                         "'{\"regions\": {\"votes\": 2}}'")
    ap.add_argument("--eval-conf", default=None, metavar="JSON",
                    help="fleetwatch eval settings, e.g. '{\"confirm\": false}'")
    args = ap.parse_args(argv)
    import cv2
    import torch

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    datasets = list(args.datasets)
    if args.tum is not None:
        datasets.append(tum_pairs(args.tum, args.out / "tum-pairs", args.tum_k))
    if not datasets:
        ap.error("give at least one dataset or --tum")
    pipe_conf = json.loads(args.conf) if args.conf else None
    rows = []
    for preset in [p for p in args.presets.split(",") if p]:
        conf = {"preset": preset, "progress": False, "delta_subset": 0, "panels": args.panels,
                **(json.loads(args.eval_conf) if args.eval_conf else {})}
        pipeline = make_pipeline({"preset": preset, "pipeline": pipe_conf, "backend": None})
        for ds in datasets:
            t = time.perf_counter()
            r = evaluate(ds, args.out / f"{ds.name}-{preset}", conf, pipeline=pipeline)
            label = preset + (f" {args.conf}" if args.conf else "")
            label += f" eval {args.eval_conf}" if args.eval_conf else ""
            rows.append(row(r["name"], label, r, time.perf_counter() - t))
            print(f"{r['name']} {preset}: F1 {rows[-1]['F1']:.3f}, regions/frame {rows[-1]['per_frame']:.2f}",
                  file=sys.stderr, flush=True)
    command = "python benchmarks/real_benchmark.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    text = table(rows, command)
    print(text)
    (args.out / "results.md").write_text(text)
    (args.out / "results.json").write_text(json.dumps(rows, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
