"""Which "shifted pairs" make the self-calibration's knee separate right from wrong matches, on real frames.

For each source of calibration pairs and each backend: the cv/mp curve over Δ = 0.0 … 0.9, its knee Δ*
(``detector.calibrate.find_knee``), and how well thresholding at Δ* separates correct from wrong matches:
match precision at Δ = 0 and at Δ*, the share of correct matches kept at Δ*, and the Δ that maximises the
F1 of "match is correct" (the best any threshold could do).

Sources (real frames from ``../shared/data``; nothing here is a test dependency):
- ``tum-consecutive``: TUM fr3 frames i, i+1 (hand-held, ~1 s apart: forward motion, turns, parallax).
- ``NAME-consecutive``: a runs-mode dataset's reference-run frames i, i+1 (``--runs``; default the
  ObChange LivingArea set, whose 6 reference views lie far apart; a simulator export drives forward).
- ``NAME-pose``: reference-run pairs chosen by pose (``shift_pairs_by_pose``: sideways or yaw).
- ``synthetic``: TUM frames (and a few reference frames of the first ``--runs`` set) each against
  itself cropped ``s`` px sideways (s cycles 4, 8, 16, 32): ``synthetic_shift``.
Correct matches: for synthetic shifts, displacement within 2 px of (−s, 0) (exact truth); for real pairs,
Sampson distance ≤ 2 px to a fundamental matrix fitted by MAGSAC (1 px) to all matches at Δ = 0
(pseudo-truth: a wrong match that happens to lie near its epipolar line counts as correct).

    python benchmarks/calibration_pairs.py --data ../shared/data --backends xfeat-lighterglue sift \\
        --runs ../shared/data/obchange_livingarea SIM_EXPORT
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
import warnings
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # this checkout's code, not the fleetwatch the venv has installed

from detector.calibrate import (  # noqa: E402
    DELTAS,
    SHIFTS_PX,
    curve_shape,
    find_knee,
    pair_scores,
    shift_pairs_by_pose,
    synthetic_shift,
)
from detector.features import get_backend  # noqa: E402
from detector.pipeline import read_image  # noqa: E402


def real_truth(ref, query, matches) -> np.ndarray:
    """Pseudo-truth of real pairs: consistent with a MAGSAC fundamental matrix (Sampson ≤ 2 px)."""
    a = ref.keypoints[matches.ref].astype(np.float64)
    b = query.keypoints[matches.query].astype(np.float64)
    if len(a) < 8:
        return np.zeros(len(a), bool)
    f, _ = cv2.findFundamentalMat(a, b, cv2.USAC_MAGSAC, 1.0, 0.999, 10000)
    if f is None or f.shape != (3, 3):
        return np.zeros(len(a), bool)
    ah, bh = np.c_[a, np.ones(len(a))], np.c_[b, np.ones(len(b))]
    fa, ftb = ah @ f.T, bh @ f
    num = np.sum(bh * fa, axis=1) ** 2
    den = fa[:, 0] ** 2 + fa[:, 1] ** 2 + ftb[:, 0] ** 2 + ftb[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-12)) <= 2.0


def measure(backend, pairs, truth_of) -> dict:
    """Curve, knee and match-separation figures of one source."""
    rows, prec, kept = [], [], []
    for item in pairs:
        ref_img, q_img = item[0], item[1]
        fa, fb = backend.extract(ref_img), backend.extract(q_img)
        m = backend.match(fa, fb)
        ok = truth_of(item, fa, fb, m)
        s = pair_scores(fa, fb, m)
        if np.isfinite(s).sum() < 2:
            continue
        rows.append(s)
        p_row, k_row = [], []
        for d in DELTAS:
            sel = m.confidence > d
            p_row.append((int(ok[sel].sum()), int(sel.sum())))
            k_row.append((int(ok[sel].sum()), int(ok.sum())))
        prec.append(p_row)
        kept.append(k_row)
    if not rows:
        return {"pairs": 0}
    arr = np.array(rows)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        curve = np.nanmean(arr, axis=0)
    shape = curve_shape(curve, arr)
    knee = None if shape else find_knee(DELTAS, curve)
    pr = np.array(prec).sum(axis=0)  # [Δ, (correct kept, kept)]
    kp = np.array(kept).sum(axis=0)  # [Δ, (correct kept, correct at Δ=0)]
    precision = pr[:, 0] / np.maximum(pr[:, 1], 1)
    recall = kp[:, 0] / np.maximum(kp[:, 1], 1)
    f1 = 2 * precision * recall / np.maximum(precision + recall, 1e-12)
    k = None if knee is None else int(np.argmin(np.abs(DELTAS - knee)))
    return {
        "pairs": len(rows), "curve": curve, "knee": knee, "why": shape, "precision": precision, "recall": recall,
        "best": float(DELTAS[int(np.argmax(f1))]), "k": k, "matches0": int(pr[0, 1] / len(rows)),
    }


def sources(data: Path, runs: list[Path], max_pairs: int) -> dict[str, tuple[list, object]]:
    from fleet.dataset import load_dataset

    tum = sorted((data / "tum_fr3_long_office_household").glob("*.png"))
    out: dict[str, tuple[list, object]] = {}

    def real(item, fa, fb, m):
        return real_truth(fa, fb, m)

    def synth(item, fa, fb, m):
        d = fb.keypoints[m.query] - fa.keypoints[m.ref]
        return np.linalg.norm(d - np.array([-item[2], 0.0]), axis=1) <= 2.0

    if tum:
        imgs = [read_image(p) for p in tum]
        out["tum-consecutive"] = ([(imgs[i], imgs[i + 1]) for i in range(len(imgs) - 1)][:max_pairs], real)
    ob_imgs: list[np.ndarray] = []
    for root in runs:
        if not (root / "dataset.toml").is_file():
            print(f"{root}: no dataset here, skipped")
            continue
        ref = load_dataset(root).reference
        name = root.name.split("_")[0]
        r_imgs = [ref.image(i) for i in range(len(ref))]
        n = len(r_imgs) - 1
        step = max(1, n // max_pairs)
        out[f"{name}-consecutive"] = ([(r_imgs[i], r_imgs[i + 1]) for i in range(0, n, step)][:max_pairs], real)
        chosen = shift_pairs_by_pose([ref.camera_pose(i) for i in range(len(ref))], max_pairs)
        print(f"{root.name} reference run ({len(ref)} frames): {len(chosen)} pose-chosen pairs "
              f"({', '.join(f'{m.i}-{m.j} {m.kind}' for m in chosen) or 'none qualifies'})")
        out[f"{name}-pose"] = ([(r_imgs[m.i], r_imgs[m.j]) for m in chosen], real)
        if not ob_imgs:
            ob_imgs = r_imgs[:: max(1, len(r_imgs) // 8)]
    frames = (imgs if tum else []) + ob_imgs
    syn = []
    for n, img in enumerate(frames[:max_pairs]):
        s = SHIFTS_PX[n % len(SHIFTS_PX)]
        a, b = synthetic_shift(img, s)
        syn.append((a, b, s))
    out["synthetic"] = (syn, synth)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="../shared/data", help="folder holding the shared data sets")
    ap.add_argument("--runs", nargs="*", default=None,
                    help="runs-mode datasets whose reference run gives pairs (default: DATA/obchange_livingarea)")
    ap.add_argument("--backends", nargs="+", default=["xfeat-lighterglue", "sift"])
    ap.add_argument("--max-pairs", type=int, default=24)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(a.threads)
    cv2.setNumThreads(a.threads)
    print(f"# calibration pairs — {time.strftime('%Y-%m-%d')}, {platform.processor() or platform.machine()}, "
          f"threads {a.threads}, torch {torch.__version__}, OpenCV {cv2.__version__}\n")
    runs = [Path(p) for p in a.runs] if a.runs is not None else [Path(a.data) / "obchange_livingarea"]
    src = sources(Path(a.data), runs, a.max_pairs)
    print("| backend | source | pairs | matches/pair at Δ=0 | Δ* | match precision Δ=0 → Δ* | correct kept at Δ* "
          "| best-F1 Δ | curve (×1e-4) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in a.backends:
        be = get_backend(name)
        for sname, (pairs, truth) in src.items():
            r = measure(be, pairs, truth)
            if not r["pairs"]:
                print(f"| {name} | {sname} | 0 | – | – | – | – | – | – |")
                continue
            k = r["k"]
            knee = f"{r['knee']:.1f}" if r["knee"] is not None else f"none ({r['why'] or 'Kneedle: no knee'})"
            pk = f"{r['precision'][0]:.3f} → " + (f"{r['precision'][k]:.3f}" if k is not None else "–")
            rk = f"{r['recall'][k]:.3f}" if k is not None else "–"
            curve = " ".join(f"{1e4 * v:.3g}" for v in r["curve"])
            print(f"| {name} | {sname} | {r['pairs']} | {r['matches0']} | {knee} | {pk} | {rk} | {r['best']:.1f} "
                  f"| {curve} |", flush=True)


if __name__ == "__main__":
    main()
