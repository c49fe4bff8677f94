"""Keypoint backends side by side: speed, match quality and memory on real photos with a known warp.

Each test pair is a real photo from scikit-image (loads offline) at ``--size``, and a query made from it by a
known homography (rotation, scale, perspective, shift), a lighting change (gain, gamma, offset), Gaussian
noise and a pasted patch of another photo (the "new object"). Per backend:

- extract ms: query extraction; match ms: matching with the reference features precomputed;
  segment ms (paper stack only): Mask R-CNN on the query frame. Each is the lowest of ``--rounds`` rounds of
  the median of ``--reps`` repetitions. All backends are built in one process and timed round-robin, so they
  see the same machine load.
- per-frame ms = extract + match (+ segment): the cost of one query frame with reference features precomputed.
- precision: share of the matches at the backend's default Δ whose reference keypoint, mapped by the known
  homography, lies < 3 px from its query keypoint (a match onto the pasted patch counts as wrong).
- patch unmatched: share of the query keypoints on the pasted patch left unmatched at the default Δ.
- RSS growth: this process's resident memory after building and first running the backend minus before it
  (backends built in table order; memory freed by one may be reused by the next, so it is a lower bound).
  peak RSS: VmHWM of a fresh child process that builds only that backend and runs it on two frames.

The paper stack is SuperPoint + SuperGlue + Mask R-CNN with *random* weights of the real architectures
(compute does not depend on the values; their quality columns are meaningless and left blank). Mask R-CNN
needs torchvision; without it that row reads "n/a: needs torchvision".

Usage: ``python benchmarks/bench_backends.py [--reps 10] [--threads 2] [--out FILE]``
"""

from __future__ import annotations

import argparse
import datetime as dt
import gc
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # this checkout's code, not the fleetwatch the venv has installed

IMAGES = ("astronaut", "coffee", "chelsea", "rocket")
BACKENDS = ("sift", "orb", "akaze", "xfeat-lighterglue", "aliked-lightglue", "disk-lightglue", "paper")
CLASSICAL = ("sift", "orb", "akaze")
PAPER = "paper"
PAPER_LABEL = "paper: superpoint-superglue + maskrcnn"
TARGET_FRAME_MS = 250.0
TARGET_SPEEDUP = 5.0


# ------------------------------------------------------------------------------------------------ pairs


@dataclass
class Pair:
    name: str
    ref: np.ndarray  # BGR uint8
    query: np.ndarray
    H: np.ndarray  # 3×3, reference pixel → query pixel
    patch: tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive) of the pasted patch in the query


