"""Generated reference/query pairs with known ground truth, for tests and ``fleetwatch detect --demo``.

A pair is two views of one scene (a real photo from scikit-image that loads offline, or a procedural
textured scene): the query is the reference's view moved by a known homography (shift, small rotation,
zoom, perspective), with a lighting change (gain, offset, a smooth illumination gradient) and sensor
noise. Both views are cut from a larger canvas, so neither has black borders.

Changes with a known mask in *query* pixels:
- ``added``: a foreign object (a patch of another photo or a procedural texture, irregular outline)
  pasted into the query;
- ``removed``: the object is in the reference and gone from the query, where the background shows.
"""

from __future__ import annotations

from typing import Literal

import cv2
import msgspec
import numpy as np

ChangeKind = Literal["none", "added", "removed", "replaced"]

PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "camera", "brick", "gravel", "coins", "cat")
"""scikit-image photos bundled with the package (no download)."""


class SynthPair(msgspec.Struct):
    """One generated pair. ``homography`` maps reference pixels to query pixels (3×3)."""

    ref: np.ndarray  # H×W×3 uint8 BGR
    query: np.ndarray  # H×W×3 uint8 BGR
    masks: list[np.ndarray]  # bool H×W per change, query pixels
    kinds: list[str]  # "added" | "removed" per mask (a "replaced" pair has one of each)
    homography: np.ndarray  # float64 3×3, ref → query

    def boxes(self) -> list[tuple[int, int, int, int]]:
        """Ground-truth boxes x0, y0, x1, y1 (exclusive) of the masks."""
        out = []
        for m in self.masks:
            ys, xs = np.nonzero(m)
            out.append((int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1))
        return out


def photo(name: str) -> np.ndarray:
    """A scikit-image sample photo as BGR uint8 (only ones shipped with the package)."""
    import skimage.data

    if name not in PHOTOS:
        raise ValueError(f"unknown photo {name!r} (valid: {', '.join(PHOTOS)})")
    img = getattr(skimage.data, name)()
    if img.ndim == 2:
        img = np.stack([img] * 3, axis=-1)
    return cv2.cvtColor(np.ascontiguousarray(img[:, :, :3]), cv2.COLOR_RGB2BGR)


