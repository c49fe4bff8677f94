"""From anomaly reports to incidents: where in the world a region is, and which incident it belongs to.

World position of a region (map frame, z up):
- **ground**: one view. The ray through the bbox *bottom centre* (where an object stands on the floor) is
  intersected with z = 0; a ray that never reaches the floor within ``max_range_m`` (pointing at or above
  the horizon, or far away) is clamped to ``max_range_m`` along its horizontal direction.
- **triangulated**: ≥ 2 sightings with enough baseline (camera centres ``min_baseline_m`` apart and rays
  ``min_angle_deg`` apart): the least-squares closest point of the rays through the bbox *centres*,
  kept only when it lies in front of every camera and the rays pass within ``merge_radius_m`` of it.
- **unlocated**: the report carried no camera pose or intrinsics (and the server could not derive them
  from the robot's poses and ``fleet.toml``); such sightings merge by robot, camera, kind and image
  overlap with recent sightings instead.

Merging: a sighting joins the nearest incident of the same kind (``added`` or ``missing``; how the detector
found it — its ``source`` — does not matter) whose position, or mean ground estimate, is within
``merge_radius_m`` (horizontal distance), whatever robot or camera saw it. Operator state is kept: a
dismissed incident seen again stays dismissed (it was a false alarm), with its last sighting updated.
"""

from __future__ import annotations

import json
import logging
import math
import time
from typing import Any

import numpy as np

from fleet import images
from fleet.geometry import CameraModel, Pose, box_iou
from fleet.report import Region

log = logging.getLogger(__name__)

default_conf: dict[str, Any] = {
    "merge_radius_m": 1.0,  # sightings of one kind closer than this (horizontal) are one incident
    "max_range_m": 15.0,  # ground-plane estimates are clamped to this distance from the camera
    "min_baseline_m": 0.3,  # triangulate only when camera centres are at least this far apart...
    "min_angle_deg": 3.0,  # ...and the rays differ by at least this angle
    "max_rays": 64,  # triangulate from at most this many most recent sightings
    "unlocated_window_s": 10.0,  # unlocated sightings merge with recent ones of the same robot/camera
    "unlocated_iou": 0.3,  # ...when their boxes overlap at least this much
    "keep_images": 12,  # crops + full frames kept per incident: first, best and the most recent ones
    "keep_sightings": 500,  # sighting rows kept per incident: first, best and the most recent ones
    "crop_px": 320,  # longest side of a thumbnail
    "crop_margin": 0.6,  # context around the box, as a fraction of its size
    "jpeg_quality": 85,
}


class ReportError(ValueError):
    """A report whose contents cannot be used (bad box, bad pose); the message says what is wrong."""


# ------------------------------------------------------------------------------------------ geometry
def pixel_ray(camera_pose: Pose, intrinsics: CameraModel, u: float, v: float) -> tuple[np.ndarray, np.ndarray]:
    """Origin and unit direction (map frame) of the ray through pixel (u, v)."""
    d_cam = intrinsics.ray(np.array([[u, v]]))[0]
    d = camera_pose.rotation.apply(d_cam)
    return camera_pose.t.copy(), d / np.linalg.norm(d)


def ground_point(origin: np.ndarray, direction: np.ndarray, max_range: float) -> tuple[np.ndarray, bool]:
    """Intersect a ray with z = 0; returns (point, clamped). Clamped points sit at ``max_range`` horizontally."""
    if direction[2] < -1e-9:
        t = -origin[2] / direction[2]
        if t > 0:
            p = origin + t * direction
            horiz = math.hypot(p[0] - origin[0], p[1] - origin[1])
            if horiz <= max_range:
                return np.array([p[0], p[1], 0.0]), False
    h = np.array([direction[0], direction[1], 0.0])
    n = np.linalg.norm(h)
    h = h / n if n > 1e-9 else np.zeros(3)
    return np.array([origin[0] + max_range * h[0], origin[1] + max_range * h[1], 0.0]), True