def _photo(name: str, size: tuple[int, int]) -> np.ndarray:
    from skimage import data

    img = getattr(data, name)()
    if img.ndim == 2:
        img = np.stack([img] * 3, -1)
    img = cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2BGR)
    w, h = size
    # centre crop to the aspect ratio, then resize
    ih, iw = img.shape[:2]
    if iw / ih > w / h:
        cw = round(ih * w / h)
        img = img[:, (iw - cw) // 2 : (iw - cw) // 2 + cw]
    else:
        ch = round(iw * h / w)
        img = img[(ih - ch) // 2 : (ih - ch) // 2 + ch]
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def make_pairs(names: list[str], size: tuple[int, int], seed: int = 0) -> list[Pair]:
    """Reference photos and their warped, relit, noisy queries with a foreign patch (deterministic)."""
    rng = np.random.default_rng(seed)
    w, h = size
    photos = [_photo(n, size) for n in names]
    pairs = []
    for i, (name, ref) in enumerate(zip(names, photos, strict=True)):
        angle = np.deg2rad(rng.uniform(5, 10) * rng.choice([-1, 1]))
        scale = rng.uniform(0.88, 0.95)
        c, s = np.cos(angle) * scale, np.sin(angle) * scale
        to_centre = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1]])
        similarity = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        perspective = np.array([[1, 0, 0], [0, 1, 0], [rng.uniform(-4e-4, 4e-4), rng.uniform(-4e-4, 4e-4), 1]])
        back = np.array([[1, 0, w / 2 + rng.uniform(-15, 15)], [0, 1, h / 2 + rng.uniform(-10, 10)], [0, 0, 1]])
        H = back @ perspective @ similarity @ to_centre
        H /= H[2, 2]
        query = cv2.warpPerspective(ref, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        f = query.astype(np.float32) / 255.0
        f = 0.85 * f ** 1.15 + 0.04  # lighting: gain, gamma, offset
        f += rng.normal(0, 3.0 / 255.0, f.shape).astype(np.float32)  # sensor noise
        query = np.clip(f * 255.0 + 0.5, 0, 255).astype(np.uint8)
        # the "new object": a patch of another photo, about 1/5 of the frame's side
        other = photos[(i + 2) % len(photos)] if len(photos) > 1 else 255 - ref
        pw, ph = w // 5, h // 5
        x0, y0 = int(rng.integers(w // 8, w - pw - w // 8)), int(rng.integers(h // 8, h - ph - h // 8))
        sx, sy = int(rng.integers(0, w - pw)), int(rng.integers(0, h - ph))
        query[y0 : y0 + ph, x0 : x0 + pw] = other[sy : sy + ph, sx : sx + pw]
        pairs.append(Pair(name, ref, query, H, (x0, y0, x0 + pw, y0 + ph)))
    return pairs


# ------------------------------------------------------------------------------------------------ stacks


def _trim() -> None:
    """Collect garbage and hand freed heap back to the OS, so RSS differences show what is really held."""
    gc.collect()
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def rss_mb(field_name: str = "VmRSS") -> float:
    """Resident memory of this process from /proc (VmRSS now, VmHWM peak), in MB."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field_name + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class Stack:
    """A backend, plus (for the paper stack) a segmenter run on every query frame."""

    def __init__(self, name: str, weights_dir: Path | None, maskrcnn_weights: Path | None, min_size: int):
        from detector.features import get_backend

        self.name = name
        self.segmenter = None
        if name == PAPER:
            self.backend = get_backend("superpoint-superglue", {"weights_dir": str(weights_dir)})
            if maskrcnn_weights is None:
                raise RuntimeError("needs torchvision")
            from detector.maskrcnn import MaskRCNNSegmenter

            # random weights score ~1/91 per class: threshold 0 with a cap of 5 instances makes the mask head
            # run for 5 detections, about what trained weights give on a cluttered indoor frame
            self.segmenter = MaskRCNNSegmenter(
                {"weights": str(maskrcnn_weights), "score_threshold": 0.0, "max_instances": 5, "min_size": min_size}
            )
        else:
            self.backend = get_backend(name)
        self.delta = float(getattr(self.backend, "default_delta", 0.2))

    @property
    def label(self) -> str:
        return PAPER_LABEL if self.name == PAPER else self.name


@dataclass
class Row:
    name: str
    note: str = ""
    keypoints: float = float("nan")
    matches: float = float("nan")
    extract: list[float] = field(default_factory=list)  # per-round medians, wall ms
    match: list[float] = field(default_factory=list)
    segment: list[float] = field(default_factory=list)
    extract_cpu: list[float] = field(default_factory=list)  # per-round medians, process CPU ms
    match_cpu: list[float] = field(default_factory=list)
    segment_cpu: list[float] = field(default_factory=list)
    precision: float = float("nan")
    patch_unmatched: float = float("nan")
    rss_growth: float = float("nan")
    peak_rss: float = float("nan")

    def best(self, what: str) -> float:
        values = getattr(self, what)
        return min(values) if values else float("nan")

    @property
    def frame_ms(self) -> float:
        seg = self.best("segment") if self.segment else 0.0
        return self.best("extract") + self.best("match") + seg

    @property
    def frame_cpu(self) -> float:
        seg = self.best("segment_cpu") if self.segment_cpu else 0.0
        return self.best("extract_cpu") + self.best("match_cpu") + seg


def quality(stack: Stack, pairs: list[Pair]) -> tuple[dict, dict]:
    """Reference and query features per pair, and the quality numbers at the backend's default Δ."""
    refs, queries = {}, {}
    prec, unmatched, n_kp, n_m = [], [], [], []
    for p in pairs:
        fr, fq = stack.backend.extract(p.ref), stack.backend.extract(p.query)
        refs[p.name], queries[p.name] = fr, fq
        m = stack.backend.match(fr, fq).above(stack.delta)
        n_kp.append(len(fq))
        n_m.append(len(m))
        if len(m):
            proj = cv2.perspectiveTransform(fr.keypoints[m.ref].reshape(-1, 1, 2).astype(np.float64), p.H)
            err = np.linalg.norm(proj.reshape(-1, 2) - fq.keypoints[m.query], axis=1)
            prec.append(float((err < 3.0).mean()))
        x0, y0, x1, y1 = p.patch
        k = fq.keypoints
        on_patch = (k[:, 0] >= x0) & (k[:, 0] < x1) & (k[:, 1] >= y0) & (k[:, 1] < y1)
        if on_patch.any():
            matched = np.zeros(len(fq), bool)
            matched[m.query] = True
            unmatched.append(float((~matched[on_patch]).mean()))
    stats = {
        "precision": float(np.mean(prec)) if prec else float("nan"),
        "patch_unmatched": float(np.mean(unmatched)) if unmatched else float("nan"),
        "keypoints": float(np.mean(n_kp)),
        "matches": float(np.mean(n_m)),
    }
    return {"refs": refs, "queries": queries}, stats


def _timed(fn: Any, *args: Any) -> tuple[float, float]:
    """(wall ms, process CPU ms) of one call."""
    w, c = time.perf_counter(), time.process_time()
    fn(*args)
    return (time.perf_counter() - w) * 1e3, (time.process_time() - c) * 1e3


def time_round(stack: Stack, pairs: list[Pair], feats: dict, reps: int, seg_reps: int) -> dict[str, float]:
    """Medians (wall and CPU ms) of query extraction, matching (and segmentation), cycling through the pairs."""
    t: dict[str, list[tuple[float, float]]] = {"extract": [], "match": [], "segment": []}
    for i in range(reps):
        p = pairs[i % len(pairs)]
        t["extract"].append(_timed(stack.backend.extract, p.query))
        t["match"].append(_timed(stack.backend.match, feats["refs"][p.name], feats["queries"][p.name]))
    if stack.segmenter is not None:
        for i in range(seg_reps):
            t["segment"].append(_timed(stack.segmenter.segment, pairs[i % len(pairs)].query))
    out = {}
    for key, values in t.items():
        if values:
            out[key] = statistics.median(v[0] for v in values)
            out[key + "_cpu"] = statistics.median(v[1] for v in values)
    return out


# ------------------------------------------------------------------------------------------------ table


def _f(v: float, fmt: str) -> str:
    return "–" if v != v else format(v, fmt)  # NaN → dash


def table(rows: list[Row]) -> str:
    paper = next((r for r in rows if r.name == PAPER and not r.note), None)
    lines = [
        "| backend | keypoints | matches | extract ms | match ms | segment ms | per-frame ms | per-frame CPU ms "
        "| paper ÷ this (wall / CPU) | precision (< 3 px) | patch unmatched | RSS growth MB | peak RSS MB |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        label = PAPER_LABEL if r.name == PAPER else r.name
        if r.note:
            lines.append(f"| {label} | n/a: {r.note} |" + " |" * 11)
            continue
        ratio = paper.frame_ms / r.frame_ms if paper else float("nan")
        ratio_cpu = paper.frame_cpu / r.frame_cpu if paper else float("nan")
        random_w = r.name == PAPER
        lines.append(
            f"| {label} | {_f(r.keypoints, '.0f')} | {'(random weights)' if random_w else _f(r.matches, '.0f')} "
            f"| {_f(r.best('extract'), '.1f')} | {_f(r.best('match'), '.1f')} "
            f"| {_f(r.best('segment'), '.0f') if r.segment else '–'} | **{_f(r.frame_ms, '.1f')}** "
            f"| {_f(r.frame_cpu, '.1f')} | {_f(ratio, '.1f')}× / {_f(ratio_cpu, '.1f')}× "
            f"| {'–' if random_w else _f(r.precision, '.3f')} "
            f"| {'–' if random_w else _f(r.patch_unmatched, '.3f')} | {_f(r.rss_growth, '.0f')} "
            f"| {_f(r.peak_rss, '.0f')} |"
        )
    return "\n".join(lines)


def verdict(rows: list[Row], default: str) -> str:
    paper = next((r for r in rows if r.name == PAPER and not r.note), None)
    row = next((r for r in rows if r.name == default and not r.note), None)
    if row is None:
        return f"default backend {default!r} did not run"

    def met(ok: bool) -> str:
        return "met" if ok else "NOT met"

    text = (
        f"Targets for the default backend `{default}`: per-frame ≤ {TARGET_FRAME_MS:.0f} ms with reference "
        f"features precomputed → {row.frame_ms:.1f} ms wall ({met(row.frame_ms <= TARGET_FRAME_MS)}), "
        f"{row.frame_cpu:.1f} ms CPU ({met(row.frame_cpu <= TARGET_FRAME_MS)})"
    )
    if paper is not None:
        s_wall, s_cpu = paper.frame_ms / row.frame_ms, paper.frame_cpu / row.frame_cpu
        text += (
            f"; ≥ {TARGET_SPEEDUP:.0f}× faster than the paper stack → {s_wall:.1f}× wall "
            f"({met(s_wall >= TARGET_SPEEDUP)}), {s_cpu:.1f}× CPU ({met(s_cpu >= TARGET_SPEEDUP)})"
        )
    else:
        text += "; speed-up over the paper stack not measured (paper stack did not run)"
    return text + "."


# ------------------------------------------------------------------------------------------------ main


def _set_threads(n: int, torch_too: bool = True) -> None:
    if n > 0:
        cv2.setNumThreads(n)
        if torch_too:
            import torch

            torch.set_num_threads(n)


def _random_weights(tmp: Path) -> tuple[Path, Path | None]:
    """Random-weight files for SuperPoint/SuperGlue and (with torchvision) Mask R-CNN, in ``tmp``."""
    import torch

    from detector.superglue import save_random_weights

    save_random_weights(tmp / "superglue", seed=0)
    try:
        from torchvision.models.detection import maskrcnn_resnet50_fpn
    except ImportError:
        return tmp / "superglue", None
    torch.manual_seed(0)
    model = maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=91)
    path = tmp / "maskrcnn_random.pth"
    torch.save(model.state_dict(), path)
    return tmp / "superglue", path


def child_peak_rss(args: argparse.Namespace) -> int:
    """--rss-child: build one stack, run it on two frames, print the peak resident memory (MB)."""
    _set_threads(args.threads, torch_too=args.rss_child not in CLASSICAL)  # classical ones never load torch
    pairs = make_pairs(args.images[:2], args.size)
    wd = Path(args.weights_dir) if args.weights_dir else None
    mw = Path(args.maskrcnn_weights) if args.maskrcnn_weights else None
    stack = Stack(args.rss_child, wd, mw, args.maskrcnn_min_size)
    for p in pairs:
        fr, fq = stack.backend.extract(p.ref), stack.backend.extract(p.query)
        stack.backend.match(fr, fq)
        if stack.segmenter is not None:
            stack.segmenter.segment(p.query)
    print(f"PEAK_RSS_MB {rss_mb('VmHWM'):.1f}")
    return 0


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"size must be WxH, e.g. 640x480, got {text!r}") from exc
    if w < 64 or h < 64:
        raise argparse.ArgumentTypeError(f"size {text!r} is too small (≥ 64x64)")
    return w, h


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--backends", nargs="+", default=list(BACKENDS), help=f"subset of {', '.join(BACKENDS)}")
    ap.add_argument("--images", nargs="+", default=list(IMAGES), help="scikit-image photos (offline ones)")
    ap.add_argument("--size", type=_size, default=(640, 480), help="frame size WxH (default 640x480)")
    ap.add_argument("--reps", type=int, default=10, help="repetitions per round (median taken)")
    ap.add_argument("--seg-reps", type=int, default=3, help="Mask R-CNN repetitions per round (slow)")
    ap.add_argument("--rounds", type=int, default=2, help="rounds (lowest median taken)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch / OpenCV threads (0 = library default); 1 makes CPU ms a load-robust measure")
    ap.add_argument("--maskrcnn-min-size", type=int, default=800, help="Mask R-CNN input shorter side")
    ap.add_argument("--default", default="xfeat-lighterglue", help="backend the targets are checked for")
    ap.add_argument("--no-child-rss", action="store_true", help="skip the per-backend child processes")
    ap.add_argument("--out", type=Path, help="also write the markdown table here")
    ap.add_argument("--rss-child", help=argparse.SUPPRESS)
    ap.add_argument("--weights-dir", help=argparse.SUPPRESS)
    ap.add_argument("--maskrcnn-weights", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    unknown = sorted(set(args.backends) - set(BACKENDS))
    if unknown:
        ap.error(f"unknown backends {unknown}; valid: {', '.join(BACKENDS)}")
    if args.reps < 1 or args.rounds < 1 or args.seg_reps < 1:
        ap.error("--reps, --seg-reps and --rounds must be ≥ 1")
    if args.rss_child:
        return child_peak_rss(args)

    import torch

    _set_threads(args.threads)
    pairs = make_pairs(args.images, args.size)
    tmp_dir = tempfile.TemporaryDirectory(prefix="bench_backends_")
    tmp = Path(tmp_dir.name)
    weights_dir, mask_weights = (None, None)
    if PAPER in args.backends:
        weights_dir, mask_weights = _random_weights(tmp)

    rows: dict[str, Row] = {}
    stacks: dict[str, Stack] = {}
    feats: dict[str, dict] = {}
    for name in args.backends:
        row = rows[name] = Row(name)
        _trim()
        before = rss_mb()
        try:
            stacks[name] = Stack(name, weights_dir, mask_weights, args.maskrcnn_min_size)
        except Exception as exc:  # a backend this machine cannot run is a row, not a crash
            row.note = "needs torchvision" if str(exc) == "needs torchvision" else str(exc).split(";")[0]
            print(f"{name}: {row.note}", file=sys.stderr)
            continue
        feats[name], q = quality(stacks[name], pairs)
        for key, value in q.items():
            setattr(row, key, value)
        if stacks[name].segmenter is not None:
            stacks[name].segmenter.segment(pairs[0].query)  # warm-up
        _trim()
        row.rss_growth = rss_mb() - before
        print(f"{name}: built, quality {q}", file=sys.stderr, flush=True)

    for r in range(args.rounds):
        for name, stack in stacks.items():
            timings = time_round(stack, pairs, feats[name], args.reps, args.seg_reps)
            for key, value in timings.items():
                getattr(rows[name], key).append(value)
            shown = ", ".join(f"{k} {v:.1f}" for k, v in timings.items())
            print(f"round {r + 1}: {name}: {shown} ms", file=sys.stderr, flush=True)

    if not args.no_child_rss:
        for name in stacks:
            cmd = [sys.executable, __file__, "--rss-child", name, "--threads", str(args.threads),
                   "--size", f"{args.size[0]}x{args.size[1]}", "--images", *args.images,
                   "--maskrcnn-min-size", str(args.maskrcnn_min_size)]
            if weights_dir:
                cmd += ["--weights-dir", str(weights_dir)]
            if mask_weights:
                cmd += ["--maskrcnn-weights", str(mask_weights)]
            out = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
            for line in out.stdout.splitlines():
                if line.startswith("PEAK_RSS_MB"):
                    rows[name].peak_rss = float(line.split()[1])
            if out.returncode:
                print(f"{name}: peak-RSS child failed: {out.stderr[-500:]}", file=sys.stderr)

    ordered = [rows[n] for n in args.backends]
    header = (
        f"{len(pairs)} pairs ({', '.join(args.images)}) at {args.size[0]}×{args.size[1]}; "
        f"lowest of {args.rounds} rounds × median of {args.reps} reps (Mask R-CNN: {args.seg_reps}); "
        f"{args.threads} threads; torch {torch.__version__}, OpenCV {cv2.__version__}; "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; "
        f"{dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC"
    )
    text = f"{header}\n\n{table(ordered)}\n\n{verdict(ordered, args.default)}\n"
    print(text)
    if args.out:
        args.out.write_text(text)
    tmp_dir.cleanup()
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())
