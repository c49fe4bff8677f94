"""Synthetic anomaly reports with known ground truth, for the monitor's tests, benchmark and a quick demo.

Objects are boxes standing on the floor at known map positions; a robot's camera (pinhole, extrinsics as
in ``fleet.toml``) sees them from its base pose, and each visible object becomes a ``Region`` whose bbox is
the projection of its eight corners. Images are a fixed textured background; an ``added`` box is drawn in
the query, a ``missing`` one in the reference. Nothing here is used by the monitor itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fleet import images
from fleet.geometry import CameraModel, Pose
from fleet.messages import AnomalyReport
from fleet.report import Region, RegionKind, RegionSource, Report

INTRINSICS = CameraModel(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0)
# base → camera: 0.2 m ahead, 1.2 m up, looking along base +x (as the demo fleet.toml)
EXTRINSICS = Pose((0.2, 0.0, 1.2), (-0.5, 0.5, -0.5, 0.5))


@dataclass(frozen=True)
class Box:
    """An object on the floor: centre (x, y) in the map, footprint side and height in metres."""

    x: float
    y: float
    size: float = 0.4
    height: float = 0.5
    kind: RegionKind = "added"
    source: RegionSource = "segment"  # how the detector would have found it
    label: str | None = None

    def corners(self) -> np.ndarray:
        h = self.size / 2
        return np.array([[self.x + dx, self.y + dy, z] for dx in (-h, h) for dy in (-h, h) for z in (0.0, self.height)])


def base_pose(x: float, y: float, yaw: float) -> Pose:
    return Pose.from_rt(Rotation.from_euler("z", yaw), (x, y, 0.0))


def camera_pose(base: Pose, extrinsics: Pose = EXTRINSICS) -> Pose:
    return base.compose(extrinsics)


def project_box(box: Box, cam: Pose,
                k: CameraModel = INTRINSICS) -> tuple[tuple[int, int, int, int], np.ndarray] | None:
    """The box's image bbox (x0, y0, x1, y1 exclusive) and projected corners, or None when not fully visible."""
    pts = cam.inverse().matrix() @ np.c_[box.corners(), np.ones(8)].T
    pc = pts[:3].T
    if np.any(pc[:, 2] < 0.3):
        return None
    uv = k.project(pc)
    x0, y0 = np.floor(uv.min(0)).astype(int)
    x1, y1 = np.ceil(uv.max(0)).astype(int) + 1
    if x0 < 0 or y0 < 0 or x1 > k.width or y1 > k.height or x1 - x0 < 4 or y1 - y0 < 4:
        return None
    return (int(x0), int(y0), int(x1), int(y1)), uv


_BACKGROUND: dict[tuple[int, int], np.ndarray] = {}


def background(k: CameraModel = INTRINSICS) -> np.ndarray:
    """A fixed textured image (cached per size: the same for every frame)."""
    key = (k.width, k.height)
    if key not in _BACKGROUND:
        import cv2

        rng = np.random.default_rng(7)
        grey = rng.integers(60, 190, size=(k.height // 12, k.width // 12, 1)).astype(np.float32)
        small = np.clip(grey * np.array([[[0.95, 1.0, 1.05]]]), 0, 255).astype(np.uint8)
        img = cv2.resize(small, (k.width, k.height), interpolation=cv2.INTER_CUBIC)
        img = cv2.GaussianBlur(img, (0, 0), 3)
        for y in range(0, k.height, 40):
            cv2.line(img, (0, y), (k.width, y), (90, 90, 90), 1)
        _BACKGROUND[key] = img
    return _BACKGROUND[key].copy()


def jpeg(img: np.ndarray, quality: int = 85) -> bytes:
    return images.encode(img, "jpeg", jpeg_quality=quality)


def make_report(robot_id: str, camera: str, seq: int, stamp: float, base: Pose, boxes: list[Box],
                images: bool = True, k: CameraModel = INTRINSICS, extrinsics: Pose = EXTRINSICS,
                located: bool = True, score: float = 0.8) -> AnomalyReport:
    """The report a detector would publish for this frame (regions = the visible boxes)."""
    import cv2

    cam = camera_pose(base, extrinsics)
    regions, polys, missing = [], [], []
    for b in boxes:
        pr = project_box(b, cam, k)
        if pr is None:
            continue
        bbox, uv = pr
        hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2)
        poly = [(int(round(x)), int(round(y))) for x, y in hull]
        area = (bbox[2] - bbox[0]) * (bbox[3] - bbox[1])
        regions.append(Region(kind=b.kind, source=b.source, bbox=bbox, score=round(min(0.99, score + area / 4e5), 4),
                              polygon=poly, label=b.label, n_unmatched=12))
        polys.append(np.array(poly, np.int32))
        missing.append(b.kind == "missing")
    q = r = b""
    if images and regions:
        ref = background(k)
        qimg = ref.copy()
        for i, (p, gone) in enumerate(zip(polys, missing, strict=True)):
            # an added box is drawn in the query; a missing one stood there in the reference
            cv2.fillPoly(ref if gone else qimg, [p], (30 + 40 * (i % 5), 60, 220 - 30 * (i % 5)))
        q, r = jpeg(qimg), jpeg(ref)
    rep = Report(status="ok", regions=regions, delta=0.6, backend="synthetic", image_size=(k.width, k.height))
    return AnomalyReport(robot_id=robot_id, camera=camera, stamp=stamp, seq=seq, detector_id="synthetic",
                         report=rep, camera_pose=cam if located else None, intrinsics=k if located else None,
                         reference_id=f"kf-{seq}", query_jpeg=q, reference_jpeg=r, latency_ms=50.0)


def orbit(cx: float, cy: float, radius: float, t: float, period: float = 60.0, phase: float = 0.0) -> Pose:
    """A base pose circling (cx, cy), looking at the centre (so objects near it stay in view)."""
    a = phase + 2 * math.pi * t / period
    x, y = cx + radius * math.cos(a), cy + radius * math.sin(a)
    return base_pose(x, y, math.atan2(cy - y, cx - x))
