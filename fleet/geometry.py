"""Poses, frames and the one set of conventions every component uses.

Conventions (written once, imported everywhere):
- Map frame: right-handed, z up, metres (as lidar odometry reports it).
- Robot base frame: x forward, y left, z up (ROS REP-103).
- Camera frame: OpenCV optical frame, x right, y down, z forward.
- A ``Pose`` maps points from its child frame into its parent frame: ``p_parent = R @ p_child + t``.
- Quaternions are ``(qx, qy, qz, qw)``, as in the TUM trajectory format.
- Image boxes are ``(x0, y0, x1, y1)`` in pixels, ``x1``/``y1`` exclusive; ``box_iou`` is the one IoU.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterable, Sequence
from operator import attrgetter
from pathlib import Path

import msgspec
import numpy as np
from scipy.spatial.transform import Rotation


class Pose(msgspec.Struct, frozen=True):
    """A rigid transform child→parent: position (x, y, z) and quaternion (qx, qy, qz, qw)."""

    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    @property
    def rotation(self) -> Rotation:
        return Rotation.from_quat(self.orientation)

    @property
    def t(self) -> np.ndarray:
        return np.asarray(self.position, dtype=np.float64)

    def matrix(self) -> np.ndarray:
        """4×4 homogeneous matrix child→parent."""
        m = np.eye(4)
        m[:3, :3] = self.rotation.as_matrix()
        m[:3, 3] = self.t
        return m

    @classmethod
    def from_matrix(cls, m: np.ndarray) -> Pose:
        q = Rotation.from_matrix(np.asarray(m)[:3, :3]).as_quat()
        return cls(tuple(float(v) for v in np.asarray(m)[:3, 3]), tuple(float(v) for v in q))

    @classmethod
    def from_rt(cls, rotation: Rotation, t: Sequence[float]) -> Pose:
        return cls(tuple(float(v) for v in t), tuple(float(v) for v in rotation.as_quat()))

    def compose(self, other: Pose) -> Pose:
        """``self ∘ other``: ``other`` expressed in ``self``'s child frame, result in ``self``'s parent."""
        return Pose.from_matrix(self.matrix() @ other.matrix())

    def inverse(self) -> Pose:
        return Pose.from_matrix(np.linalg.inv(self.matrix()))

    def forward_axis(self) -> np.ndarray:
        """The camera's optical axis (+z of the child frame) in the parent frame."""
        return self.rotation.apply([0.0, 0.0, 1.0])


class StampedPose(msgspec.Struct, frozen=True):
    """A pose with its timestamp in seconds."""

    stamp: float
    pose: Pose


def angle_between(a: Pose, b: Pose) -> float:
    """Angle in degrees between the optical axes (+z) of two camera poses."""
    fa, fb = a.forward_axis(), b.forward_axis()
    c = float(np.clip(np.dot(fa, fb) / (np.linalg.norm(fa) * np.linalg.norm(fb)), -1.0, 1.0))
    return float(np.degrees(np.arccos(c)))


def interpolate(poses: Sequence[StampedPose], stamp: float, max_gap: float = 1.0) -> Pose | None:
    """Pose at ``stamp`` from a time-sorted buffer: linear in position, slerp in orientation.

    Returns ``None`` when ``stamp`` lies outside the buffer or the bracketing poses are more than
    ``max_gap`` seconds apart (no honest interpolation is possible then).
    """
    if not poses or stamp < poses[0].stamp or stamp > poses[-1].stamp:
        return None
    i = bisect.bisect_left(poses, stamp, key=attrgetter("stamp"))  # O(log n): buffers hold thousands of poses
    if poses[i].stamp == stamp:
        return poses[i].pose
    a, b = poses[i - 1], poses[i]
    if b.stamp - a.stamp > max_gap:
        return None
    s = (stamp - a.stamp) / (b.stamp - a.stamp)
    pos = (1.0 - s) * a.pose.t + s * b.pose.t
    # scipy's Slerp between two rotations, written out: the same operations (bit for bit), a third of the
    # time without building a Slerp per call
    ra = a.pose.rotation
    rot = ra * Rotation.from_rotvec((ra.inv() * b.pose.rotation).as_rotvec() * s)
    return Pose.from_rt(rot, pos)


