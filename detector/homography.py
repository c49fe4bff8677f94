"""The ``homography`` and ``paper`` methods: one homography (or none) registers the views, and the regions
come from segments, DBSCAN clusters of unmatched keypoints and thresholded change components.

- ``paper`` (preset ``paper``): the paper's method — the bounding box of the matches as overlap, the
  instance rule (``n_unmatched − n_matched ≥ margin``) on the segmenter's instances, DBSCAN of the leftover
  unmatched points (``_cluster_regions``); no geometric or photometric check.
- ``homography`` (preset ``homography``, the first default, kept to measure against): guided matches
  (``_guided``), a thresholded photometric change map on the reference warped by the homography, split
  into components (``_change_regions``), a symmetric pass for removed objects and a nested-object pass.
  Its rules and the measurements behind them are in BENCHMARKS.md ("The homography method").
- The ``default`` preset takes this method too for planar scenes (``planar_share``), where one homography
  explains the static scene and there is no parallax to guard against (``detector.pipeline``). There a
  changed component that narrows to a neck between compact parts is split into them first
  (``split_at_necks``, ``photometric.neck``): objects standing side by side merge into one component once
  the change map's window and the closing bridge the gap between them, and one box over both pairs with
  neither. (The ``homography`` preset splits so too: one method, wherever it runs.)

One class, ``HomographyMethod``, holds the pipeline's configuration and segmenter; ``compare`` is called by
``Pipeline`` once the overlap is known.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from detector.evidence import change_map, colour_corrected
from detector.features import Features, Matches
from detector.regions import split_at_necks
from fleet.geometry import box_iou
from fleet.report import Region, RegionKind, Report

if TYPE_CHECKING:
    from detector.pipeline import RegionsNeeded, Trace


def lookup(mask: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """``mask`` (any dtype, H×W) at float points [N×2] (x, y); points outside read as 0."""
    h, w = mask.shape[:2]
    if len(pts) == 0:
        return np.zeros(0, mask.dtype)
    xi = np.round(pts[:, 0]).astype(np.int64)
    yi = np.round(pts[:, 1]).astype(np.int64)
    ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    out = np.zeros(len(pts), mask.dtype)
    out[ok] = mask[yi[ok], xi[ok]]
    return out


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    x, y, w, h = cv2.boundingRect(mask.astype(np.uint8))
    return int(x), int(y), int(x + w), int(y + h)


def mask_polygon(mask: np.ndarray, scale: float = 1.0) -> list[tuple[int, int]]:
    cs, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not cs:
        return []
    c = max(cs, key=cv2.contourArea)
    c = np.round(cv2.approxPolyDP(c, 1.5, True).reshape(-1, 2) / scale).astype(int)
    return [tuple(p) for p in c.tolist()]


def dbscan(pts: np.ndarray, eps: float, min_pts: int) -> np.ndarray:
    from sklearn.cluster import DBSCAN

    if len(pts) < min_pts:
        return np.full(len(pts), -1)
    return DBSCAN(eps=eps, min_samples=min_pts).fit(pts).labels_


def scaled_box(comp: np.ndarray, sx: float, sy: float, shape: tuple[int, ...]) -> tuple[int, int, int, int]:
    x0, y0, x1, y1 = mask_box(comp)
    h, w = shape[:2]
    return (max(0, int(np.floor(x0 / sx))), max(0, int(np.floor(y0 / sy))),
            min(w, int(np.ceil(x1 / sx))), min(h, int(np.ceil(y1 / sy))))


def _area(b: tuple[int, int, int, int]) -> int:
    return max(0, b[2] - b[0]) * max(0, b[3] - b[1])


def _count_in_box(pts: np.ndarray, box: tuple[int, int, int, int]) -> int:
    """How many points (x, y) lie in the box x0, y0, x1, y1 (exclusive)."""
    if len(pts) == 0:
        return 0
    x, y = pts[:, 0], pts[:, 1]
    return int(((x >= box[0]) & (x < box[2]) & (y >= box[1]) & (y < box[3])).sum())


class HomographyMethod:
    """The regions of the ``homography`` and ``paper`` methods; ``conf`` is the pipeline's."""

    def __init__(self, conf: dict[str, Any], segmenter: Any = None) -> None:
        self.conf, self.segmenter = conf, segmenter

    def compare(self, ref: np.ndarray, query: np.ndarray, rf: Features, qf: Features, ov: Any,
                all_matches: Matches | None, fields: dict[str, Any], timings: dict[str, float], trace: Trace,
                eps: float | None, regions_needed: RegionsNeeded | None = None) -> Report:
        """Regions of ``query`` against ``ref`` given their overlap ``ov`` (``detector.overlap``);
        ``regions_needed`` as for ``Pipeline.compare``."""
        c = self.conf
        qw, qh = qf.image_size
        if c["guided"] and ov.homography is not None and all_matches is not None:
            ov.matches = self._guided(rf, qf, all_matches, ov.homography)

        q_matched = np.zeros(len(qf), bool)
        q_matched[ov.matches.query] = True
        trace.query_matched = q_matched
        if regions_needed is not None and not regions_needed(fields.get("overlap"), q_matched):
            return Report(status="ok", regions=[], **fields)
        q_in = lookup(ov.mask, qf.keypoints).astype(bool)
        q_unm = q_in & ~q_matched  # unmatched query points in the overlap: the evidence of an added object

        r_unm_pts = np.zeros((0, 2), np.float32)
        if ov.homography is not None:
            r_matched = np.zeros(len(rf), bool)
            r_matched[ov.matches.ref] = True
            mapped = cv2.perspectiveTransform(rf.keypoints.reshape(-1, 1, 2).astype(np.float64),
                                              ov.homography).reshape(-1, 2).astype(np.float32)
            trace.ref_kp_in_query, trace.ref_matched = mapped, r_matched
            r_in = lookup(ov.mask, mapped).astype(bool)
            r_unm_pts = mapped[r_in & ~r_matched]

        diag = float(np.hypot(qw, qh))
        eps_cap = None if c["eps_max"] is None else c["eps_max"] * diag
        regions: list[Region] = []

        # dense photometric change (needs H)
        ph = c["photometric"]
        change_full = None
        if ph["enabled"] and ov.homography is not None:
            t = time.perf_counter()
            change_full, small = self._change(ref, query, ov.homography, ov.mask)
            if all_matches is not None and len(all_matches):
                src = rf.keypoints[all_matches.ref].reshape(-1, 1, 2).astype(np.float64)
                small["cand_q"] = qf.keypoints[all_matches.query]
                small["cand_res"] = small["cand_q"] - cv2.perspectiveTransform(src, ov.homography).reshape(-1, 2)
            trace.change = change_full
            timings["photometric"] = (time.perf_counter() - t) * 1e3

        # segments: the instance rule (+ photometric verification where available)
        t = time.perf_counter()
        used = np.zeros(len(qf), bool)
        if self.segmenter is not None:
            for mask, label, score, inside in self._selected_instances(query, ov.mask, qf.keypoints, q_unm,
                                                                        q_matched, trace):
                if change_full is not None:
                    score = float(change_full[mask].mean())
                    if score < ph["verify"]:
                        continue
                trace.selected.append(mask)
                used |= inside & q_unm
                n_u, n_m = int((inside & q_unm).sum()), int((inside & q_matched).sum())
                regions.append(Region(kind="added", source="segment", bbox=mask_box(mask),
                                      score=float(np.clip(score, 0, 1)), polygon=mask_polygon(mask), label=label,
                                      n_matched=n_m, n_unmatched=n_u))
            timings["segment"] = (time.perf_counter() - t) * 1e3

        t = time.perf_counter()
        left = qf.keypoints[q_unm & ~used]
        if change_full is not None:
            regions += self._change_regions(small, change_full, left, qf.keypoints[q_matched], r_unm_pts,
                                            ov.mask, regions, eps_cap, query, ref, ov.homography)
        else:
            regions += self._cluster_regions(left, qf.keypoints[q_matched], "added", eps_cap, trace, (qw, qh),
                                             rf.keypoints, eps)
            if c["missing"] and len(r_unm_pts):
                regions += self._cluster_regions(r_unm_pts, None, "missing", eps_cap, trace, (qw, qh),
                                                 rf.keypoints, eps)
        timings["regions"] = (time.perf_counter() - t) * 1e3
        return Report(status="ok", regions=regions, **fields)

    def _guided(self, rf: Features, qf: Features, all_matches: Matches, hmat: np.ndarray) -> Matches:
        """Every mutual candidate (at Δ = 0) that agrees with H within the RANSAC threshold counts as matched.

        Δ picks reliable matches to fit the geometry; once H is known, a weaker match that lands where H
        says is evidence that the point is still there. Without this, a strict (self-calibrated) Δ turns
        true matches into "unmatched" evidence all over the frame.
        """
        if len(all_matches) == 0:
            return all_matches
        src = rf.keypoints[all_matches.ref].reshape(-1, 1, 2).astype(np.float64)
        proj = cv2.perspectiveTransform(src, hmat).reshape(-1, 2)
        err = np.linalg.norm(proj - qf.keypoints[all_matches.query], axis=1)
        return all_matches.subset(err < float(self.conf["ransac_px"]))

    def _selected_instances(self, query: np.ndarray, roi: np.ndarray, kp: np.ndarray, q_unm: np.ndarray,
                            q_matched: np.ndarray, trace: Trace):
        """(mask, label, score, keypoints-inside) of the instances passing the paper's rule
        ``n_unmatched − n_matched ≥ margin`` (and n_unmatched ≥ 1). Label-image segmenters are counted with
        one ``bincount`` and only the selected masks are built."""
        margin = self.conf["margin"]
        if hasattr(self.segmenter, "labels"):
            lab = self.segmenter.labels(query)
            sc = self.segmenter.conf
            lab = np.where(roi, lab + 1, 0)  # 0 = outside the overlap
            n = int(lab.max()) + 1
            area = np.bincount(lab.ravel(), minlength=n)
            kl = lookup(lab, kp).astype(np.int64)
            nu = np.bincount(kl[q_unm], minlength=n)
            nm = np.bincount(kl[q_matched], minlength=n)
            roi_area = max(1, int(roi.sum()))
            ok = (area >= sc["min_area"]) & (area <= sc["max_area_frac"] * roi_area) & (nu >= 1) & (nu - nm >= margin)
            ok[0] = False
            trace.labels = lab
            for i in np.flatnonzero(ok):
                m = lab == i
                yield m, None, 1.0, kl == i
            return
        x0, y0, x1, y1 = mask_box(roi)
        for inst in self.segmenter.segment(query, (x0, y0, x1, y1)):
            m = inst.mask & roi
            if not m.any():
                continue
            trace.instances.append(m)
            inside = lookup(m, kp).astype(bool)
            n_u, n_m = int((inside & q_unm).sum()), int((inside & q_matched).sum())
            if n_u >= 1 and n_u - n_m >= margin:
                yield m, inst.label, inst.score, inside

    def _cluster_regions(self, pts: np.ndarray, matched_pts: np.ndarray | None, kind: RegionKind,
                         eps_cap: float | None, trace: Trace, size: tuple[int, int],
                         ref_kp: np.ndarray, given_eps: float | None = None) -> list[Region]:
        """The paper's DBSCAN on leftover unmatched points; each cluster's box is its points' min/max.

        eps: the camera's calibrated one (``given_eps`` from the store, else ``conf["eps"]``), else the
        k-distance knee of the reference frame's keypoints (``EPS_FALLBACK_PX`` when it has none)."""
        from detector.calibrate import EPS_FALLBACK_PX, dbscan_eps

        c = self.conf
        if len(pts) < c["min_pts"]:
            return []
        if given_eps is not None:
            eps = float(given_eps)
        elif c["eps"] is not None:
            eps = float(c["eps"])
        else:
            eps = trace.eps if trace.eps is not None else dbscan_eps(ref_kp, k=c["min_pts"], fallback=EPS_FALLBACK_PX)
        if eps_cap is not None:
            eps = min(eps, eps_cap)
        trace.eps = eps
        labels = dbscan(pts, eps, c["min_pts"])
        out = []
        w, h = size
        for k in sorted(set(labels) - {-1}):
            p = pts[labels == k]
            x0, y0 = np.floor(p.min(0)).astype(int)
            x1, y1 = np.ceil(p.max(0)).astype(int) + 1
            box = (max(0, int(x0)), max(0, int(y0)), min(w, int(x1)), min(h, int(y1)))
            n_m = 0
            if matched_pts is not None and len(matched_pts):
                n_m = _count_in_box(matched_pts, box)
            hull = cv2.convexHull(p.astype(np.float32)).reshape(-1, 2) if len(p) >= 3 else p
            score = float(len(p) / (len(p) + n_m))
            out.append(Region(kind=kind, source="cluster", bbox=box, score=score,
                              polygon=[(int(x), int(y)) for x, y in hull], n_matched=n_m, n_unmatched=len(p)))
        return out

    def _change(self, ref: np.ndarray, query: np.ndarray, hmat: np.ndarray, overlap: np.ndarray
                ) -> tuple[np.ndarray, dict[str, Any]]:
        """The change map at full resolution and the working-scale pieces the region step needs."""
        p = self.conf["photometric"]
        s = float(p["scale"])
        qh, qw = query.shape[:2]
        ws, hs = max(8, round(qw * s)), max(8, round(qh * s))
        sm = np.diag([ws / qw, hs / qh, 1.0])
        hs_mat = sm @ hmat @ np.linalg.inv(sm)
        q_small = cv2.resize(query, (ws, hs), interpolation=cv2.INTER_AREA)
        r_small = cv2.resize(ref, (ws, hs), interpolation=cv2.INTER_AREA)
        warped = cv2.warpPerspective(r_small, hs_mat, (ws, hs), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REFLECT)
        inside = cv2.warpPerspective(np.ones((hs, ws), np.uint8), hs_mat, (ws, hs), flags=cv2.INTER_NEAREST)
        ov_small = cv2.resize(overlap.astype(np.uint8), (ws, hs), interpolation=cv2.INTER_NEAREST)
        valid = cv2.erode(inside & ov_small, np.ones((p["window"], p["window"]), np.uint8)) > 0
        corrected = colour_corrected(warped, q_small, valid) if p["chroma"] > 0 else None
        ch = change_map(q_small, warped, valid, p, ref_corrected=corrected)
        full = cv2.resize(ch, (qw, qh), interpolation=cv2.INTER_LINEAR)
        lab_q, lab_r = (cv2.cvtColor(x, cv2.COLOR_BGR2LAB) for x in (q_small, warped))
        return full, {"change": ch, "valid": valid, "scale": (ws / qw, hs / qh), "q": q_small, "r": warped,
                      "r_corrected": corrected, "lab_q": lab_q, "lab_r": lab_r}

    def _verified(self, comp: np.ndarray, small: dict[str, Any]) -> float:
        """Mean change inside ``comp`` when the reference may shift by ±``verify_search`` px per pixel:
        edges displaced by parallax (furniture that one homography cannot register) or by repetitive
        texture find their match nearby and fade; a real object does not."""
        p = self.conf["photometric"]
        m = int(p["verify_search"]) + p["window"]
        x0, y0, x1, y1 = mask_box(comp)
        h, w = comp.shape
        ys, xs = slice(max(0, y0 - m), min(h, y1 + m)), slice(max(0, x0 - m), min(w, x1 + m))
        rc = small["r_corrected"]
        ch = change_map(small["q"][ys, xs], small["r"][ys, xs], small["valid"][ys, xs], p,
                        search=int(p["verify_search"]), ref_corrected=None if rc is None else rc[ys, xs])
        score = float(ch[comp[ys, xs]].mean())
        shift = self._local_shift((x0, y0, x1, y1), small)
        if shift is not None and score >= p["verify"]:
            # a nearby surface that moved consistently (parallax): compare against the reference moved so
            m = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
            r2 = cv2.warpAffine(small["r"], m, (w, h), borderMode=cv2.BORDER_REFLECT)
            rc2 = None if rc is None else cv2.warpAffine(rc, m, (w, h), borderMode=cv2.BORDER_REFLECT)
            ch2 = change_map(small["q"][ys, xs], r2[ys, xs], small["valid"][ys, xs], p,
                             search=int(p["verify_search"]), ref_corrected=None if rc2 is None else rc2[ys, xs])
            score = min(score, float(ch2[comp[ys, xs]].mean()))
        return score

    def _local_shift(self, box: tuple[int, int, int, int], small: dict[str, Any]) -> tuple[float, float] | None:
        """The consistent displacement (working-scale px) of the mutual matches around ``box`` that H does
        not explain — a surface nearer or farther than the plane H registered — or None."""
        pts, res = small.get("cand_q"), small.get("cand_res")
        if pts is None or len(pts) == 0:
            return None
        sx, sy = small["scale"]
        x0, y0, x1, y1 = box
        mx, my = 0.5 * (x1 - x0) + 4, 0.5 * (y1 - y0) + 4
        px, py = pts[:, 0] * sx, pts[:, 1] * sy
        near = (px >= x0 - mx) & (px < x1 + mx) & (py >= y0 - my) & (py < y1 + my)
        r = res[near]
        n = np.linalg.norm(r, axis=1)
        r = r[(n >= self.conf["ransac_px"]) & (n < 60)]
        if len(r) < 5:
            return None
        med = np.median(r, axis=0)
        agree = np.linalg.norm(r - med, axis=1) < self.conf["ransac_px"]
        if agree.sum() < 5 or agree.mean() < 0.5:
            return None
        return float(med[0] * sx), float(med[1] * sy)

    def _change_regions(self, small: dict[str, Any], change_full: np.ndarray, unm: np.ndarray,
                        matched: np.ndarray, r_unm: np.ndarray, overlap: np.ndarray, taken: list[Region],
                        eps_cap: float | None, query: np.ndarray, ref: np.ndarray, hmat: np.ndarray
                        ) -> list[Region]:
        """The homography method's regions (the first default): connected components of the change map.

        The change map is the query against the reference warped by one homography; a component needs
        ``min_points`` unmatched keypoints (so regions are object-sized), must stay changed when the
        reference may shift ±``verify_search`` px (parallax, repeated texture), is split into DBSCAN
        clusters of its points when larger than ``max_region_frac`` of the overlap, is ``missing`` when its
        reference side stands out from its surroundings (colour histograms) and the query side does not,
        and may hold a second, nested object (``_nested``). Full-height slivers (``max_sliver``) are
        dropped. A component joined by necks is split into its parts first (``split_at_necks``). What was
        measured for each rule is in BENCHMARKS.md ("The homography method")."""
        c = self.conf
        p = c["photometric"]
        ch = small["change"]
        sx, sy = small["scale"]
        binary = (ch > p["threshold"]).astype(np.uint8)
        binary = cv2.morphologyEx(binary, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        k = int(p["close"])
        if k > 1:  # bridge the gaps of one object's change (flat interiors change only along edges)
            binary = cv2.morphologyEx(binary, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        n, lab, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
        if n <= 1:
            return []
        # fill holes: a flat object on a flat background changes only along its outline
        filled = np.zeros_like(lab)
        for i in range(1, n):
            if stats[i, cv2.CC_STAT_AREA] * (1 / (sx * sy)) < p["min_area"]:
                continue
            x, y, w, h = stats[i, :4]
            sub = (lab[y:y + h, x:x + w] == i).astype(np.uint8)
            cs, _ = cv2.findContours(sub, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            solid = np.zeros_like(sub)
            cv2.drawContours(solid, cs, -1, 1, -1)
            region = filled[y:y + h, x:x + w]
            region[(solid > 0) & (region == 0)] = i
        if p["neck"] > 0:  # touching objects: one component per part (``split_at_necks``)
            relabel = np.zeros_like(filled)
            n_new = 1
            for i in range(1, n):
                x, y, w, h = stats[i, :4]
                sub = filled[y:y + h, x:x + w] == i
                if not sub.any():
                    continue
                for part in split_at_necks(sub, float(p["neck"]), solid=float(p["neck_solid"])):
                    relabel[y:y + h, x:x + w][part] = n_new
                    n_new += 1
            filled, n = relabel, n_new
        scale_pts = np.array([sx, sy], np.float32)

        def count(pts: np.ndarray) -> np.ndarray:
            return np.bincount(lookup(filled, pts * scale_pts).astype(np.int64), minlength=n)

        cu, cm, cr = count(unm), count(matched), count(r_unm)
        ov_area = max(1.0, float(overlap.sum()) * sx * sy)
        out: list[Region] = []
        taken_boxes = [r.bbox for r in taken]
        for i in range(1, n):
            comp = filled == i
            area = int(comp.sum())
            if area == 0:
                continue
            n_u, n_m, n_r = int(cu[i]), int(cm[i]), int(cr[i])
            if max(n_u, n_r) < p["min_points"] or max(n_u, n_r) - n_m < c["margin"]:
                continue
            if area > c["max_region_frac"] * ov_area:
                out += self._split(comp, ch, unm, r_unm, scale_pts, eps_cap, matched)
                continue
            box = scaled_box(comp, sx, sy, query.shape)
            if taken_boxes and box_iou([box], taken_boxes).max() > 0.5:
                continue  # already reported as a segment
            bh, bw = box[3] - box[1], box[2] - box[0]
            if p["max_sliver"] and bh >= 0.9 * query.shape[0] and bh >= p["max_sliver"] * bw:
                continue  # a full-height sliver: a wall corner or door frame seen with parallax
            if p["verify_search"] > p["search"] and self._verified(comp, small) < p["verify"]:
                continue  # parallax or repetitive texture, not an object
            kind = self._added_or_missing(comp, small, n_u, n_r)
            score = float(np.clip(ch[comp].mean(), 0, 1))  # mean change inside the region
            out.append(Region(kind=kind, source="change", bbox=box, score=score, polygon=mask_polygon(comp, sx),
                              n_matched=n_m, n_unmatched=n_u if kind == "added" else n_r))
            if p["nested"]:
                out += self._nested(comp, box, kind, small, unm, r_unm, scale_pts, query.shape)
        return out

    def _added_or_missing(self, comp: np.ndarray, small: dict[str, Any], n_u: int, n_r: int) -> RegionKind:
        """``added`` or ``missing``: the foreign thing is the side that differs from its surroundings.

        The ring around the change is background in both images. Added: the query's region has colours its
        ring lacks (the reference's region looks like its ring); removed: the other way round. Colour
        histograms (Lab, Bhattacharyya distance) of region vs ring, query side against reference side.
        """
        if not self.conf["missing"]:
            return "added"
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (15, 15))
        ring = (cv2.dilate(comp.astype(np.uint8), k) > 0) & ~comp & small["valid"]
        if ring.sum() < 20:
            return "added" if n_u >= n_r else "missing"

        def dist(img: np.ndarray) -> float:
            hists = []
            for m in (comp, ring):
                h = cv2.calcHist([img], [0, 1, 2], m.astype(np.uint8), [6, 6, 6], [0, 256, 0, 256, 0, 256])
                hists.append(h / max(1.0, float(h.sum())))
            return float(cv2.compareHist(hists[0], hists[1], cv2.HISTCMP_BHATTACHARYYA))

        dq, dr = dist(small["lab_q"]), dist(small["lab_r"])
        return "missing" if dr > dq else "added"

    def _foreign(self, comp: np.ndarray, lab: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Pixels of ``comp`` whose colour (``lab``, one side's Lab image) is rare in the ring around it
        (the background, the same in both images) and frequent inside: that side's foreign object(s)."""
        p = self.conf["photometric"]
        r = int(p["nested_ring"])
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        ring = (cv2.dilate(comp.astype(np.uint8), k) > 0) & ~comp & valid
        if ring.sum() < 20:
            return np.zeros_like(comp)
        x0, y0, x1, y1 = mask_box(cv2.dilate(comp.astype(np.uint8), k))
        sub, cm, rm = lab[y0:y1, x0:x1], comp[y0:y1, x0:x1], ring[y0:y1, x0:x1]
        idx = sub.astype(np.int32) >> 5  # 8 bins per Lab channel
        flat = (idx[:, :, 0] * 64 + idx[:, :, 1] * 8 + idx[:, :, 2]).ravel()
        hr = np.bincount(flat[rm.ravel()], minlength=512).astype(np.float32)
        hc = np.bincount(flat[cm.ravel()], minlength=512).astype(np.float32)
        hr = cv2.GaussianBlur(hr.reshape(8, 64), (3, 3), 0).ravel() / max(1.0, float(hr.sum()))
        hc = hc / max(1.0, float(hc.sum()))
        bp = (hc / (hr + 1e-3))[flat].reshape(cm.shape)  # how much likelier inside than around
        fg = ((bp > p["nested_ratio"]) & cm).astype(np.uint8)
        fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
        out = np.zeros_like(comp)
        out[y0:y1, x0:x1] = fg > 0
        return out

    def _nested(self, comp: np.ndarray, box: tuple[int, int, int, int], primary: str, small: dict[str, Any],
                unm: np.ndarray, r_unm: np.ndarray, scale_pts: np.ndarray, shape: tuple[int, ...]) -> list[Region]:
        """Objects inside one changed component besides the one its box describes: things added where a
        removed one stood, a removed thing behind an added one, two neighbours of different colours.
        Each side's foreign pixels (``_foreign``) split into blobs; a blob supported by an unmatched
        keypoint of its side whose box differs from the component's becomes a region of its own."""
        p = self.conf["photometric"]
        sx, sy = small["scale"]
        out: list[Region] = []
        boxes = [box]
        for kind, lab, pts in (("added", small["lab_q"], unm), ("missing", small["lab_r"], r_unm)):
            if kind == primary and not p["nested_same"]:
                continue
            fg = self._foreign(comp, lab, small["valid"]).astype(np.uint8)
            if kind == "missing" and p["nested_outside"] > 0:
                # a removed thing behind the new one shows where the new one is not; the background
                # the new object merely hides lies inside it
                own = self._foreign(comp, small["lab_q"], small["valid"])
            n, lab_fg, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
            if n <= 1:
                continue
            nu = np.bincount(lookup(lab_fg, pts * scale_pts).astype(np.int64), minlength=n)
            for i in range(1, n):
                area = stats[i, cv2.CC_STAT_AREA]
                if area / (sx * sy) < p["min_area"] or nu[i] < p["nested_min_points"]:
                    continue
                m = lab_fg == i
                if kind == "missing" and p["nested_outside"] > 0 and float((~own[m]).mean()) < p["nested_outside"]:
                    continue
                b = scaled_box(m, sx, sy, shape)
                if _area(b) < p["nested_min_frac"] * _area(box) or box_iou([b], boxes).max() > p["nested_iou"]:
                    continue
                boxes.append(b)
                out.append(Region(kind=kind, source="change", bbox=b,
                                  score=float(np.clip(small["change"][m].mean(), 0, 1)), polygon=mask_polygon(m, sx),
                                  n_matched=0, n_unmatched=int(nu[i])))
        return out

    def _split(self, comp: np.ndarray, ch: np.ndarray, unm: np.ndarray, r_unm: np.ndarray, scale_pts: np.ndarray,
               eps_cap: float | None, matched: np.ndarray) -> list[Region]:
        """An oversize changed component (failed registration): only its dense clusters of unmatched points."""
        c = self.conf
        p = c["photometric"]
        inside = lookup(comp, unm * scale_pts).astype(bool)
        pts = unm[inside]
        if len(pts) < c["min_pts"]:
            return []
        eps = eps_cap if eps_cap is not None else 30.0
        labels = dbscan(pts, eps, c["min_pts"])
        out = []
        h, w = ch.shape
        for k in sorted(set(labels) - {-1}):
            q = pts[labels == k]
            x0, y0 = np.floor(q.min(0) * scale_pts).astype(int)
            x1, y1 = np.ceil(q.max(0) * scale_pts).astype(int) + 1
            sub = ch[max(0, y0):min(h, y1), max(0, x0):min(w, x1)]
            if sub.size == 0 or float(sub.mean()) < p["verify"]:
                continue
            box = (int(q[:, 0].min()), int(q[:, 1].min()), int(np.ceil(q[:, 0].max())) + 1,
                   int(np.ceil(q[:, 1].max())) + 1)
            n_m = _count_in_box(matched, box)
            if len(q) - n_m < c["margin"]:
                continue
            hull = cv2.convexHull(q.astype(np.float32)).reshape(-1, 2)
            out.append(Region(kind="added", source="cluster", bbox=box, score=float(np.clip(sub.mean(), 0, 1)),
                              polygon=[(int(x), int(y)) for x, y in hull], n_matched=n_m, n_unmatched=len(q)))
        return out
