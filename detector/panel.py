"""The paper's steps side by side in one PNG: what the detector saw and why it decided.

Tiles (left to right, top to bottom): query, reference, all query keypoints (matched green, unmatched
red), overlap, segments (or the photometric change map where there is no segmenter), selected
segments, final result (regions: red = added, yellow = added and found by a segment, blue = missing).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from detector.pipeline import Trace
from fleet.report import Region, Report

COLORS = {"segment": (0, 220, 255), "added": (0, 0, 255), "missing": (255, 120, 0)}  # BGR


def _colour(r: Region) -> tuple[int, int, int]:
    """Missing blue; added red — yellow when a segment found it."""
    return COLORS["segment"] if (r.kind, r.source) == ("added", "segment") else COLORS[r.kind]


def _title(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.rectangle(out, (0, 0), (out.shape[1], 22), (0, 0, 0), -1)
    cv2.putText(out, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _tint(img: np.ndarray, mask: np.ndarray, color: tuple[int, int, int], alpha: float = 0.45) -> np.ndarray:
    out = img.copy()
    if mask is not None and mask.any():
        out[mask] = (out[mask] * (1 - alpha) + np.array(color) * alpha).astype(np.uint8)
    return out


def render_panel(ref: np.ndarray, query: np.ndarray, report: Report, trace: Trace) -> np.ndarray:
    """A BGR image of 2 rows × 4 tiles at the query's size."""
    h, w = query.shape[:2]
    ref = cv2.resize(ref, (w, h)) if ref.shape[:2] != (h, w) else ref
    if query.ndim == 2:
        query = cv2.cvtColor(query, cv2.COLOR_GRAY2BGR)
    if ref.ndim == 2:
        ref = cv2.cvtColor(ref, cv2.COLOR_GRAY2BGR)
    dim = (query * 0.6).astype(np.uint8)

    pts = dim.copy()
    for (x, y), m in zip(trace.query_kp, trace.query_matched, strict=False):
        cv2.circle(pts, (int(x), int(y)), 2, (0, 255, 0) if m else (0, 0, 255), -1)

    ov = dim.copy()
    if trace.overlap_mask is not None:
        ov = _tint(dim, trace.overlap_mask, (0, 255, 0), 0.3)
    if report.overlap:
        cv2.polylines(ov, [np.array(report.overlap, np.int32).reshape(-1, 1, 2)], True, (0, 255, 0), 2)

    rng = np.random.default_rng(0)
    if trace.labels is not None:
        lut = rng.integers(60, 255, (int(trace.labels.max()) + 1, 3)).astype(np.uint8)
        lut[0] = 0
        seg = cv2.addWeighted(dim, 0.5, lut[trace.labels], 0.5, 0)
        seg_title = f"segments ({len(np.unique(trace.labels)) - 1})"
    elif trace.instances:
        seg = dim.copy()
        for m in trace.instances:
            seg = _tint(seg, m, tuple(int(c) for c in rng.integers(60, 255, 3)), 0.5)
        seg_title = f"segments ({len(trace.instances)})"
    elif trace.change is not None:
        heat = cv2.applyColorMap((np.clip(trace.change, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
        seg = cv2.addWeighted(dim, 0.4, heat, 0.6, 0)
        seg_title = "photometric change (vs warped ref)"
    else:
        seg, seg_title = dim.copy(), "segments (none)"

    sel = dim.copy()
    for m in trace.selected:
        sel = _tint(sel, m, COLORS["segment"], 0.6)

    res = query.copy()
    for r in report.unseen:  # for the next reference to tell (detector.compare): thin, grey
        x0, y0, x1, y1 = r.bbox
        cv2.rectangle(res, (x0, y0), (x1 - 1, y1 - 1), (160, 160, 160), 1)
    for r in report.regions:
        x0, y0, x1, y1 = r.bbox
        cv2.rectangle(res, (x0, y0), (x1 - 1, y1 - 1), _colour(r), 2)
        if r.polygon:
            cv2.polylines(res, [np.array(r.polygon, np.int32).reshape(-1, 1, 2)], True, _colour(r), 1)
        cv2.putText(res, f"{r.label or r.kind} {r.score:.2f}", (x0 + 2, max(12, y0 - 4)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, _colour(r), 1, cv2.LINE_AA)
    status = report.status if report.status == "ok" else f"cannot_compare: {report.reason[:60]}"
    n_m = int(trace.query_matched.sum()) if len(trace.query_matched) else 0
    tiles = [
        _title(query, "query"),
        _title(ref, "reference"),
        _title(pts, f"keypoints: {n_m} matched / {len(trace.query_kp) - n_m} unmatched"),
        _title(ov, f"overlap ({report.n_inliers} inliers)" if report.n_inliers else "overlap"),
        _title(seg, seg_title),
        _title(sel, f"selected segments ({len(trace.selected)})"),
        _title(res, f"result: {len(report.regions)} region(s)"
               + (f", {len(report.unseen)} unseen (grey: for the next reference)" if report.unseen else "")),
        _title(np.zeros_like(query), status),
    ]
    timing = ", ".join(f"{k} {v:.0f}" for k, v in report.timings_ms.items())
    cv2.putText(tiles[-1], f"backend {report.backend}, delta {report.delta:.2f}", (8, 50),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    for i, chunk in enumerate([timing[k:k + 48] for k in range(0, len(timing), 48)][:6]):
        cv2.putText(tiles[-1], chunk, (8, 80 + 20 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (200, 200, 200), 1,
                    cv2.LINE_AA)
    return np.vstack([np.hstack(tiles[:4]), np.hstack(tiles[4:])])


def save_panel(path: str | Path, ref: np.ndarray, query: np.ndarray, report: Report, trace: Trace,
               max_width: int = 2560) -> None:
    img = render_panel(ref, query, report, trace)
    if img.shape[1] > max_width:
        s = max_width / img.shape[1]
        img = cv2.resize(img, (max_width, int(img.shape[0] * s)), interpolation=cv2.INTER_AREA)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cannot write panel image {path}")
