"""Pose conventions, interpolation and the TUM format: every component relies on these."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fleet.geometry import (
    OPTICAL_FROM_BASE_FORWARD,
    CameraModel,
    Pose,
    StampedPose,
    TumFormatError,
    angle_between,
    interpolate,
    read_tum,
    write_tum,
)


def yaw(deg: float, xyz=(0.0, 0.0, 0.0)) -> Pose:
    return Pose.from_rt(Rotation.from_euler("z", deg, degrees=True), xyz)


def test_compose_and_inverse_round_trip():
    a = Pose.from_rt(Rotation.from_euler("xyz", [10, -20, 30], degrees=True), [1, 2, 3])
    b = Pose.from_rt(Rotation.from_euler("xyz", [-5, 15, 60], degrees=True), [-1, 0.5, 2])
    ab = a.compose(b)
    np.testing.assert_allclose(ab.matrix(), a.matrix() @ b.matrix(), atol=1e-9)
    np.testing.assert_allclose(a.compose(a.inverse()).matrix(), np.eye(4), atol=1e-9)


def test_forward_camera_looks_along_base_x():
    cam_in_base = Pose.from_rt(OPTICAL_FROM_BASE_FORWARD, [0.2, 0, 1.2])
    np.testing.assert_allclose(cam_in_base.forward_axis(), [1, 0, 0], atol=1e-12)
    # robot turned left by 90°: the camera now looks along map +y
    cam_in_map = yaw(90).compose(cam_in_base)
    np.testing.assert_allclose(cam_in_map.forward_axis(), [0, 1, 0], atol=1e-12)
    # image "down" (+y optical) is map -z
    np.testing.assert_allclose(cam_in_map.rotation.apply([0, 1, 0]), [0, 0, -1], atol=1e-12)


def test_interpolate_linear_position_and_slerp():
    buf = [StampedPose(0.0, yaw(0, (0, 0, 0))), StampedPose(1.0, yaw(90, (2, 0, 0)))]
    mid = interpolate(buf, 0.25)
    np.testing.assert_allclose(mid.position, [0.5, 0, 0])
    assert abs(mid.rotation.as_euler("xyz", degrees=True)[2] - 22.5) < 1e-6
    assert interpolate(buf, -0.1) is None and interpolate(buf, 1.1) is None
    assert interpolate(buf, 1.0).position == (2.0, 0.0, 0.0)
    gap = [StampedPose(0.0, yaw(0)), StampedPose(5.0, yaw(0))]
    assert interpolate(gap, 2.0, max_gap=1.0) is None


def test_angle_between_optical_axes():
    a = Pose.from_rt(OPTICAL_FROM_BASE_FORWARD, [0, 0, 0])
    b = yaw(30).compose(a)
    assert abs(angle_between(a, b) - 30.0) < 1e-6


def test_tum_round_trip_and_errors(tmp_path):
    poses = [StampedPose(1765584000.0 + i / 20, yaw(i, (i * 0.1, 0, 0))) for i in range(5)]
    p = tmp_path / "poses.txt"
    write_tum(p, poses)
    back = read_tum(p)
    assert len(back) == 5
    np.testing.assert_allclose([b.stamp for b in back], [q.stamp for q in poses])
    np.testing.assert_allclose(back[3].pose.position, poses[3].pose.position, atol=1e-6)

    bad = tmp_path / "bad.txt"
    bad.write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n")
    with pytest.raises(TumFormatError, match=r"bad.txt:3: timestamps out of order"):
        read_tum(bad)
    bad.write_text("0 0 0 0 0 0 1\n")
    with pytest.raises(TumFormatError, match="expected 8 values"):
        read_tum(bad)
    with pytest.raises(TumFormatError, match="cannot read"):
        read_tum(tmp_path / "missing.txt")


def test_camera_project_and_ray_agree():
    cam = CameraModel(640, 480, 500, 500, 320, 240)
    uv = np.array([[10.0, 20.0], [320.0, 240.0], [600.0, 470.0]])
    rays = cam.ray(uv)
    np.testing.assert_allclose(cam.project(rays * 3.0), uv, atol=1e-9)


def test_box_iou_is_one_function_for_one_pair_and_for_matrices():
    from fleet.geometry import box_iou, iou

    assert iou((0, 0, 10, 10), (5, 0, 15, 10)) == pytest.approx(50 / 150)
    assert iou((0, 0, 10, 10), (20, 20, 30, 30)) == 0.0
    assert iou((5, 5, 5, 5), (5, 5, 5, 5)) == 0.0  # empty boxes: no division by zero
    m = box_iou([(0, 0, 10, 10), (5, 0, 15, 10)], [(0, 0, 10, 10), (0, 0, 20, 10), (40, 40, 50, 50)])
    assert m.shape == (2, 3)
    np.testing.assert_allclose(m, [[1.0, 0.5, 0.0], [50 / 150, 0.5, 0.0]])


def test_interpolation_is_scipys_slerp_bit_for_bit():
    """``interpolate`` writes scipy's two-rotation Slerp out (cheaper per call): the same poses to the bit."""
    from scipy.spatial.transform import Rotation, Slerp

    from fleet.geometry import Pose, StampedPose, interpolate

    rng = np.random.default_rng(3)
    rots = Rotation.random(50, random_state=4)
    poses = [StampedPose(0.1 * i, Pose(tuple(rng.normal(size=3)), tuple(rots[i].as_quat()))) for i in range(50)]
    for t in rng.uniform(0.0, 4.9, 200):
        i = int(t // 0.1)
        a, b = poses[i], poses[i + 1]
        s = (t - a.stamp) / (b.stamp - a.stamp)
        rot = Slerp([0.0, 1.0], Rotation.from_quat([a.pose.orientation, b.pose.orientation]))([s])[0]
        assert interpolate(poses, float(t)) == Pose.from_rt(rot, (1.0 - s) * a.pose.t + s * b.pose.t)
    assert interpolate(poses, 0.0) == poses[0].pose and interpolate(poses, 4.9) == poses[49].pose
    assert interpolate(poses, -0.01) is None and interpolate(poses, 4.91) is None
