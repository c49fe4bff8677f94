"""Reference selection by pose: nearest admissible keyframe, refusal beyond the limits."""

from scipy.spatial.transform import Rotation

from fleet.geometry import OPTICAL_FROM_BASE_FORWARD, Pose
from fleet.index import KeyframeIndex


def cam(x: float, y: float, yaw_deg: float) -> Pose:
    base = Pose.from_rt(Rotation.from_euler("z", yaw_deg, degrees=True), [x, y, 0.0])
    return base.compose(Pose.from_rt(OPTICAL_FROM_BASE_FORWARD, [0.0, 0.0, 1.2]))


def test_nearest_admissible_and_refusals():
    refs = [cam(0, 0, 0), cam(0.5, 0, 0), cam(0.45, 0, 90), cam(5, 0, 0)]
    ix = KeyframeIndex(refs)
    best = ix.query(cam(0.45, 0.05, 5), max_distance=1.0, max_angle_deg=30, top_k=3)
    assert [c.index for c in best] == [1, 0]  # index 2 is closest in position but looks 85° away
    assert abs(best[0].angle_deg - 5.0) < 1e-6
    assert ix.query(cam(2.5, 0, 0), max_distance=1.0, max_angle_deg=30) == []  # too far from all
    assert ix.query(cam(0, 0, 180), max_distance=1.0, max_angle_deg=30) == []  # looking the other way
    assert KeyframeIndex([]).query(cam(0, 0, 0), 1.0, 30) == []