def triangulate(origins: np.ndarray, directions: np.ndarray, min_baseline: float, min_angle_deg: float,
                max_residual: float) -> np.ndarray | None:
    """Least-squares closest point of rays (N×3 origins, N×3 unit directions), or None when ill-posed.

    Minimises Σ‖(I − d dᵀ)(p − o)‖²; refused when the baseline or the ray angles are too small (the point
    would slide along the rays), when the point is behind a camera, or when a ray misses it by more than
    ``max_residual``.
    """
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    if len(o) < 2:
        return None
    baseline = float(np.sqrt(((o[:, None, :] - o[None, :, :]) ** 2).sum(-1)).max())
    cosmin = float(np.min(np.clip(d @ d.T, -1.0, 1.0)))
    if baseline < min_baseline or math.degrees(math.acos(cosmin)) < min_angle_deg:
        return None
    eye = np.eye(3)
    proj = eye[None] - d[:, :, None] * d[:, None, :]  # N×3×3
    a = proj.sum(0)
    b = np.einsum("nij,nj->i", proj, o)
    if np.linalg.cond(a) > 1e6:
        return None
    p = np.linalg.solve(a, b)
    depth = np.einsum("ni,ni->n", p[None] - o, d)
    if np.any(depth <= 0):
        return None
    resid = np.linalg.norm(np.einsum("nij,nj->ni", proj, p[None] - o), axis=1)
    if float(resid.max()) > max_residual:
        return None
    return p


def check_region(region: Region, size: tuple[int, int]) -> None:
    x0, y0, x1, y1 = region.bbox
    if not (x1 > x0 and y1 > y0):
        raise ReportError(f"region bbox {region.bbox} is empty (expected x0 < x1, y0 < y1)")
    w, h = size
    if w > 0 and h > 0 and (x1 <= 0 or y1 <= 0 or x0 >= w or y0 >= h):
        raise ReportError(f"region bbox {region.bbox} lies outside the {w}×{h} image")
    if not (math.isfinite(region.score)):
        raise ReportError(f"region score {region.score!r} is not a finite number")


def check_pose(pose: Pose) -> None:
    v = [*pose.position, *pose.orientation]
    if not all(math.isfinite(x) for x in v):
        raise ReportError(f"camera_pose {pose} has a non-finite value")
    if math.sqrt(sum(q * q for q in pose.orientation)) < 1e-6:
        raise ReportError(f"camera_pose {pose} has a zero quaternion")


# ------------------------------------------------------------------------------------------ thumbnails
def _decode(jpeg: bytes, size: tuple[int, int] = (0, 0)) -> np.ndarray | None:
    """The report's JPEG, decoded only when its header says JPEG of ``size`` (if known) under the pixel cap.

    Raises ``images.ImageError`` (``ImageRejected`` for a bomb or a mislabelled image); None when empty.
    """
    return images.decode(jpeg, "jpeg", *size) if jpeg else None


def crop_pair(query: np.ndarray | None, reference: np.ndarray | None, region: Region, size: tuple[int, int],
              conf: dict[str, Any]) -> tuple[bytes | None, bytes | None]:
    """Before/after thumbnails: the query crop with the region outlined, the same window of the reference.

    The box is in query pixels; the reference window is the same box scaled to the reference's size (the
    report carries no registration, and the reference was chosen by pose to look the same way).
    """
    import cv2

    def window(img: np.ndarray, sx: float, sy: float) -> tuple[int, int, int, int, float, float]:
        x0, y0, x1, y1 = (region.bbox[0] * sx, region.bbox[1] * sy, region.bbox[2] * sx, region.bbox[3] * sy)
        bw, bh = x1 - x0, y1 - y0
        m = conf["crop_margin"]
        side = max(bw, bh) * (1 + 2 * m)
        side = max(side, 96.0)
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        h, w = img.shape[:2]
        wx0, wy0 = int(max(0, cx - side / 2)), int(max(0, cy - side / 2))
        wx1, wy1 = int(min(w, cx + side / 2)), int(min(h, cy + side / 2))
        return wx0, wy0, max(wx1, wx0 + 1), max(wy1, wy0 + 1), sx, sy

    def render(img: np.ndarray, sx: float, sy: float, colour: tuple[int, int, int], dashed: bool) -> bytes:
        wx0, wy0, wx1, wy1, sx, sy = window(img, sx, sy)
        crop = np.ascontiguousarray(img[wy0:wy1, wx0:wx1])
        scale = conf["crop_px"] / max(crop.shape[:2])
        if scale < 1.0:
            crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        else:
            scale = 1.0
        thick = 2
        if region.polygon and not dashed:
            pts = np.array([[(x * sx - wx0) * scale, (y * sy - wy0) * scale] for x, y in region.polygon], np.int32)
            cv2.polylines(crop, [pts], True, colour, thick, cv2.LINE_AA)
        p0 = (int((region.bbox[0] * sx - wx0) * scale), int((region.bbox[1] * sy - wy0) * scale))
        p1 = (int((region.bbox[2] * sx - wx0) * scale) - 1, int((region.bbox[3] * sy - wy0) * scale) - 1)
        if dashed:
            _dashed_rect(crop, p0, p1, colour, thick)
        elif not region.polygon:
            cv2.rectangle(crop, p0, p1, colour, thick, cv2.LINE_AA)
        try:
            return images.encode(crop, "jpeg", jpeg_quality=int(conf["jpeg_quality"]))
        except images.ImageError:
            return b""

    w, h = size
    q = r = None
    if query is not None:
        qh, qw = query.shape[:2]
        q = render(query, qw / w if w else 1.0, qh / h if h else 1.0, (40, 40, 255), False)
    if reference is not None:
        rh, rw = reference.shape[:2]
        r = render(reference, rw / w if w else 1.0, rh / h if h else 1.0, (255, 220, 60), True)
    return q or None, r or None


