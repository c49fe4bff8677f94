"""A short buffer of each robot's base poses, and the camera pose at a frame's stamp.

The camera pose at a frame's stamp is the base pose interpolated between the bracketing poses (lerp +
slerp, ``geometry.interpolate``) composed with the camera's extrinsics. When the bracketing pose is not
in yet but the newest pose is at most ``max_extrapolate_s`` older than the frame, the last two poses are
extrapolated at constant velocity (≤ 1 cm at 0.5 m/s: nothing for reference selection) instead of
stalling the frame until the next pose arrives; otherwise the caller may wait up to ``pose_wait_s`` for it.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Iterable

import numpy as np

from fleet.events import Event
from fleet.geometry import Pose, StampedPose, interpolate


def extrapolate(a: StampedPose, b: StampedPose, stamp: float) -> Pose:
    """Constant-velocity continuation of the poses ``a`` → ``b`` (stamped) to ``stamp`` > ``b.stamp``."""
    from scipy.spatial.transform import Rotation

    dt = b.stamp - a.stamp
    if dt <= 0:
        return b.pose
    s = (stamp - b.stamp) / dt
    pos = b.pose.t + s * (b.pose.t - a.pose.t)
    step = (b.pose.rotation * a.pose.rotation.inv()).as_rotvec()
    return Pose.from_rt(Rotation.from_rotvec(s * step) * b.pose.rotation, pos)


class PoseBuffer:
    """The last ``maxlen`` poses of each robot, sorted by stamp; thread-safe, waitable."""

    def __init__(self, robots: Iterable[str], maxlen: int, *, max_gap_s: float, wait_s: float,
                 max_extrapolate_s: float) -> None:
        self.max_gap_s, self.wait_s, self.max_extrapolate_s = max_gap_s, wait_s, max_extrapolate_s
        self._poses: dict[str, deque[StampedPose]] = {r: deque(maxlen=maxlen) for r in robots}
        self._cv = threading.Condition()

    def __contains__(self, robot_id: str) -> bool:
        return robot_id in self._poses

    def add(self, robot_id: str, stamp: float, pose: Pose) -> str:
        """Buffer one pose; returns why it was refused ("" when it was taken or was a harmless duplicate)."""
        q = np.asarray(pose.orientation, dtype=np.float64)
        if not (np.isfinite(q).all() and np.isfinite(pose.position).all() and np.linalg.norm(q) > 1e-9):
            return f"invalid pose from {robot_id}: non-finite value or zero quaternion"
        with self._cv:
            buf = self._poses[robot_id]
            if buf and stamp <= buf[-1].stamp:
                if stamp < buf[-1].stamp - 5.0:  # the robot's clock jumped back (restart, replay loop)
                    buf.clear()
                else:
                    return ""  # duplicate or out of order: keep the buffer sorted
            buf.append(StampedPose(stamp, pose))
            self._cv.notify_all()
        return ""

    def wake(self) -> None:
        """Let waiting callers re-check their stop event."""
        with self._cv:
            self._cv.notify_all()

    def camera_pose(self, robot_id: str, stamp: float, extrinsics: Pose, *, wait: bool = True,
                    stop_event: Event | None = None) -> tuple[Pose | None, str]:
        """Camera pose at ``stamp`` and "" — or None and why; ``wait=False`` never blocks (None if not yet)."""
        deadline = time.monotonic() + (self.wait_s if wait else 0.0)
        with self._cv:
            buf = self._poses[robot_id]
            if len(buf) >= 2 and 0 < stamp - buf[-1].stamp <= self.max_extrapolate_s:
                return extrapolate(buf[-2], buf[-1], stamp).compose(extrinsics), ""
            while (not buf or buf[-1].stamp < stamp) and not (stop_event is not None and stop_event.is_set()):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cv.wait(left)
            snapshot = list(buf)
        if not snapshot:
            return None, f"no pose received yet from {robot_id}"
        if stamp < snapshot[0].stamp:
            return None, f"frame stamp {stamp:.3f} is older than the pose history (from {snapshot[0].stamp:.3f})"
        if stamp > snapshot[-1].stamp:
            return None, f"no pose at or after the frame stamp {stamp:.3f} (newest {snapshot[-1].stamp:.3f})"
        base = interpolate(snapshot, stamp, max_gap=self.max_gap_s)
        if base is None:
            return None, f"pose gap longer than {self.max_gap_s} s around the frame stamp"
        return base.compose(extrinsics), ""
