"""Output-preserving rewrites of six hot spots, each against what it replaced (a benchmark, not a test).

    python benchmarks/bench_exact.py ../shared/data/obchange_livingarea [--frames 12] [--rounds 5]

On the first ``--frames`` comparisons of the dataset (reference by pose, the default pipeline, one thread)
it records the inputs of the rewritten steps and times both versions on them (CPU time, median):

- the registration's normalisation of its sampled dense descriptors: ``torch.nn.functional.normalize``
  along the channel axis against NumPy's sum of squares (``detector.registration.sample_dense``);
- the proposals' h-maxima: ``skimage.morphology.h_maxima`` against iterated OpenCV dilation
  (``detector.regions.h_maxima``);
- the dense-map cache key of a frame: BLAKE2b against CRC-32 + Adler-32 (``detector.pipeline._digest``);
- the registration (``detector.registration.register``): every hypothesis sampled and the whole
  descriptor-evidence map computed (``register_whole`` below, the code until 2026-12-17), against the
  hypotheses that repeat H⁻¹ skipped and the evidence of only the cells the verification read in that
  comparison (``CellEvidence``); identical = the same offsets and the same evidence in every cell read;
- XFeat's non-maximum suppression of its keypoint heatmap, every image the comparisons extract: kornia's
  ``XFeat._nms`` (``nms2d``: 24 shifted comparisons) against one OpenCV dilation and a strictness check at
  the candidates (``detector.learned.strict_maxima``);
- the photometric change map (``detector.evidence.change_map``), every call of the comparisons: each shifted
  reference copied by ``np.roll`` and its arithmetic in new arrays (``change_map_before`` below, the code
  until 2026-12-17 afternoon), against views into the wrap-padded reference and the arithmetic in place.

Each line says whether the two versions gave identical results on every recorded input (bit for bit).
"""

from __future__ import annotations

import argparse
import hashlib
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def cpu_ms(fn: Callable[[], Any], rounds: int) -> float:
    times = []
    for _ in range(rounds):
        t = time.thread_time()
        fn()
        times.append((time.thread_time() - t) * 1e3)
    return statistics.median(times)


def register_whole(rf: Any, qf: Any, static: Any, hmat: np.ndarray, q_dense: Any, r_dense: Any, k: int,
                   radius: float, smooth: int) -> tuple[np.ndarray, np.ndarray]:
    """The registration before the rewrite: the offsets and the whole evidence map (0 outside the reference)."""
    from detector.registration import CellEvidence, hypotheses, query_cells, sample_dense, smoothed

    h_inv = np.linalg.inv(hmat)
    flat, base, valid = query_cells(rf, qf, q_dense.size, h_inv)
    gh, gw = valid.shape
    rw, rh = rf.image_size
    cand, _ = hypotheses(rf, qf, static, h_inv, flat, base, k, radius)
    rs = np.array([r_dense.size[0] / rw, r_dense.size[1] / rh])
    q_feats = q_dense.feats.reshape(q_dense.feats.shape[0], -1)
    desc, inside = sample_dense(r_dense, cand * rs)  # every hypothesis, repeats of H⁻¹ too
    sim = np.einsum("cn,cnk->nk", q_feats, desc)
    sim[~inside] = -1.0
    offsets = smoothed(cand[np.arange(len(flat)), sim.argmax(1)] - base, (gh, gw), smooth)
    at = base + offsets.reshape(-1, 2)  # the evidence of every cell, in one batch
    desc, inside = sample_dense(r_dense, (at[:, None, :] + CellEvidence.JITTER[None]) * rs)
    sim = np.einsum("cn,cnk->nk", q_feats, desc)
    sim[~inside] = -1.0
    evidence = (1.0 - sim.max(1)).reshape(gh, gw).astype(np.float32)
    return offsets, np.where(valid, evidence, np.float32(0.0))