def _dashed_rect(img: np.ndarray, p0: tuple[int, int], p1: tuple[int, int], colour: tuple[int, int, int],
                 thick: int, dash: int = 8) -> None:
    import cv2

    (x0, y0), (x1, y1) = p0, p1
    for a, b, horizontal, fixed in ((x0, x1, True, y0), (x0, x1, True, y1), (y0, y1, False, x0),
                                    (y0, y1, False, x1)):
        for s in range(a, b, 2 * dash):
            e = min(s + dash, b)
            if horizontal:
                cv2.line(img, (s, fixed), (e, fixed), colour, thick)
            else:
                cv2.line(img, (fixed, s), (fixed, e), colour, thick)


# ------------------------------------------------------------------------------------------ merging
class IncidentBuilder:
    """Turns the regions of one ``AnomalyReport`` into sightings merged into incidents (one DB writer)."""

    def __init__(self, db, conf: dict[str, Any]):
        self.db = db
        self.conf = conf
        self.rejected_images = 0  # report images refused (header over the cap, wrong size, not JPEG, corrupt)

    def add_report(self, msg, received_at: float | None = None) -> list[dict[str, Any]]:
        """Store the report's regions; returns ``[{"incident": ..., "sighting": ...}]`` for the live feed.

        Raises ``ReportError`` for contents that cannot be used (nothing is stored then).
        """
        rep = msg.report
        received_at = time.time() if received_at is None else received_at
        size = tuple(rep.image_size) if rep.image_size and rep.image_size[0] > 0 else (
            (msg.intrinsics.width, msg.intrinsics.height) if msg.intrinsics else (0, 0))
        for r in rep.regions:
            check_region(r, size)
        located = msg.camera_pose is not None and msg.intrinsics is not None
        if msg.camera_pose is not None:
            check_pose(msg.camera_pose)
        if msg.intrinsics is not None and not (msg.intrinsics.fx > 0 and msg.intrinsics.fy > 0):
            raise ReportError(f"intrinsics {msg.intrinsics} have a non-positive focal length")

        qimg = rimg = None
        for name in ("query_jpeg", "reference_jpeg"):
            try:  # header first: a bomb costs microseconds, and only real JPEGs are ever stored or served
                img = _decode(getattr(msg, name), size)
            except images.ImageError as e:
                self.rejected_images += 1
                log.warning("%s/%s seq %d: %s refused (%s); storing the sighting without it",
                            msg.robot_id, msg.camera, msg.seq, name, e)
                img = None
            if name == "query_jpeg":
                qimg = img
            else:
                rimg = img
        if size == (0, 0) and qimg is not None:
            size = (qimg.shape[1], qimg.shape[0])
        crops = [crop_pair(qimg, rimg, r, size, self.conf) for r in rep.regions]
        regions_json = [{"kind": r.kind, "source": r.source, "bbox": list(r.bbox), "score": r.score,
                         "label": r.label, "polygon": [list(p) for p in r.polygon]} for r in rep.regions]

        events = []
        with self.db.transaction():
            frame_id = None
            if qimg is not None:
                frame_id = self.db.insert_frame(msg.robot_id, msg.camera, msg.stamp, msg.seq, size, regions_json,
                                                msg.query_jpeg, msg.reference_jpeg if rimg is not None else b"")
            for region, (qcrop, rcrop) in zip(rep.regions, crops, strict=True):
                s = self._sighting(msg, region, size, located, received_at)
                s.update(frame_id=frame_id, query_crop=qcrop, reference_crop=rcrop)
                inc_id = self._merge(s)
                events.append({"incident_id": inc_id, "sighting": {
                    "id": s["id"], "robot_id": msg.robot_id, "camera": msg.camera, "seq": msg.seq,
                    "stamp": msg.stamp, "kind": region.kind, "source": region.source}})
        for e in events:
            e["incident"] = self.db.incident(e.pop("incident_id"))
        return events

    def _sighting(self, msg, region: Region, size: tuple[int, int], located: bool, received_at: float) -> dict:
        x0, y0, x1, y1 = region.bbox
        s: dict[str, Any] = {
            "robot_id": msg.robot_id, "camera": msg.camera, "detector_id": msg.detector_id, "seq": msg.seq,
            "stamp": msg.stamp, "kind": region.kind, "source": region.source, "label": region.label,
            "score": float(region.score),
            "bbox": list(region.bbox), "polygon": region.polygon, "area": float((x1 - x0) * (y1 - y0)),
            "image_w": size[0], "image_h": size[1], "reference_id": msg.reference_id,
            "latency_ms": msg.latency_ms, "received_at": received_at,
        }
        if located:
            o, d = pixel_ray(msg.camera_pose, msg.intrinsics, (x0 + x1) / 2, (y0 + y1) / 2)
            ob, db = pixel_ray(msg.camera_pose, msg.intrinsics, (x0 + x1) / 2, y1)
            g, clamped = ground_point(ob, db, self.conf["max_range_m"])
            s.update(ox=o[0], oy=o[1], oz=o[2], dx=d[0], dy=d[1], dz=d[2], gx=float(g[0]), gy=float(g[1]),
                     ground_clamped=int(clamped))
        return s

    def _merge(self, s: dict[str, Any]) -> int:
        db, conf = self.db, self.conf
        kind = s["kind"]
        inc = self._find(s, kind)
        if inc is None:
            located = s.get("gx") is not None
            inc = {"id": db.insert_incident({
                "kind": kind, "label": s["label"], "stamp": s["stamp"], "seen": s["received_at"],
                "method": "ground" if located else "unlocated",
                "x": s.get("gx"), "y": s.get("gy"), "z": 0.0 if located else None,
                "gx": s.get("gx"), "gy": s.get("gy")}),
                "n_ground": 0, "gx": s.get("gx"), "gy": s.get("gy"), "best_sighting_id": None, "best_score": None,
                "best_area": None,
                "first_stamp": s["stamp"], "last_stamp": s["stamp"], "n_sightings": 0, "label": s["label"],
                "robots": "[]", "cameras": "[]", "sources": "[]", "method": "ground" if located else "unlocated"}
        s["incident_id"] = inc["id"]
        sid = db.insert_sighting(s)
        s["id"] = sid
        fields: dict[str, Any] = {
            "n_sightings": inc["n_sightings"] + 1,
            "first_stamp": min(inc["first_stamp"], s["stamp"]),
            "last_stamp": max(inc["last_stamp"], s["stamp"]),
            "last_seen": s["received_at"],
            "robots": set(json.loads(inc["robots"])) | {s["robot_id"]},
            "cameras": set(json.loads(inc["cameras"])) | {f"{s['robot_id']}/{s['camera']}"},
            "sources": set(json.loads(inc["sources"])) | {s["source"]},
            "label": inc["label"] or s["label"],
        }
        better = inc["best_score"] is None or s["score"] > inc["best_score"] + 1e-9 or (
            abs(s["score"] - inc["best_score"]) <= 1e-9 and s["area"] > (inc["best_area"] or 0))
        if better:
            fields.update(best_sighting_id=sid, best_score=s["score"], best_area=s["area"])
        if s.get("gx") is not None:
            n = inc["n_ground"] or 0
            gx = ((inc["gx"] or 0.0) * n + s["gx"]) / (n + 1)
            gy = ((inc["gy"] or 0.0) * n + s["gy"]) / (n + 1)
            fields.update(gx=gx, gy=gy, n_ground=n + 1)
            rays = db.query(
                "SELECT ox, oy, oz, dx, dy, dz FROM sightings WHERE incident_id=? AND ox IS NOT NULL"
                " ORDER BY id DESC LIMIT ?", (inc["id"], int(conf["max_rays"])))
            arr = np.asarray(rays, dtype=np.float64)
            p = triangulate(arr[:, :3], arr[:, 3:], conf["min_baseline_m"], conf["min_angle_deg"],
                            conf["merge_radius_m"]) if len(arr) >= 2 else None
            if p is not None:
                fields.update(x=float(p[0]), y=float(p[1]), z=float(p[2]), method="triangulated")
            else:
                fields.update(x=gx, y=gy, z=0.0, method="ground")
        db.update_incident(inc["id"], fields)
        self._prune(inc, sid, fields)
        return inc["id"]

    def _prune(self, inc: dict[str, Any], sid: int, fields: dict[str, Any]) -> None:
        """Keep images of the first, the best and the latest ``keep_images - 2`` sightings of an incident
        (and rows of the first, the best and the latest ``keep_sightings - 2``).

        Each new sighting pushes exactly one out of the latest window (and may replace the best), so only
        those need pruning: constant work per report, however long the incident lives.
        """
        db, keep_n = self.db, max(3, int(self.conf["keep_images"]))
        out = db.query("SELECT id FROM sightings WHERE incident_id=? ORDER BY id DESC LIMIT 1 OFFSET ?",
                       (inc["id"], keep_n - 2))
        drop = {out[0][0]} if out else set()
        if "best_sighting_id" in fields and inc.get("best_sighting_id") is not None:
            drop.add(inc["best_sighting_id"])  # the former best, unless still in the window
            window = {r[0] for r in db.query(
                "SELECT id FROM sightings WHERE incident_id=? ORDER BY id DESC LIMIT ?", (inc["id"], keep_n - 2))}
            drop -= window
        first = db.query("SELECT MIN(id) FROM sightings WHERE incident_id=?", (inc["id"],))[0][0]
        best = fields.get("best_sighting_id", inc.get("best_sighting_id"))
        db.prune_images(inc["id"], drop - {first, best, sid})
        # the sighting rows themselves: the same rule with a longer window
        keep_rows = max(keep_n, int(self.conf["keep_sightings"]))
        out = db.query("SELECT id FROM sightings WHERE incident_id=? ORDER BY id DESC LIMIT 1 OFFSET ?",
                       (inc["id"], keep_rows - 2))
        gone = {out[0][0]} if out else set()
        if out and "best_sighting_id" in fields and inc.get("best_sighting_id") is not None \
                and inc["best_sighting_id"] <= out[0][0]:
            gone.add(inc["best_sighting_id"])  # the former best, outside the window
        db.delete_sightings(inc["id"], gone - {first, best, sid})

    def _find(self, s: dict[str, Any], kind: str) -> dict[str, Any] | None:
        db, conf = self.db, self.conf
        cols = ("id", "x", "y", "gx", "gy", "n_ground", "best_sighting_id", "best_score", "best_area", "first_stamp",
                "last_stamp",
                "n_sightings", "label", "robots", "cameras", "sources", "method")
        sel = f"SELECT {', '.join(cols)} FROM incidents"
        if s.get("gx") is not None:
            r = float(conf["merge_radius_m"])
            gx, gy = s["gx"], s["gy"]
            rows = db.query(
                f"{sel} WHERE kind=? AND ((gx BETWEEN ? AND ? AND gy BETWEEN ? AND ?)"
                " OR (x BETWEEN ? AND ? AND y BETWEEN ? AND ?))",
                (kind, gx - r, gx + r, gy - r, gy + r, gx - r, gx + r, gy - r, gy + r))
            best, best_d = None, math.inf
            for row in rows:
                d = dict(zip(cols, row, strict=True))
                dist = min(math.hypot(d[a] - gx, d[b] - gy) for a, b in (("gx", "gy"), ("x", "y"))
                           if d[a] is not None)
                if dist <= r and dist < best_d:
                    best, best_d = d, dist
            return best
        # unlocated: same robot + camera + kind, recent, overlapping box
        rows = db.query(
            "SELECT s.incident_id, s.bbox FROM sightings s JOIN incidents i ON i.id = s.incident_id"
            " WHERE s.robot_id=? AND s.camera=? AND s.stamp>=? AND i.kind=? AND i.method='unlocated'"
            " ORDER BY s.id DESC LIMIT 50",
            (s["robot_id"], s["camera"], s["stamp"] - conf["unlocated_window_s"], kind))
        if not rows:
            return None
        overlap = box_iou([json.loads(bbox) for _, bbox in rows], [s["bbox"]])[:, 0]
        for (inc_id, _), o in zip(rows, overlap, strict=True):  # newest first
            if o >= conf["unlocated_iou"]:
                row = db.query(f"{sel} WHERE id=?", (inc_id,))[0]
                return dict(zip(cols, row, strict=True))
        return None
