"""Where the reference and query views overlap — only there can a change be seen.

Two methods:
- ``bbox`` (the paper): the axis-aligned box of the matched query keypoints. Every match counts.
- ``geometric``: a robust model (RANSAC homography, ``cv2.USAC_MAGSAC`` at 3 px, or a fundamental matrix
  for strong parallax); its inliers replace the raw matches, so wrong matches become "unmatched"
  evidence instead of hiding a change. With a homography the overlap is the reference frame's border
  warped into the query and clipped to the image; where the warp is degenerate, or with a fundamental
  matrix, the convex hull of the inliers.
"""

from __future__ import annotations

import logging
from typing import Literal

import cv2
import msgspec
import numpy as np

from detector.features import Features, Matches

log = logging.getLogger(__name__)

Method = Literal["bbox", "geometric"]


class Overlap(msgspec.Struct):
    """The overlap in query pixels and the matches it kept."""

    mask: np.ndarray  # bool H×W (query)
    polygon: list[tuple[int, int]]  # outline, query pixels
    matches: Matches  # the matches that survive (all of them for ``bbox``, the inliers for ``geometric``)
    homography: np.ndarray | None = None  # 3×3 ref → query where one was fitted and is usable
    method: str = "bbox"

    @property
    def area(self) -> int:
        return int(self.mask.sum())


def _poly_mask(poly: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    m = np.zeros((h, w), np.uint8)
    if len(poly) >= 3:
        cv2.fillPoly(m, [np.round(poly).astype(np.int32).reshape(-1, 1, 2)], 1)
    return m.astype(bool)


def _as_list(poly: np.ndarray) -> list[tuple[int, int]]:
    return [(int(round(x)), int(round(y))) for x, y in np.asarray(poly).reshape(-1, 2)]


def bbox_overlap(query: Features, matches: Matches) -> Overlap:
    """The paper's overlap: min/max of the matched query keypoints."""
    w, h = query.image_size
    if len(matches) == 0:
        return Overlap(np.zeros((h, w), bool), [], matches, None, "bbox")
    p = query.keypoints[matches.query]
    x0, y0 = np.floor(p.min(0)).astype(int)
    x1, y1 = np.ceil(p.max(0)).astype(int) + 1
    x0, y0, x1, y1 = max(0, int(x0)), max(0, int(y0)), min(w, int(x1)), min(h, int(y1))
    mask = np.zeros((h, w), bool)
    mask[y0:y1, x0:x1] = True
    return Overlap(mask, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)], matches, None, "bbox")


def _hull(points: np.ndarray) -> np.ndarray:
    if len(points) < 3:
        return np.zeros((0, 2), np.float32)
    return cv2.convexHull(points.astype(np.float32)).reshape(-1, 2)


def homography_usable(hmat: np.ndarray | None, ref_size: tuple[int, int], query_size: tuple[int, int]) -> bool:
    """A homography a camera revisit can produce: finite, orientation-preserving, the warped reference
    frame convex, not folded, and of a plausible area (1/16 … 16 × the query)."""
    if hmat is None or not np.all(np.isfinite(hmat)):
        return False
    w, h = ref_size
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float32).reshape(-1, 1, 2)
    den = hmat[2, 0] * corners[:, 0, 0] + hmat[2, 1] * corners[:, 0, 1] + hmat[2, 2]
    if np.any(den <= 1e-6):
        return False  # a corner maps through the horizon
    quad = cv2.perspectiveTransform(corners, hmat).reshape(-1, 2)
    if not cv2.isContourConvex(quad.astype(np.float32)):
        return False
    area = abs(cv2.contourArea(quad.astype(np.float32)))
    qa = query_size[0] * query_size[1]
    return qa / 16 <= area <= qa * 16


def geometric_overlap(
    ref: Features,
    query: Features,
    matches: Matches,
    model: Literal["homography", "fundamental"] = "homography",
    threshold: float = 3.0,
    confidence: float = 0.999,
    max_iters: int = 2000,
) -> Overlap:
    """Robust overlap: RANSAC (MAGSAC) model, inliers, warped reference border (or inlier hull)."""
    w, h = query.image_size
    empty = Overlap(np.zeros((h, w), bool), [], Matches.empty(), None, "geometric")
    need = 4 if model == "homography" else 8
    if len(matches) < need:
        return empty
    src = ref.keypoints[matches.ref].astype(np.float32)
    dst = query.keypoints[matches.query].astype(np.float32)
    try:
        if model == "homography":
            hmat, inl = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, threshold, maxIters=max_iters,
                                           confidence=confidence)
        else:
            hmat, inl = cv2.findFundamentalMat(src, dst, cv2.USAC_MAGSAC, threshold, confidence, max_iters)
    except cv2.error as e:  # degenerate configurations (all points on a line, ...)
        log.debug("robust fit failed: %s", e)
        return empty
    if inl is None:
        return empty
    keep = inl.ravel().astype(bool)
    if keep.sum() < need:
        return empty
    kept = matches.subset(keep)
    if model == "homography" and homography_usable(hmat, ref.image_size, query.image_size):
        rw, rh = ref.image_size
        corners = np.array([[0, 0], [rw, 0], [rw, rh], [0, rh]], np.float32).reshape(-1, 1, 2)
        quad = cv2.perspectiveTransform(corners, hmat).reshape(-1, 2)
        frame = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float32)
        area, poly = cv2.intersectConvexConvex(quad.astype(np.float32), frame)
        if area > 0 and poly is not None:
            poly = poly.reshape(-1, 2)
            return Overlap(_poly_mask(poly, (w, h)), _as_list(poly), kept, hmat, "geometric")
    poly = _hull(query.keypoints[kept.query])
    usable_h = hmat if model == "homography" and homography_usable(hmat, ref.image_size, query.image_size) else None
    return Overlap(_poly_mask(poly, (w, h)), _as_list(poly), kept, usable_h, "geometric")


def compute_overlap(method: Method, ref: Features, query: Features, matches: Matches, **kw) -> Overlap:
    if method == "bbox":
        return bbox_overlap(query, matches)
    if method == "geometric":
        return geometric_overlap(ref, query, matches, **kw)
    raise ValueError(f"unknown overlap method {method!r} (valid: bbox, geometric)")
