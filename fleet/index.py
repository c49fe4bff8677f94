"""Reference keyframes indexed by camera position and orientation (the paper's distance/angle limits).

A KD-tree over camera positions answers the radius query; the optical-axis angle filters the result.
Part of the contract because the store service, ``fleetwatch eval`` and the simulator's dataset exporter
all pick references with it, so they pick them the same way.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from fleet.geometry import Pose


@dataclass(frozen=True)
class Candidate:
    index: int  # position in the list the index was built from
    distance: float  # metres between camera centres
    angle_deg: float  # between optical axes


class KeyframeIndex:
    """Nearest admissible reference keyframes for a query camera pose."""

    def __init__(self, camera_poses: Sequence[Pose]) -> None:
        self.n = len(camera_poses)
        pos = np.array([p.position for p in camera_poses], dtype=np.float64).reshape(-1, 3)
        self.axes = np.array([p.forward_axis() for p in camera_poses], dtype=np.float64).reshape(-1, 3)
        self.tree = cKDTree(pos) if self.n else None
        self.positions = pos

    def __len__(self) -> int:
        return self.n

    def query(
        self, pose: Pose, max_distance: float, max_angle_deg: float, top_k: int = 1
    ) -> list[Candidate]:
        """Up to ``top_k`` keyframes within both limits, best first.

        Ranked by distance plus a view-angle term (1 m per ``max_angle_deg``·(d/o)): a frame 0.1 m away
        looking 25° off is a worse reference than one 0.2 m away looking the same way.
        """
        if not self.n:
            return []
        idx = self.tree.query_ball_point(np.asarray(pose.position, dtype=np.float64), r=max_distance)
        if not idx:
            return []
        idx = np.asarray(idx, dtype=np.int64)
        axis = pose.forward_axis()
        cosang = np.clip(self.axes[idx] @ axis, -1.0, 1.0)
        ang = np.degrees(np.arccos(cosang))
        keep = ang <= max_angle_deg
        idx, ang = idx[keep], ang[keep]
        if not len(idx):
            return []
        dist = np.linalg.norm(self.positions[idx] - np.asarray(pose.position), axis=1)
        cost = dist / max_distance + ang / max_angle_deg
        order = np.argsort(cost, kind="stable")[:top_k]
        return [Candidate(int(idx[i]), float(dist[i]), float(ang[i])) for i in order]
