"""Object-level regions: propose generously on the change map, keep what the cues agree is a change.

Why not threshold-and-connect: on real revisits the change map of several objects side by side and of
the background between them joins into frame-sized components, and cutting them by area loses the objects
(on the real dev set most objects were touched by a thresholded component, few at IoU ≥ 0.3). So:

1. **Proposals** (``propose``): the watershed basins of the smoothed change map above ``low``, grown
   from its h-maxima (peaks at least ``prominence`` above their surroundings). Each basin is one peak's
   region, so neighbouring objects part at the saddle between them (generous: most fail verification).
   Objects side by side whose change saturates join into one plateau and so one basin; a basin that
   narrows to a neck between compact parts is split into them (``split_at_necks``, ``neck``).
   Proposing the connected components as well (holes filled, for large flat objects) was tried and
   dropped: no gain on the dev set, false alarms on its change-free frames, and boxes spilling over the
   depth edges next to an object (``tests/test_parallax.py``).
2. **Verification** (``verify``): a proposal is a change only when
   - the paper's rule holds at region level on the side that holds the foreign thing: its unmatched
     keypoints number at least ``min_unmatched`` and outnumber its matched ones by ``margin`` and by a
     factor ``ratio`` ("matched" = a static match at any depth, ``detector.registration``), counting the
     query's keypoints in the box or the reference's mapped into it, whichever side has more unmatched
     ones (an added object also hides reference points, a removed one reveals query points, so the counts
     do not tell the kind). The factor is there because a difference does not scale with the box: a new
     object occludes what the reference saw behind it, so the static matches in its box are only the
     background left in the box around its outline, a small share whatever its size, while a large box
     over parallax the registration missed (a foreground post, a chair at a large baseline) holds many
     static matches and still passes any fixed margin (117 unmatched against 44 matched on a TUM
     change-free pair). On a host computing in fp32, three to one removed 4 of the 25 false regions on
     the TUM change-free pairs and no true region of the dev set (BENCHMARKS.md);
   - the mean photometric change inside is at least ``min_change``;
   - its content has no counterpart nearby in the other image: the best normalised cross-correlation of
     the box's patch within ±``search`` px of the other (registered) image, taken both ways, stays at or
     below ``max_ncc`` (a patch that only moved — parallax the registration missed, a repeated texture —
     finds itself; flat against flat counts as the same). The direction that fails decides the kind: the
     query's content absent from the reference is ``added``, the reference's absent from the query
     ``missing``;
   - where the backend has a dense descriptor map, its evidence peaks at ≥ ``min_descriptor`` in the box;
   - **its surroundings are seen by both views**: of the reference's keypoints around the box (a ring as
     wide as the box's larger side, at least 16 px, mapped into the query), at least ``min_context``
     are static matches. A new object stands on a surface, in front of a wall, that both views see, so
     the reference's features around it find their counterparts; content the reference never saw —
     beyond its field of view, behind a foreground edge at a large baseline — has surroundings that
     find none, and a change cannot be told there from "not seen". On the TUM change-free pairs this
     test removes half of the false regions that pass every other cue (BENCHMARKS.md). Where the
     surroundings hold few repeatable keypoints (a dark floor, a plain table top under another exposure:
     the reference's keypoints there find no counterpart whatever the scene did), the photometric map
     says it densely: the surroundings count as seen when at most ``max_ring_change`` of the ring's
     pixels in the overlap changed (above ``low``, the level at which change can belong to a region).
     A proposal that fails this test alone — every other cue holds — is not reported from this comparison
     but kept aside as ``unseen``: this reference cannot tell it from "not seen", and another one can; the
     multi-reference confirmation reports it when the comparison with the next reference by pose finds a
     region there (``detector.compare.confirm``);
   - **it is not background that the other view's foreground hid** (disocclusion): when the camera
     moves, content behind a nearer surface is revealed (or covered) over a strip as wide as the difference
     in parallax between the two depths, and that strip is new to one view by every other cue. The spread
     of parallax among the static matches around the box (their offsets from the homography, 10th to 90th
     percentile, in the same ring as the context) is that difference where a depth edge passes nearby;
     a proposal no wider than ``max_parallax`` times it along that direction can be such a strip and is
     not reported. A new object on a surface is larger than the parallax around it at a revisit's
     baseline (a few px to a few tens); a view that moved a metre round a desk reveals strips of a hundred.
     On the TUM change-free pairs it removed 7 of 22 false regions and no true region of the dev set
     (BENCHMARKS.md, "Background revealed by parallax");
   the keypoint rule, the context and the parallax test always, and ``votes`` of the other (soft) cues
   must hold.
   Each cue alone separates true from false proposals only partly (the keypoint rule best); requiring all
   of them is what brings the false regions down (``votes`` 3 against 2 in BENCHMARKS.md). The
   thresholds are absolute and were chosen on real imagery; on the simulator and on generated pairs the
   same cues sit elsewhere (the descriptor evidence of true proposals is much lower in the simulated
   office than in the warehouse), which is why planar scenes take the homography method
   (``planar_share``) and why this method scores lower on the simulator (BENCHMARKS.md); a camera whose
   clean run the homography method passes quietly is compared by that method instead
   (``detector.calibrate.check_method``), which is what two of the simulator's three sites get. Calibrating these
   thresholds per camera from the clean run's own change-free pairs, as Δ is, remains open.
3. **One region per object.** A textured object (a printed box, a can) changes unevenly: its print gives
   the change map several peaks, so the watershed cuts it into several basins, and often only one of
   them passes every cue — its box covers a part of the object and pairs with none (a can on a sofa arm
   came out as several basins). So a verified basin **grows** (``grow``) over the touching basins on which
   the keypoint rule holds too (unmatched keypoints, not matched ones: the object goes on there), and the
   grown region must pass the hard tests again — the keypoint rule over all of it, its surroundings seen
   by the reference, the parallax test: what says that the larger box is still an object and not background
   revealed beside it; when it passes, it replaces the basin. The soft cues are the seed's: measured over
   the box, the mean change and the NCC are diluted as the box takes in the object's less-changed parts
   and the background at its outline (the can's grown box, mostly white sofa, found itself in the
   reference), and the descriptor peak cannot fall below the seed's. So is the kind, which the two-way NCC
   decides: over the grown box the content both images share (a bowl's rim around a new pear) tips it.
   Only a basin that passed on its own grows, and only when it is the one verified basin among those
   touching ones: two objects that each passed stay two, objects joined by a neck stay apart (``split_at_necks``), and
   fragments none of which passed make nothing (joining every touching basin was tried: it merged two
   objects side by side on the dev set and added large false regions on the TUM change-free pairs,
   BENCHMARKS.md). Then (``suppress``) a proposal overlapping a more changed one (a grown one first) by
   more than ``nms_overlap`` of the smaller box goes. A kept region's box and outline are those of its ``body``
   (thin spill along a missed depth edge cut off, ``trim``); the cues above were measured on the whole.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from fleet.geometry import box_area, box_intersection

if TYPE_CHECKING:
    from detector.registration import CellEvidence

DEFAULT_CONF: dict[str, Any] = {
    "low": 0.4,  # change above this can belong to a region (watershed mask)
    "prominence": 0.1,  # a peak must rise this much above its surroundings to seed a region (h-maxima)
    "sigma": 1.0,  # Gaussian smoothing of the change map before the watershed, working-scale px
    "min_area": 160,  # smallest proposal, full-resolution px
    "max_frac": 0.25,  # proposals larger than this share of the frame are a failed registration, not objects
    "min_unmatched": 12,  # unmatched keypoints a region needs on its side (the paper's rule, region level)
    "margin": 3,  # … and by how many they must outnumber the matched ones (the paper: 1 per instance)
    "ratio": 3.0,  # … and by what factor (scale-free: a big box over missed parallax passes any margin)
    "min_change": 0.7,  # mean photometric change inside
    "max_ncc": 0.6,  # best NCC of the box's content within ±search px of the other image, both ways
    "search": 32,  # px (full resolution) searched for the content's counterpart
    # peak dense-descriptor evidence in the box (when the backend has a dense map); 0.6 at 1024 keypoints,
    # 0.55 since 512 (with the parallax test): BENCHMARKS.md, "Background revealed by parallax"
    "min_descriptor": 0.55,
    "min_context": 0.2,  # share of the reference's keypoints around the box that are static matches
    # … or at most this share of the ring's pixels changed (above ``low``): seen densely; 0 = keypoints only
    "max_ring_change": 0.2,
    # a box no wider than this times the spread of parallax around it (along it) may be revealed
    # background (disocclusion); 0 = test off
    "max_parallax": 1.0,
    "votes": 3,  # of the available soft cues (change, NCC, descriptor) this many must pass (all when fewer)
    "nms_overlap": 0.3,  # share of the smaller box two regions may overlap before one is dropped
    # 1: measure every cue on every proposal (benchmarks/proposal_cues.py); 0: a proposal that fails the
    # keypoint rule, the context or the parallax test is not measured further (the verdict is the same, at less cost)
    "measure_all": 0,
    # a basin that narrows to a neck under this share of its parts' inscribed radius is split into them
    # when every part is compact (solidity ≥ neck_solid): objects side by side whose change joins into one
    # plateau (``split_at_necks``); 0 = off. With photometric.neck (the homography method's): dev F1 0.495 →
    # 0.538, simulator 0.572 → 0.573, TUM pairs unchanged (BENCHMARKS.md, "Objects side by side")
    "neck": 0.6,
    "neck_solid": 0.85,
    # a kept region's box and outline are its body's: its mask opened by a disk of this share of its inscribed
    # radius, largest part (``body``), so that a thin spill of change along a misregistered edge beside the
    # object does not stretch the box; 0 = the whole mask. Dev F1 0.538 → 0.558, simulator and TUM pairs
    # unchanged (BENCHMARKS.md, "A region's body")
    "trim": 0.3,
    # 1: a verified basin grows over the touching basins that pass the keypoint rule, when it is the only
    # verified one among them (``grow``); 0 = off. Dev F1 0.558 → 0.596, frame accuracy 76.7 → 83.3 %,
    # simulator and TUM pairs unchanged (BENCHMARKS.md, "One object's fragments")
    "grow": 1,
}


@dataclass
class Proposal:
    """A candidate region at working scale: its mask and box, and the cues measured on it."""

    mask: np.ndarray  # bool, working scale, full frame
    box: tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive), working scale
    change: float  # mean change inside
    kind: str = "added"  # added | missing
    n_unmatched: int = 0
    n_matched: int = 0
    ncc: float = 1.0
    descriptor: float | None = None
    context: float = 1.0  # share of the reference's keypoints around the box that are static matches
    parallax: float = 0.0  # spread of parallax around the box ÷ its extent along it (measured when no earlier
    # test but the context failed, or with ``measure_all``)
    ring_changed: float = 1.0  # share of the ring's valid pixels whose change is above ``low`` (measured
    # where the keypoints alone leave the surroundings unseen, or with ``measure_all``)
    why: str = ""  # the first test it failed ("" = kept)
    members: int = 1  # basins it joins: 1, or more for a verified basin grown over its object (``grow``)
    # every test held but the context: this reference did not see its surroundings, another one may (``unseen``)
    unseen: bool = False


def propose(change: np.ndarray, valid: np.ndarray, c: dict[str, Any], scale: float) -> list[Proposal]:
    """Watershed basins of the smoothed change map grown from its h-maxima (see the module docstring)."""
    from scipy import ndimage as ndi
    from skimage.segmentation import watershed

    f = np.where(valid, change, 0).astype(np.float32)
    if c["sigma"] > 0:
        f = cv2.GaussianBlur(f, (0, 0), float(c["sigma"]))
    peaks = h_maxima((np.clip(f, 0, 1) * 255).astype(np.uint8), max(1, int(round(c["prominence"] * 255))))
    markers, n = ndi.label(peaks.astype(bool) & (f > c["low"]))
    if n == 0:
        return []
    labels = watershed(-f, markers, mask=f > c["low"])
    min_area = c["min_area"] * scale * scale
    out: list[Proposal] = []
    basins = [(sl, part) for i, sl in enumerate(ndi.find_objects(labels), 1) if sl is not None
              for part in split_at_necks(labels[sl] == i, float(c["neck"]), solid=float(c["neck_solid"]))]
    for sl, sub in basins:
        area = int(sub.sum())
        if area < min_area or area > c["max_frac"] * f.size:
            continue
        ys, xs = np.nonzero(sub)
        y0, x0 = sl[0].start, sl[1].start
        box = (int(x0 + xs.min()), int(y0 + ys.min()), int(x0 + xs.max() + 1), int(y0 + ys.max() + 1))
        mask = np.zeros(f.shape, bool)
        mask[sl] = sub
        out.append(Proposal(mask, box, float(change[mask].mean())))
    return out


def split_at_necks(mask: np.ndarray, neck: float, min_radius: float = 3.0, solid: float = 0.0,
                   depth: int = 2) -> list[np.ndarray]:
    """The parts of a binary ``mask`` joined only by necks. Where the mask narrows to a neck of half-width
    s between parts whose inscribed radii r exceed s / ``neck``, the level set {distance to the border > s}
    falls apart into the parts' cores; the lowest level at which two or more cores at least ``min_radius``
    px deep appear seeds the parts, every pixel of the mask goes to its core's basin (watershed on the
    distance), and each part is split again (``depth`` levels). Two touching objects (two cups side by side)
    meet at a neck much narrower than either; one object's faces and a convex blob have none, so they stay
    one part. The split stands only when every part is compact (solidity, area ÷ convex hull, at least
    ``solid``): a ragged change (a textured object's fragments, parallax along an edge) stays whole.
    ``neck`` ≤ 0: the mask itself."""
    from skimage.segmentation import watershed

    if neck <= 0 or depth < 1:
        return [mask]
    m = mask.astype(np.uint8)
    d = _depth(m)
    top = float(d.max())
    if top < min_radius:
        return [mask]
    cores: list[int] = []
    lab = None
    for t in np.arange(1.0, neck * top, 1.0):  # candidate neck half-widths, px
        n, lab = cv2.connectedComponents((d > t).astype(np.uint8), connectivity=8)
        if n <= 2:
            continue
        cores = [int(i) for i in np.unique(lab[d > max(t / neck, min_radius)])]  # deep enough for the neck
        if len(cores) >= 2:
            break
    if len(cores) < 2 or lab is None:
        return [mask]
    markers = np.zeros(m.shape, np.int32)
    for k, i in enumerate(cores, 1):
        markers[lab == i] = k
    basins = watershed(-d, markers, mask=m > 0)
    parts = [basins == k for k in range(1, len(cores) + 1)]
    if min(_solidity(q) for q in parts) < solid:
        return [mask]
    return [r for q in parts for r in split_at_necks(q, neck, min_radius, solid, depth - 1)]


def body(mask: np.ndarray, trim: float) -> np.ndarray:
    """``mask`` without its thin appendages: opened by a disk of ``trim`` × its inscribed radius (at least
    1 px), the largest part kept; the mask itself when ``trim`` ≤ 0 or nothing would be left. Why: a
    proposal grows over every pixel above ``low`` that its peak floods, including a strip of change a few px
    wide along a depth edge the registration missed next to the object; the object's own area is wide."""
    if trim <= 0 or not mask.any():
        return mask
    m = mask.astype(np.uint8)
    r = max(1, int(round(trim * float(_depth(m).max()))))
    opened = cv2.morphologyEx(m, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(opened, connectivity=8)
    if n <= 1:
        return mask
    return lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))