def change_map_before(query: np.ndarray, ref_warped: np.ndarray, valid: np.ndarray, p: dict[str, Any],
                      search: int | None = None, ref_corrected: np.ndarray | None = None) -> np.ndarray:
    """``detector.evidence.change_map`` as it was: every shift a fresh ``np.roll`` copy, new arrays throughout."""
    import cv2

    from detector.evidence import chromaticity, colour_corrected

    k = (p["window"], p["window"])
    c2 = float(p["noise"]) ** 2

    def box(a: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(a, -1, k, borderType=cv2.BORDER_REFLECT)

    gq = cv2.cvtColor(query, cv2.COLOR_BGR2GRAY).astype(np.float32)
    gr_all = cv2.cvtColor(ref_warped, cv2.COLOR_BGR2GRAY).astype(np.float32)
    mq = box(gq)
    vq = np.maximum(box(gq * gq) - mq * mq, 0) + c2
    use_colour = float(p["chroma"]) > 0 and valid.sum() > 100
    if use_colour:
        cq, tq = chromaticity(query)
        if ref_corrected is None:
            ref_corrected = colour_corrected(ref_warped, query, valid)
        cr_all, tr_all = chromaticity(ref_corrected)
        bright = (tq > p["min_brightness"]) & (tr_all > p["min_brightness"]) & valid
        cq = box(cq)
    best = None
    s = int(p["search"] if search is None else search)
    for dy in range(-s, s + 1):
        for dx in range(-s, s + 1):
            def shift(a: np.ndarray, dy: int = dy, dx: int = dx) -> np.ndarray:
                return np.roll(a, (dy, dx), axis=(0, 1)) if (dx or dy) else a

            gr = shift(gr_all)
            mr = box(gr)
            vr = np.maximum(box(gr * gr) - mr * mr, 0) + c2
            cov = box(gq * gr) - mq * mr + c2
            ch = 1.0 - cov / np.sqrt(vq * vr)
            if use_colour:
                d = cq - box(shift(cr_all))
                dc = np.sqrt(d[:, :, 0] ** 2 + d[:, :, 1] ** 2) / float(p["chroma"])
                dc[~(bright & shift(bright))] = 0.0
                ch = np.maximum(ch, dc)
            best = ch if best is None else np.minimum(best, ch)
    ch = np.clip(best, 0.0, 1.0)
    ch[~valid] = 0.0
    return ch


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    import cv2
    import torch
    import torch.nn.functional as F
    from kornia.feature import XFeat
    from skimage.morphology import h_maxima as sk_h_maxima

    import detector.evidence as evidence
    import detector.homography as homography
    import detector.learned as learned
    import detector.regions as regions
    import detector.registration as registration
    from detector.evaluate import build_jobs, default_conf
    from detector.pipeline import Pipeline, _digest
    from fleet.dataset import load_dataset

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    samples: list[np.ndarray] = []  # grid_sample outputs [C x N] before normalisation
    peaks_in: list[tuple[np.ndarray, int]] = []
    frames: list[np.ndarray] = []
    grid_sample = F.grid_sample
    ours_h_maxima = regions.h_maxima
    ours_register, ours_getitem = registration.register, registration.CellEvidence.__getitem__
    registrations: list[tuple[tuple[Any, ...], list[Any]]] = []  # register's arguments, the cells read

    def spy_register(*a: Any) -> Any:
        registrations.append((a, []))
        return ours_register(*a)

    def spy_getitem(self: Any, key: Any) -> Any:
        registrations[-1][1].append(key)
        return ours_getitem(self, key)

    def spy_grid_sample(*a: Any, **k: Any) -> Any:
        out = grid_sample(*a, **k)
        samples.append(out[0, :, 0].numpy().copy())
        return out

    ours_change_map = evidence.change_map
    maps_in: list[tuple[tuple[Any, ...], dict[str, Any]]] = []

    def spy_change_map(*a: Any, **k: Any) -> np.ndarray:
        maps_in.append((tuple(x.copy() if isinstance(x, np.ndarray) else x for x in a),
                        {n: v.copy() if isinstance(v, np.ndarray) else v for n, v in k.items()}))
        return ours_change_map(*a, **k)

    def spy_h_maxima(img: np.ndarray, h: int) -> np.ndarray:
        peaks_in.append((img.copy(), h))
        return ours_h_maxima(img, h)

    pipe = Pipeline("default")
    model = pipe.backend._extractor  # kornia's XFeat, its ``_nms`` replaced by ``learned._xfeat_nms``
    heatmaps: list[tuple[torch.Tensor, float, int]] = []

    def spy_nms(x: torch.Tensor, threshold: float = 0.05, kernel_size: int = 5) -> torch.Tensor:
        heatmaps.append((x.clone(), threshold, kernel_size))
        return learned._xfeat_nms(x, threshold, kernel_size)

    jobs, _, _ = build_jobs(load_dataset(args.dataset), dict(default_conf))
    jobs = [j for j in jobs if j.load_ref is not None][: args.frames]
    F.grid_sample, regions.h_maxima = spy_grid_sample, spy_h_maxima
    registration.register, registration.CellEvidence.__getitem__ = spy_register, spy_getitem
    model._nms = spy_nms
    evidence.change_map = homography.change_map = spy_change_map
    try:
        for job in jobs:
            query = job.load_query()
            frames.append(query)
            pipe.compare(job.load_ref(), query)
    finally:
        F.grid_sample, regions.h_maxima = grid_sample, ours_h_maxima
        registration.register, registration.CellEvidence.__getitem__ = ours_register, ours_getitem
        model._nms = learned._xfeat_nms
        evidence.change_map = homography.change_map = ours_change_map
    samples = [s for s in samples if s.shape[1] > 10_000]  # the registration's, not XFeat's keypoint sampling

    def torch_norm(x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return F.normalize(torch.from_numpy(x), dim=0).numpy()

    def numpy_norm(x: np.ndarray) -> np.ndarray:
        y = x.copy()
        y /= np.maximum(np.sqrt(np.einsum("cn,cn->n", y, y)), np.float32(1e-12))
        return y

    def register_now(a: tuple[tuple[Any, ...], list[Any]]) -> tuple[np.ndarray, list[np.ndarray]]:
        reg = ours_register(*a[0])
        return reg.cell_offsets, [reg.cell_evidence[key] for key in a[1]]

    def register_before(a: tuple[tuple[Any, ...], list[Any]]) -> tuple[np.ndarray, list[np.ndarray]]:
        offsets, evidence = register_whole(*a[0])
        return offsets, [evidence[key] for key in a[1]]

    def same(x: Any, y: Any) -> bool:
        if isinstance(x, tuple | list):
            return len(x) == len(y) and all(same(u, v) for u, v in zip(x, y, strict=True))
        return np.array_equal(x, y)

    rows = [
        ("normalise the sampled dense descriptors (per call)", samples,
         lambda x: torch_norm(x), lambda x: numpy_norm(x)),
        ("h-maxima of the change map (per frame)", peaks_in,
         lambda a: sk_h_maxima(a[0], a[1]), lambda a: ours_h_maxima(a[0], a[1])),
        ("dense-cache key of a 640×480 frame (per image)", frames,
         lambda x: hashlib.blake2b(np.ascontiguousarray(x).data, digest_size=16).digest(), lambda x: _digest(x)),
        ("the registration, offsets and the evidence read (per comparison)",
         [r for r in registrations if r[0][4] is not None and r[0][5] is not None], register_before, register_now),
        ("XFeat's non-maximum suppression of the keypoint heatmap (per image)", heatmaps,
         lambda a: XFeat._nms(*a), lambda a: learned._xfeat_nms(*a)),
        ("the photometric change map, ±search px shifts of the reference (per call)", maps_in,
         lambda a: change_map_before(*a[0], **a[1]), lambda a: ours_change_map(*a[0], **a[1])),
    ]
    print(f"`python benchmarks/bench_exact.py {args.dataset} --frames {len(jobs)} --rounds {args.rounds}`: "
          f"{len(jobs)} comparisons, one thread, CPU ms (median over inputs of each input's median)\n")
    print("| step | inputs | before | now | identical |")
    print("|---|---|---|---|---|")
    for name, inputs, before, now in rows:
        if not inputs:
            print(f"| {name} | 0 | – | – | – |")
            continue
        t_before = statistics.median(cpu_ms(lambda x=x, f=before: f(x), args.rounds) for x in inputs)
        t_now = statistics.median(cpu_ms(lambda x=x, f=now: f(x), args.rounds) for x in inputs)
        ok = ("–" if name.startswith("dense-cache key")  # a different hash: nothing to compare
              else "yes" if all(same(before(x), now(x)) for x in inputs) else "NO")
        print(f"| {name} | {len(inputs)} | {t_before:.1f} ms | {t_now:.1f} ms | {ok} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
