"""Change evidence: is what one image shows at a pixel still there in the other, after registration?

Two lighting-robust photometric cues on the registered pair (``change_map``): texture (zero-mean NCC with a
noise floor, so gain and offset cancel and flat-vs-flat reads as "same") and colour (chromaticity after a
per-channel gain/offset fit, ``colour_corrected``: exposure, white balance and shadows cancel). The reference
is resampled into the query's frame by the registration's parallax-tolerant mapping
(``detector.registration.Registration.mapping``), not by one homography, so furniture at another depth does
not light up along its edges.

The learned cue (1 − the best cosine between the query cell's dense descriptor and the reference
hypotheses, ``Registration.cell_evidence``) is computed during registration; the keypoint cue (the paper's
matched / unmatched points, with "matched" meaning a static match at any depth) in ``keypoint_status``.
The descriptor is the more lighting-robust cue per cell, the photometric one localises better (half
resolution instead of 1/8), so regions are proposed on the photometric map and verified with both
(``detector.regions``).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from detector.features import Features, Matches


def chromaticity(bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two-channel chromaticity (b, r share of b + g + r) and the brightness sum, float32.

    Chromaticity ignores gain changes and, largely, shadows (they darken all channels alike)."""
    f = bgr.astype(np.float32)
    tot = f.sum(axis=2) + 1e-3
    return np.stack([f[:, :, 0] / tot, f[:, :, 2] / tot], axis=2), tot


def colour_corrected(ref: np.ndarray, query: np.ndarray, valid: np.ndarray, step: int = 3) -> np.ndarray:
    """``ref`` mapped per channel by the affine map (gain, offset) that best explains ``query``.

    Fitted by least squares over (a grid subsample of) the valid pixels, refitted without the worst 20 %
    (the changes), so a global exposure, offset or white-balance change leaves no colour difference."""
    sub = valid[::step, ::step]
    out = np.empty(ref.shape, np.float32)
    for ch in range(3):
        r = ref[::step, ::step, ch][sub].astype(np.float32)
        q = query[::step, ::step, ch][sub].astype(np.float32)
        a, b = 1.0, 0.0
        keep = slice(None)
        for _ in range(2):
            rk, qk = r[keep], q[keep]
            if len(rk) < 50 or rk.std() < 1:
                break
            a = float(((rk - rk.mean()) * (qk - qk.mean())).mean() / rk.var())
            b = float(qk.mean() - a * rk.mean())
            res = np.abs(a * r + b - q)
            keep = res <= np.partition(res, int(0.8 * (len(res) - 1)))[int(0.8 * (len(res) - 1))]
        out[:, :, ch] = a * ref[:, :, ch] + b
    return np.clip(out, 0, 255)


def change_map(query: np.ndarray, ref_warped: np.ndarray, valid: np.ndarray, p: dict[str, Any],
               search: int | None = None, ref_corrected: np.ndarray | None = None) -> np.ndarray:
    """Per-pixel change in [0, 1] between two aligned BGR uint8 images (same size, working scale).

    Two lighting-robust cues, the larger one counts:
    - texture: ``1 − NCC_c`` of the grey images in a window, with the noise floor ``c`` added to the
      (co)variances so that flat vs flat reads as "same" and texture vs flat as "changed"; gain and
      offset cancel exactly;
    - colour: the difference of chromaticities (``chroma`` = full change), after removing the frame's
      median colour cast; ignored where either pixel is too dark for its colour to mean anything.
    The minimum over ±``search`` px shifts of the reference forgives misregistration and parallax (each
    shift a view into the wrap-padded reference, as ``np.roll`` gives it, and the arithmetic in place: the
    same values as computing each shifted copy anew, ``benchmarks/bench_exact.py``).
    ``ref_corrected``: the reference after ``colour_corrected`` (computed here when not given).
    """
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
    s = int(p["search"] if search is None else search)
    h, w = gq.shape

    def wrapped(a: np.ndarray) -> np.ndarray:  # a view of it per shift below is np.roll(a, (dy, dx)), uncopied
        return np.pad(a, ((s, s), (s, s)) + ((0, 0),) * (a.ndim - 2), mode="wrap")

    gr_wrap = wrapped(gr_all)
    if use_colour:
        cr_wrap, bright_wrap = wrapped(cr_all), wrapped(bright)
    best = None
    for dy in range(-s, s + 1):
        for dx in range(-s, s + 1):
            at = (slice(s - dy, s - dy + h), slice(s - dx, s - dx + w))
            gr = gr_wrap[at]
            mr = box(gr)
            vr = box(gr * gr)
            vr -= mr * mr
            np.maximum(vr, 0, out=vr)
            vr += c2
            ch = box(gq * gr)  # the covariance, then 1 − NCC in place
            ch -= mq * mr
            ch += c2
            vr *= vq
            np.sqrt(vr, out=vr)
            np.divide(ch, vr, out=ch)
            np.subtract(1.0, ch, out=ch)
            if use_colour:
                d = box(cr_wrap[at])
                np.subtract(cq, d, out=d)
                dc = np.square(d[:, :, 0])
                dc += np.square(d[:, :, 1])
                np.sqrt(dc, out=dc)
                dc /= float(p["chroma"])
                dc[~(bright & bright_wrap[at])] = 0.0
                np.maximum(ch, dc, out=ch)
            if best is None:
                best = ch
            else:
                np.minimum(best, ch, out=best)
    ch = np.clip(best, 0.0, 1.0)
    ch[~valid] = 0.0
    return ch




def warp_reference(ref: np.ndarray, mapping: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The reference at ``scale`` resampled into the query's frame by ``mapping``, and where it is defined."""
    rh, rw = ref.shape[:2]
    r_small = cv2.resize(ref, (max(8, round(rw * scale)), max(8, round(rh * scale))), interpolation=cv2.INTER_AREA)
    warped = cv2.remap(r_small, mapping[..., 0], mapping[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    inside = ((mapping[..., 0] >= 0) & (mapping[..., 0] <= r_small.shape[1] - 1) & (mapping[..., 1] >= 0)
              & (mapping[..., 1] <= r_small.shape[0] - 1))
    return warped, inside


def photometric(query_small: np.ndarray, warped: np.ndarray, inside: np.ndarray, p: dict[str, Any]
                ) -> tuple[np.ndarray, np.ndarray]:
    """``change_map`` of the registered pair at working scale, and the pixels where it is defined."""
    valid = cv2.erode(inside.astype(np.uint8), np.ones((p["window"], p["window"]), np.uint8)) > 0
    corrected = colour_corrected(warped, query_small, valid) if p["chroma"] > 0 else None
    return change_map(query_small, warped, valid, p, ref_corrected=corrected), valid


def keypoint_status(rf: Features, qf: Features, static: Matches, hmat: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Query keypoints, their matched flags, reference keypoints mapped into the query by H, their flags.

    "Matched" = has a static match (``detector.registration.static_matches``): consistent with the scene's
    geometry at any depth, whatever its confidence."""
    q_matched = np.zeros(len(qf), bool)
    q_matched[static.query] = True
    r_matched = np.zeros(len(rf), bool)
    r_matched[static.ref] = True
    r_in_q = cv2.perspectiveTransform(rf.keypoints.reshape(-1, 1, 2).astype(np.float64), hmat).reshape(-1, 2)
    return qf.keypoints, q_matched, r_in_q.astype(np.float32), r_matched