def _depth(m: np.ndarray) -> np.ndarray:
    """Each pixel's distance to the nearest pixel outside the uint8 mask ``m``, beyond the image counting as
    outside (a part cut by the frame is as deep as what is seen of it)."""
    return cv2.distanceTransform(cv2.copyMakeBorder(m, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0), cv2.DIST_L2,
                                 5)[1:-1, 1:-1]


def _solidity(mask: np.ndarray) -> float:
    """Area ÷ convex-hull area: about 1 for a compact blob (a cup, a box), low for a ragged fragment."""
    pts = cv2.findNonZero(mask.astype(np.uint8))
    hull = cv2.contourArea(cv2.convexHull(pts)) if pts is not None and len(pts) >= 3 else 0.0
    return float(mask.sum()) / max(hull, 1.0)


def h_maxima(img: np.ndarray, h: int) -> np.ndarray:
    """uint8 mask of the maxima of the uint8 ``img`` at least ``h`` high: ``skimage.morphology.h_maxima``'s
    result (reconstruction by dilation of ``img − h`` under ``img``, 8-connected; the residue ≥ h).

    Why not skimage's: the reconstruction is the unique fixpoint of "dilate, then clip under ``img``", so
    iterating OpenCV's 3 × 3 dilation gives the same mask bit for bit; on the change maps of real revisits it
    took 7.9 ms against skimage's 38.0 ms (its general n-D algorithm sorts every pixel) on one core
    (``benchmarks/bench_exact.py``)."""
    if h > int(img.max()) - int(img.min()):
        return np.zeros(img.shape, np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    rec = cv2.subtract(img, np.full_like(img, h))  # saturating, as skimage's integer path
    while True:
        nxt = cv2.min(cv2.dilate(rec, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0), img)
        if np.array_equal(nxt, rec):
            break
        rec = nxt
    return ((img.astype(np.int16) - rec) >= h).astype(np.uint8)


def _in_box(pts: np.ndarray, box: tuple[float, float, float, float]) -> np.ndarray:
    x, y = pts[:, 0], pts[:, 1]
    return (x >= box[0]) & (x < box[2]) & (y >= box[1]) & (y < box[3])


def best_ncc(a: np.ndarray, b: np.ndarray, box: tuple[int, int, int, int], search: int, flat: float = 3.0) -> float:
    """Best normalised cross-correlation of ``a``'s patch ``box`` within ±``search`` px of ``b`` (grey float32).
    Flat against flat (both patches' std below ``flat`` grey levels) counts as the same (1.0)."""
    x0, y0, x1, y1 = box
    h, w = b.shape
    patch = a[y0:y1, x0:x1]
    if patch.std() < flat and b[y0:y1, x0:x1].std() < flat:
        return 1.0
    area = b[max(0, y0 - search):min(h, y1 + search), max(0, x0 - search):min(w, x1 + search)]
    if area.shape[0] < patch.shape[0] or area.shape[1] < patch.shape[1] or patch.size < 4:
        return 1.0
    return float(cv2.matchTemplate(area, patch, cv2.TM_CCOEFF_NORMED).max())


def _around(box: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """``box`` grown on every side by its larger side, at least 16 px: where its surroundings are looked at."""
    e = max(16.0, box[2] - box[0], box[3] - box[1])
    return box[0] - e, box[1] - e, box[2] + e, box[3] + e


def context_share(r_kp: np.ndarray, r_matched: np.ndarray, box: tuple[float, float, float, float]) -> float:
    """Share of the reference's keypoints in a ring around ``box`` (full px, query frame) that are static
    matches; the ring is as wide as the box's larger side, at least 16 px. No keypoint there: 0."""
    ring = _in_box(r_kp, _around(box)) & ~_in_box(r_kp, box)
    n = int(ring.sum())
    return float((ring & r_matched).sum()) / n if n else 0.0


def ring_changed(change: np.ndarray, valid: np.ndarray, box: tuple[int, int, int, int], low: float,
                 scale: float) -> float:
    """Share of the valid pixels in the ring around ``box`` (working scale, as ``context_share``'s ring)
    whose change exceeds ``low``. No valid pixel there: 1 (nothing says the surroundings were seen)."""
    h, w = change.shape
    x0, y0, x1, y1 = (int(round(v)) for v in _around(tuple(v / scale for v in box)))
    x0, y0, x1, y1 = (max(0, int(x0 * scale)), max(0, int(y0 * scale)), min(w, int(np.ceil(x1 * scale))),
                      min(h, int(np.ceil(y1 * scale))))
    ring = valid[y0:y1, x0:x1].copy()
    ring[box[1] - y0:box[3] - y0, box[0] - x0:box[2] - x0] = False
    n = int(ring.sum())
    return float((change[y0:y1, x0:x1][ring] > low).sum()) / n if n else 1.0


def parallax_ratio(pts: np.ndarray, offsets: np.ndarray, box: tuple[float, float, float, float]) -> float:
    """How wide a strip the parallax around ``box`` could reveal, as a share of the box's width along it.

    ``pts``: the static matches' query positions, ``offsets``: their parallax (query position − the
    homography's image of the reference position), full px. The spread is the distance between the 10th
    and 90th percentile offsets (per axis) of the matches in the box and its surroundings (as
    ``context_share``); fewer than 4 there: 0 (nothing says a depth edge is near)."""
    sel = _in_box(pts, _around(box))
    if int(sel.sum()) < 4:
        return 0.0
    lo, hi = np.percentile(offsets[sel], [10, 90], axis=0)
    d = hi - lo
    spread = float(np.hypot(d[0], d[1]))
    if spread == 0.0:
        return 0.0
    extent = (abs(d[0]) * (box[2] - box[0]) + abs(d[1]) * (box[3] - box[1])) / spread
    return spread / max(extent, 1.0)


def verify(props: list[Proposal], c: dict[str, Any], scale: float, q_grey: np.ndarray, r_grey: np.ndarray,
           q_kp: np.ndarray, q_matched: np.ndarray, r_kp: np.ndarray, r_matched: np.ndarray,
           cell_evidence: np.ndarray | CellEvidence | None, cell_scale: tuple[float, float],
           parallax: tuple[np.ndarray, np.ndarray] | None = None,
           change: tuple[np.ndarray, np.ndarray] | None = None) -> list[Proposal]:
    """Measure every cue on each proposal and set ``why`` to the tests it fails (see the docstring).

    ``parallax``: the static matches' query positions and parallax offsets (``parallax_ratio``); None
    leaves the parallax test out. ``change``: the change map and where it is valid (working scale), for
    the surroundings' dense test (``ring_changed``); None: keypoints only. A basin that fails the context
    alone is measured on, and is ``unseen`` when every other cue holds."""
    search = max(1, int(round(c["search"] * scale)))
    for p in props:
        full = tuple(v / scale for v in p.box)
        iq, ir = _in_box(q_kp, full), _in_box(r_kp, full)
        uq, mq = int((iq & ~q_matched).sum()), int((iq & q_matched).sum())
        ur, mr = int((ir & ~r_matched).sum()), int((ir & r_matched).sum())
        # the keypoint rule counts the side with more unmatched points (an added object hides reference
        # points too, a removed one reveals query points); the kind is decided by the two-way NCC below,
        # except on a grown region (``grow``), which keeps its seed's: over the larger box the NCC is diluted
        # by the object's less-changed parts and the background at its outline, both seen in both images
        decide_kind = p.members == 1
        if decide_kind:
            p.kind = "added"
        p.n_unmatched, p.n_matched = (uq, mq) if uq >= ur else (ur, mr)
        fails, soft = [], []
        if not keypoint_rule(p, c):
            fails.append(f"keypoints: {p.n_unmatched} unmatched, {p.n_matched} matched")
        p.context = context_share(r_kp, r_matched, full)
        measure = c["measure_all"] or p.context < c["min_context"]  # the ring decides only then
        if change is not None and measure:
            p.ring_changed = ring_changed(change[0], change[1], p.box, float(c["low"]), scale)
        seen_densely = 0 < c["max_ring_change"] and p.ring_changed <= c["max_ring_change"]
        not_seen = p.context < c["min_context"] and not seen_densely
        if not_seen:
            fails.append(f"surroundings not seen by the reference ({p.context:.2f} matched, "
                         f"{p.ring_changed:.0%} changed)")
        if parallax is not None and (c["measure_all"] or len(fails) == int(not_seen)):
            p.parallax = parallax_ratio(parallax[0], parallax[1], full)
            if c["max_parallax"] > 0 and p.parallax >= c["max_parallax"]:
                fails.append(f"may be background revealed by parallax (spread {p.parallax:.2f}× the box)")
        # rejected whatever the soft cues say, unless the context alone failed (for ``unseen``, on a basin)
        if fails and not c["measure_all"] and not (len(fails) == int(not_seen) and p.members == 1):
            p.why = "; ".join(fails)
            continue
        if p.change < c["min_change"]:
            soft.append(f"mean change {p.change:.2f}")
        a, b = best_ncc(q_grey, r_grey, p.box, search), best_ncc(r_grey, q_grey, p.box, search)
        p.ncc = min(a, b)
        if a > b and decide_kind:  # the query's content is found in the reference, not the other way: removed
            p.kind = "missing"
        if p.ncc > c["max_ncc"]:
            soft.append(f"found nearby in the other image (NCC {p.ncc:.2f})")
        n_cues = 2
        if cell_evidence is not None:
            sx, sy = cell_scale  # full px → cells
            x0, y0, x1, y1 = full
            cells = cell_evidence[int(y0 * sy):max(int(y0 * sy) + 1, int(np.ceil(y1 * sy))),
                                  int(x0 * sx):max(int(x0 * sx) + 1, int(np.ceil(x1 * sx)))]
            p.descriptor = float(cells.max()) if cells.size else 0.0
            n_cues = 3
            if p.descriptor < c["min_descriptor"]:
                soft.append(f"descriptor evidence {p.descriptor:.2f}")
        if n_cues - len(soft) < min(int(c["votes"]), n_cues):
            fails += soft
        p.unseen = not_seen and len(fails) == 1 and p.members == 1
        p.why = "; ".join(fails)
    return props


def keypoint_rule(p: Proposal, c: dict[str, Any]) -> bool:
    """The paper's rule at region level (``min_unmatched``, ``margin``, ``ratio``) on ``p``'s counts."""
    return not (p.n_unmatched < c["min_unmatched"] or p.n_unmatched - p.n_matched < c["margin"]
                or p.n_unmatched < c["ratio"] * p.n_matched)


def grow(props: list[Proposal], c: dict[str, Any]) -> list[Proposal]:
    """Verified proposals grown over the touching basins that are the same object's other fragments
    (the module docstring, step 3), to be verified in turn; the proposals measured by ``verify``.

    The basins that pass the keypoint rule are joined where they touch (8-connected); a set holding exactly
    one verified basin becomes one new proposal, unless the set narrows to a neck between compact parts
    (``split_at_necks``: objects side by side). A set with two or more verified basins is left alone (two
    objects that each passed on their own stay two), and one with none makes nothing (no region is added that
    no basin earned by itself). A grown proposal is of its seed's kind (``verify`` keeps it); ``verify_and_grow``
    verifies them on the hard tests only."""
    cand = [p for p in props if keypoint_rule(p, c)]
    if len(cand) < 2:
        return []
    _, lab = cv2.connectedComponents(np.logical_or.reduce([p.mask for p in cand]).astype(np.uint8),
                                     connectivity=8)
    sets: dict[int, list[Proposal]] = {}
    for p in cand:  # basins are disjoint; touching ones share a connected component of their union
        ys, xs = np.nonzero(p.mask)
        sets.setdefault(int(lab[ys[0], xs[0]]), []).append(p)
    out = []
    for ps in sets.values():
        if len(ps) < 2 or sum(not p.why for p in ps) != 1:
            continue
        mask = np.logical_or.reduce([p.mask for p in ps])
        if len(split_at_necks(mask, float(c["neck"]), solid=float(c["neck_solid"]))) > 1:
            continue
        ys, xs = np.nonzero(mask)
        box = (int(xs.min()), int(ys.min()), int(xs.max() + 1), int(ys.max() + 1))
        area = np.array([p.mask.sum() for p in ps], float)
        change = float(np.dot(area, [p.change for p in ps]) / area.sum())  # = the mean change over ``mask``
        seed = next(p for p in ps if not p.why)
        out.append(Proposal(mask, box, change, kind=seed.kind, members=len(ps)))
    return out


def verify_and_grow(props: list[Proposal], c: dict[str, Any], *args: Any) -> list[Proposal]:
    """``verify`` every proposal (``args`` as for ``verify`` after ``c``), then, with ``grow`` on, add the
    grown proposals verified on the hard tests only (``votes`` 0: their soft cues are their seed's)."""
    props = verify(props, c, *args)
    if c["grow"]:
        props += verify(grow(props, c), {**c, "votes": 0}, *args)
    return props


def _apart(ordered: list[Proposal], overlap: float, taken: list[Proposal] | None = None) -> list[Proposal]:
    """``ordered`` taken greedily, each unless it overlaps one already taken (or one of ``taken``) by >
    ``overlap`` of the smaller box."""
    before = list(taken or [])
    out: list[Proposal] = []
    for p in ordered:
        boxes = [k.box for k in before + out]
        if boxes:
            smaller = np.minimum(box_area([p.box])[0], box_area(boxes))
            if (box_intersection([p.box], boxes)[0] > overlap * smaller).any():
                continue
        out.append(p)
    return out


def unseen(props: list[Proposal], kept: list[Proposal], overlap: float) -> list[Proposal]:
    """The proposals that held every test but the context (``Proposal.unseen``), most changed first, less
    those overlapping a kept one or an earlier one by > ``overlap`` of the smaller box (as ``suppress``):
    changes this reference cannot tell from "not seen", for another reference to tell
    (``detector.compare.confirm``)."""
    return _apart(sorted((p for p in props if p.unseen), key=lambda p: -p.change), overlap, kept)


def suppress(props: list[Proposal], overlap: float) -> list[Proposal]:
    """Kept proposals, grown ones (``grow``) first, then the most changed; one that overlaps a kept one by >
    ``overlap`` of the smaller box goes (a grown region replaces the basin it grew from)."""
    return _apart(sorted((p for p in props if not p.why), key=lambda p: (p.members == 1, -p.change)), overlap)