def procedural_scene(size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A textured BGR scene (w, h): shaded shapes, lines and fine noise texture, so keypoints exist."""
    w, h = size
    img = np.zeros((h, w, 3), np.uint8)
    base = cv2.resize(rng.integers(40, 200, (max(2, h // 64), max(2, w // 64), 3), dtype=np.uint8), (w, h))
    img[:] = base
    for _ in range(int(w * h / 2500)):
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        kind = rng.integers(3)
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        r = int(rng.integers(4, max(6, min(w, h) // 12)))
        if kind == 0:
            cv2.circle(img, (x, y), r, color, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img, (x, y), (x + r, y + int(rng.integers(4, 2 * r))), color, -1)
        else:
            cv2.line(img, (x, y), (x + int(rng.integers(-3 * r, 3 * r)), y + int(rng.integers(-3 * r, 3 * r))),
                     color, int(rng.integers(1, 4)), cv2.LINE_AA)
    noise = rng.normal(0, 12, (h, w, 1))
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def _object(size: tuple[int, int], rng: np.random.Generator, source: str | None) -> tuple[np.ndarray, np.ndarray]:
    """A foreign object: BGR patch (h×w×3) and its irregular bool mask."""
    w, h = size
    if source is None:
        patch = procedural_scene((w, h), rng)
        # bold stripes make it look like a manufactured object and give it corners
        for k in range(0, w + h, 12):
            cv2.line(patch, (k, 0), (k - h, h), tuple(int(c) for c in rng.integers(0, 256, 3)), 3)
    else:
        src = photo(source)
        sh, sw = src.shape[:2]
        scale = max(w / sw, h / sh) * rng.uniform(1.2, 2.5)
        src = cv2.resize(src, (int(sw * scale) + 1, int(sh * scale) + 1), interpolation=cv2.INTER_AREA)
        y0 = int(rng.integers(0, src.shape[0] - h + 1))
        x0 = int(rng.integers(0, src.shape[1] - w + 1))
        patch = src[y0 : y0 + h, x0 : x0 + w].copy()
    # irregular convex-ish outline: a polygon around the centre with random radii
    n = 9
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    rad = rng.uniform(0.75, 1.0, n)
    pts = np.stack([w / 2 + rad * (w / 2 - 1) * np.cos(ang), h / 2 + rad * (h / 2 - 1) * np.sin(ang)], 1)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], 1)
    return patch, mask.astype(bool)


def _random_homography(rng: np.random.Generator, size: tuple[int, int], strength: float) -> np.ndarray:
    """Camera motion between the views: shift, small rotation/zoom about the centre, mild perspective."""
    w, h = size
    dx, dy = rng.uniform(-0.08, 0.08) * w * strength, rng.uniform(-0.05, 0.05) * h * strength
    ang = np.deg2rad(rng.uniform(-4, 4) * strength)
    s = 1 + rng.uniform(-0.06, 0.06) * strength
    c = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1]])
    r = np.array([[s * np.cos(ang), -s * np.sin(ang), 0], [s * np.sin(ang), s * np.cos(ang), 0], [0, 0, 1]])
    p = np.eye(3)
    p[2, :2] = rng.uniform(-1e-4, 1e-4, 2) * strength * 640 / w
    t = np.array([[1, 0, w / 2 + dx], [0, 1, h / 2 + dy], [0, 0, 1]])
    return t @ p @ r @ c


def _lighting(img: np.ndarray, rng: np.random.Generator, strength: float, noise: float) -> np.ndarray:
    h, w = img.shape[:2]
    gain = 1 + rng.uniform(-0.25, 0.25) * strength
    bias = rng.uniform(-20, 20) * strength
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    gx, gy = rng.uniform(-0.25, 0.25, 2) * strength
    field = 1 + gx * (xx / w - 0.5) + gy * (yy / h - 0.5)  # a lamp off to one side
    out = img.astype(np.float32) * (gain * field)[..., None] + bias
    out += rng.normal(0, noise, out.shape)
    return np.clip(out, 0, 255).astype(np.uint8)


def _paint_into(canvas: np.ndarray, obj_img: np.ndarray, mask_q: np.ndarray, to_canvas: np.ndarray) -> np.ndarray:
    """A copy of ``canvas`` with ``obj_img`` (query pixels, where ``mask_q``) painted where it maps."""
    size = (canvas.shape[1], canvas.shape[0])
    warped = cv2.warpPerspective(obj_img, to_canvas, size, flags=cv2.INTER_LINEAR)
    wmask = cv2.warpPerspective(mask_q.astype(np.uint8), to_canvas, size, flags=cv2.INTER_NEAREST)
    out = canvas.copy()
    out[wmask > 0] = warped[wmask > 0]
    return out


def make_pair(
    kind: ChangeKind = "added",
    *,
    scene: str = "astronaut",
    size: tuple[int, int] = (640, 480),
    seed: int = 0,
    motion: float = 1.0,
    lighting: float = 1.0,
    noise: float = 3.0,
    object_size: float = 0.18,
    object_source: str | None = "coffee",
) -> SynthPair:
    """Generate one pair.

    ``scene``: a name from ``PHOTOS`` or ``"procedural"``; ``size``: (w, h) of both images; ``motion``,
    ``lighting``: 0 = none, 1 = typical robot revisit; ``noise``: sensor noise σ in grey levels;
    ``object_size``: object's longer side as a share of the image width; ``object_source``: a photo
    to cut the object from, or None for a procedural texture. ``replaced``: the query's new object stands
    half an object off from where the reference showed a different one (masks: added, then removed —
    the removed one's mask is its place not hidden by the new object).
    """
    if kind not in ("none", "added", "removed", "replaced"):
        raise ValueError(f"kind must be 'none', 'added', 'removed' or 'replaced', got {kind!r}")
    w, h = size
    rng = np.random.default_rng(seed)
    canvas_size = (int(w * 1.5), int(h * 1.5))
    if scene == "procedural":
        canvas = procedural_scene(canvas_size, rng)
    else:
        canvas = cv2.resize(photo(scene), canvas_size, interpolation=cv2.INTER_CUBIC)
    # reference view: the canvas's centre crop; query view: the same, moved by h_q (ref → query)
    crop = np.array([[1, 0, -(canvas_size[0] - w) / 2], [0, 1, -(canvas_size[1] - h) / 2], [0, 0, 1]])
    h_q = _random_homography(rng, size, motion)
    ref_canvas = canvas
    masks: list[np.ndarray] = []
    kinds: list[str] = []
    obj_mask_q = None
    if kind != "none":
        ow = int(w * object_size * rng.uniform(0.8, 1.2))
        oh = int(ow * rng.uniform(0.7, 1.3))
        patch, pmask = _object((ow, oh), rng, object_source)
        # place it inside the central part of the query so it is in the overlap
        qx = int(rng.integers(int(0.2 * w), int(0.8 * w) - ow))
        qy = int(rng.integers(int(0.2 * h), max(int(0.2 * h) + 1, int(0.8 * h) - oh)))
        obj_mask_q = np.zeros((h, w), bool)
        obj_mask_q[qy : qy + oh, qx : qx + ow] = pmask
        if kind == "replaced":
            # the reference's object is a different one, half an object off: B now stands partly where A was
            a_patch, a_mask = _object((ow, oh), rng, None if object_source is not None else "coffee")
            ax = min(w - ow, qx + ow // 2)
            a_mask_q = np.zeros((h, w), bool)
            a_mask_q[qy : qy + oh, ax : ax + ow] = a_mask
            obj_img = np.zeros((h, w, 3), np.uint8)
            obj_img[qy : qy + oh, ax : ax + ow] = a_patch
            ref_canvas = _paint_into(canvas, obj_img, a_mask_q, np.linalg.inv(crop) @ np.linalg.inv(h_q))
            a_mask_q &= ~obj_mask_q  # B occludes A's place where they overlap
        if kind == "removed":
            # paint the object into the canvas where the query's patch maps, so only the reference has it
            to_canvas = np.linalg.inv(crop) @ np.linalg.inv(h_q)
            obj_img = np.zeros((h, w, 3), np.uint8)
            obj_img[qy : qy + oh, qx : qx + ow] = patch
            warped = cv2.warpPerspective(obj_img, to_canvas, canvas_size, flags=cv2.INTER_LINEAR)
            wmask = cv2.warpPerspective(obj_mask_q.astype(np.uint8), to_canvas, canvas_size, flags=cv2.INTER_NEAREST)
            ref_canvas = canvas.copy()
            ref_canvas[wmask > 0] = warped[wmask > 0]
    ref = cv2.warpPerspective(ref_canvas, crop, size, flags=cv2.INTER_LINEAR)
    query = cv2.warpPerspective(canvas, h_q @ crop, size, flags=cv2.INTER_LINEAR)
    if kind in ("added", "replaced"):
        roi = query[qy : qy + oh, qx : qx + ow]
        roi[pmask] = patch[pmask]
        # soften the pasted edge a little (a real object's edge is not a cut-out step)
        edge = cv2.dilate(obj_mask_q.astype(np.uint8), np.ones((3, 3))) - cv2.erode(
            obj_mask_q.astype(np.uint8), np.ones((3, 3))
        )
        blurred = cv2.GaussianBlur(query, (3, 3), 0)
        query[edge > 0] = blurred[edge > 0]
    if obj_mask_q is not None:
        masks.append(obj_mask_q)
        kinds.append("added" if kind == "replaced" else kind)
    if kind == "replaced":
        masks.append(a_mask_q)
        kinds.append("removed")
    ref = _lighting(ref, rng, 0.0, noise)
    query = _lighting(query, rng, lighting, noise)
    return SynthPair(ref=ref, query=query, masks=masks, kinds=kinds, homography=h_q)


def shifted_sequence(
    n: int, *, scene: str = "astronaut", size: tuple[int, int] = (640, 480), step: float = 0.03, seed: int = 0,
    noise: float = 2.0, zoom: float = 0.02,
) -> list[np.ndarray]:
    """``n`` consecutive frames of a camera panning horizontally by ``step`` × width per frame.

    Consecutive frames are the "horizontally shifted pairs" the paper's self-calibration uses. ``zoom``
    (per frame, about the centre) stands in for the parallax of a real scene: without it every true
    match moves by exactly the same vector, which no real camera sees.
    """
    w, h = size
    rng = np.random.default_rng(seed)
    pan = int(np.ceil(step * w * n)) + 1
    canvas_size = (w + pan, int(h * 1.2))
    if scene == "procedural":
        canvas = procedural_scene(canvas_size, rng)
    else:
        canvas = cv2.resize(photo(scene), canvas_size, interpolation=cv2.INTER_CUBIC)
    y0 = (canvas_size[1] - h) // 2
    frames = []
    for k in range(n):
        x = step * w * k
        z = (1 + zoom) ** k
        m = np.array([[z, 0, w / 2 - z * (x + w / 2)], [0, z, h / 2 - z * (y0 + h / 2)]], np.float64)
        f = cv2.warpAffine(canvas, m, size, flags=cv2.INTER_LINEAR)
        frames.append(_lighting(f, rng, 0.2, noise))
    return frames