class TumFormatError(ValueError):
    """A TUM trajectory file that cannot be parsed; the message names the file and line."""


def read_tum(path: str | Path) -> list[StampedPose]:
    """Read ``t tx ty tz qx qy qz qw`` lines (``#`` comments allowed); times must increase."""
    path = Path(path)
    out: list[StampedPose] = []
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise TumFormatError(f"{path}: cannot read pose file ({e.strerror})") from e
    for n, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise TumFormatError(f"{path}:{n}: expected 8 values 't tx ty tz qx qy qz qw', got {len(parts)}")
        try:
            v = [float(x) for x in parts]
        except ValueError as e:
            raise TumFormatError(f"{path}:{n}: not a number ({e})") from e
        q = np.asarray(v[4:8])
        if not np.isfinite(v).all() or np.linalg.norm(q) < 1e-9:
            raise TumFormatError(f"{path}:{n}: non-finite value or zero quaternion")
        if out and v[0] <= out[-1].stamp:
            raise TumFormatError(
                f"{path}:{n}: timestamps out of order ({v[0]} after {out[-1].stamp}); poses must be time-sorted"
            )
        q = q / np.linalg.norm(q)
        out.append(StampedPose(v[0], Pose(tuple(v[1:4]), tuple(float(x) for x in q))))
    return out


def write_tum(path: str | Path, poses: Iterable[StampedPose]) -> None:
    """Write poses in TUM format, one per line."""
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for p in poses:
        # %.6f for the stamp: %g would round epoch-scale seconds to whole seconds
        lines.append(f"{p.stamp:.6f} " + " ".join(f"{x:.9g}" for x in (*p.pose.position, *p.pose.orientation)))
    Path(path).write_text("\n".join(lines) + "\n")


class CameraModel(msgspec.Struct, frozen=True):
    """Pinhole intrinsics (no distortion) of a camera, in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points → (N, 2) pixels."""
        p = np.asarray(points_cam, dtype=np.float64)
        return np.stack([self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy], 1)

    def ray(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) pixels → (N, 3) unit rays in the camera frame."""
        uv = np.atleast_2d(np.asarray(uv, dtype=np.float64))
        d = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy, np.ones(len(uv))], 1)
        return d / np.linalg.norm(d, axis=1, keepdims=True)


# The optical frame seen from the base frame when the camera looks straight ahead along base +x:
# camera z = base x, camera x = -base y, camera y = -base z.
OPTICAL_FROM_BASE_FORWARD = Rotation.from_matrix(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))


# ------------------------------------------------------------------------------------------ image boxes
Box = tuple[int, int, int, int]


def box_area(boxes: np.ndarray | Sequence[Sequence[float]]) -> np.ndarray:
    """Areas [N] of boxes [N x 4] ``x0, y0, x1, y1`` (an inverted box has area 0)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)


def box_intersection(a: np.ndarray | Sequence[Sequence[float]], b: np.ndarray | Sequence[Sequence[float]]
                     ) -> np.ndarray:
    """Intersection areas [len(a) x len(b)] of two sets of boxes."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    w = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    h = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    return np.clip(w, 0, None) * np.clip(h, 0, None)


def box_iou(a: np.ndarray | Sequence[Sequence[float]], b: np.ndarray | Sequence[Sequence[float]]) -> np.ndarray:
    """IoU matrix [len(a) x len(b)] of boxes ``x0, y0, x1, y1`` (0 where both are empty)."""
    inter = box_intersection(a, b)
    union = box_area(a)[:, None] + box_area(b)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def iou(a: Sequence[float], b: Sequence[float]) -> float:
    """IoU of two single boxes (``box_iou`` of one against one)."""
    return float(box_iou([a], [b])[0, 0])
