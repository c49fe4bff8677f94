"""The dataset reader: the format of docs/dataset.md, and clear errors naming the file for bad input.

``make_runs_dataset`` / ``make_pairs_dataset`` write tiny, geometrically consistent datasets by hand: a
camera slides sideways along a textured wall (1 m of travel = ``PX_PER_M`` pixels of image shift), the
query run has an added and a removed object, change-free frames, and one frame far from every reference.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from fleet.dataset import (
    DatasetError,
    load_dataset,
    load_image,
    write_dataset_toml,
    write_ground_truth,
    write_pairs,
    write_run,
)
from fleet.geometry import OPTICAL_FROM_BASE_FORWARD, CameraModel, Pose, StampedPose, TumFormatError

W, H = 192, 144
CAMERA = CameraModel(W, H, 160.0, 160.0, W / 2, H / 2)
EXTRINSICS = Pose((0.0, 0.0, 1.0), tuple(float(v) for v in OPTICAL_FROM_BASE_FORWARD.as_quat()))
PX_PER_M = 160.0  # fx / wall distance (1 m)
STEP_M = 0.1  # robot travel per camera frame
FRAME_DT = 0.2  # s between camera frames (5 Hz); poses come at 20 Hz


def wall_texture(width: int, seed: int = 0) -> np.ndarray:
    """A BGR texture rich in corners: random rectangles and discs on a noisy background."""
    rng = np.random.default_rng(seed)
    img = rng.integers(60, 200, (H, width, 3), dtype=np.uint8)
    img = cv2.GaussianBlur(img, (0, 0), 2.0)
    for _ in range(width // 3):
        x, y = int(rng.integers(0, width)), int(rng.integers(0, H))
        color = tuple(int(c) for c in rng.integers(0, 255, 3))
        if rng.random() < 0.5:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(4, 16)), y + int(rng.integers(4, 16))), color, -1)
        else:
            cv2.circle(img, (x, y), int(rng.integers(2, 8)), color, -1)
    return img


def _object_patch(size: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    patch = np.zeros((size, size, 3), np.uint8)
    patch[:] = (30, 30, 220)
    for _ in range(12):
        x, y = (int(v) for v in rng.integers(0, size, 2))
        cv2.circle(patch, (x, y), int(rng.integers(2, 6)), (240, 240, 40), -1)
    return patch


def _poses(xs_m: list[float], t0: float, dt: float) -> list[StampedPose]:
    """Robot poses at 4× the camera rate, the robot sliding along map −y (camera moves to its right)."""
    out = []
    for k in range(len(xs_m) - 1):
        for j in range(4):
            s = xs_m[k] + (xs_m[k + 1] - xs_m[k]) * j / 4
            out.append(StampedPose(t0 + (k + j / 4) * dt, Pose((0.0, -s, 0.0))))
    out.append(StampedPose(t0 + (len(xs_m) - 1) * dt, Pose((0.0, -xs_m[-1], 0.0))))
    return out


def make_runs_dataset(root: Path, n_ref: int = 14, n_query: int = 12, masks: bool = True) -> Path:
    """Reference run (clean) + one query run with an added and a removed object (see module docstring).

    Query frame k sits 0.05 m beside reference frame k; its last frame is 5 m off (no admissible
    reference). An ``added`` object is seen by the first frames, a ``removed`` one (in the reference only)
    by the last ones; the frames between are change-free.
    """
    span = max(int(PX_PER_M * STEP_M * (n_ref + 2)) + W + 40, 340 + W)
    wall = wall_texture(span, seed=1)
    ref_wall = wall.copy()
    added = (20, 60, 44, 84)  # x0, y0, x1, y1 on the wall
    removed = (300, 50, 324, 74)
    ref_wall[removed[1]:removed[3], removed[0]:removed[2]] = _object_patch(24, 2)
    query_wall = wall.copy()
    query_wall[added[1]:added[3], added[0]:added[2]] = _object_patch(24, 3)

    def render(canvas: np.ndarray, s: float) -> tuple[np.ndarray, float]:
        x0 = PX_PER_M * s
        m = np.array([[1.0, 0.0, -x0], [0.0, 1.0, 0.0]])
        return cv2.warpAffine(canvas, m, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT), x0

    ref_dir, q_dir = root / "reference", root / "query_00"
    (ref_dir / "frames").mkdir(parents=True)
    (q_dir / "frames").mkdir(parents=True)
    (q_dir / "gt").mkdir()
    xs = [STEP_M * k for k in range(n_ref)]
    frames = []
    for k, s in enumerate(xs):
        img, _ = render(ref_wall, s)
        cv2.imwrite(str(ref_dir / f"frames/{k:06d}.png"), img)
        frames.append((10.0 + k * FRAME_DT, f"frames/{k:06d}.png"))
    write_run(ref_dir, CAMERA, EXTRINSICS, frames, _poses(xs, 10.0, FRAME_DT))

    qxs = [STEP_M * k + 0.05 for k in range(n_query - 1)] + [5.0]
    frames = []
    rng = np.random.default_rng(5)
    for k, s in enumerate(qxs):
        img, x0 = render(query_wall, s)
        img = np.clip(img.astype(np.int16) + rng.normal(0, 2, img.shape).round().astype(np.int16), 0, 255)
        img = img.astype(np.uint8)
        name = f"{k:06d}"
        cv2.imwrite(str(q_dir / f"frames/{name}.png"), img)
        frames.append((50.0 + k * FRAME_DT, f"frames/{name}.png"))
        objects = []
        for oid, (kind, b) in enumerate((("added", added), ("removed", removed))):
            bx0, bx1 = max(0.0, b[0] - x0), min(float(W), b[2] - x0)
            if bx1 - bx0 < 12:  # less than half the object in view: not listed
                continue
            o = {"id": oid, "kind": kind, "bbox": [round(bx0), b[1], round(bx1), b[3]], "size": "small"}
            if masks:
                mask = np.zeros((H, W), np.uint8)
                mask[b[1]:b[3], int(round(bx0)):int(round(bx1))] = 255
                cv2.imwrite(str(q_dir / f"gt/{name}_{oid}.png"), mask)
                o["mask"] = f"gt/{name}_{oid}.png"
            objects.append(o)
        write_ground_truth(q_dir / f"gt/{name}.json", f"frames/{name}.png", objects,
                           lighting="day" if k % 2 else "dusk")
    # the far-off frame's pose: the trajectory jumps there at the last stamp
    poses = _poses(qxs[:-1], 50.0, FRAME_DT)
    poses.append(StampedPose(50.0 + (n_query - 1) * FRAME_DT, Pose((0.0, -5.0, 0.0))))
    write_run(q_dir, CAMERA, EXTRINSICS, frames, poses)
    write_dataset_toml(root, "tiny-wall", "runs", "reference", ["query_00"])
    return root


def make_pairs_dataset(root: Path, n: int = 6) -> Path:
    """Pairs mode from the same wall: reference frame k vs query frame k (0.05 m beside it)."""
    runs = make_runs_dataset(root / "src", n_ref=n + 1, n_query=n + 1)
    pairs = []
    for k in range(n):
        gt = f"src/query_00/gt/{k:06d}.json"
        # masks in pairs mode are relative to DATASET/: rewrite the GT paths
        data = json.loads((root / gt).read_text())
        for o in data["objects"]:
            o["mask"] = "src/query_00/" + o["mask"]
        (root / gt).write_text(json.dumps(data))
        pairs.append((f"src/reference/frames/{k:06d}.png", f"src/query_00/frames/{k:06d}.png", gt))
    pairs.append((f"src/reference/frames/{n:06d}.png", f"src/query_00/frames/{n:06d}.png", None))
    write_dataset_toml(root, "tiny-pairs", "pairs")
    write_pairs(root, pairs)
    assert runs.exists()
    return root


# --------------------------------------------------------------------------------------------------- tests


def test_reads_runs_dataset_and_camera_poses(tmp_path: Path) -> None:
    ds = load_dataset(make_runs_dataset(tmp_path))
    assert ds.mode == "runs" and ds.name == "tiny-wall" and not ds.problems
    ref, q = ds.reference, ds.queries[0]
    assert len(ref) == 14 and len(q) == 12 and ref.camera == CAMERA
    # camera pose = interpolate(poses, stamp) ∘ extrinsics: camera 1 m above the base, looking along +x
    p = ref.camera_pose(3)
    assert p.position == pytest.approx((0.0, -0.3, 1.0))
    assert p.forward_axis() == pytest.approx([1.0, 0.0, 0.0], abs=1e-9)
    assert ref.image(0).shape == (H, W, 3)
    gt = q.ground_truth(0)
    assert [o.kind for o in gt.objects] == ["added"] and gt.attrs == {"lighting": "dusk"}
    assert gt.objects[0].mask_path == q.dir / "gt/000000_0.png"
    assert gt.load_mask(gt.objects[0], (W, H)).sum() == 24 * 24
    assert any(q.ground_truth(i).change_free for i in range(len(q)))


def test_reads_pairs_dataset(tmp_path: Path) -> None:
    ds = load_dataset(make_pairs_dataset(tmp_path))
    assert ds.mode == "pairs" and len(ds.pairs) == 7 and ds.pairs[-1].gt is None
    gt = ds.pairs[0].ground_truth(ds.root)
    assert gt.load_mask(gt.objects[0], (W, H)) is not None


def test_missing_dataset_toml_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"dataset\.toml: file is missing"):
        load_dataset(tmp_path)


def test_missing_frame_is_a_problem_and_the_rest_loads(tmp_path: Path) -> None:
    root = make_runs_dataset(tmp_path)
    gone = root / "query_00/frames/000004.png"
    gone.unlink()
    ds = load_dataset(root)
    assert len(ds.queries) == 1 and ds.queries[0].missing == {4}
    assert [p.path for p in ds.problems] == [str(gone)]
    with pytest.raises(DatasetError, match="000004.png: image file is missing"):
        ds.queries[0].image(4)
    assert ds.queries[0].image(5).shape == (H, W, 3)


def test_poses_out_of_order_name_file_and_line(tmp_path: Path) -> None:
    root = make_runs_dataset(tmp_path)
    poses = root / "query_00/poses.txt"
    lines = poses.read_text().splitlines()
    lines[3], lines[4] = lines[4], lines[3]
    poses.write_text("\n".join(lines) + "\n")
    with pytest.raises(TumFormatError, match=r"poses\.txt:5: timestamps out of order"):
        from fleet.geometry import read_tum

        read_tum(poses)
    ds = load_dataset(root)  # the query run is dropped with a problem; the dataset still loads
    assert ds.queries == []
    assert "poses.txt:5: timestamps out of order" in ds.problems[0].message
    # the reference run's poses out of order make the whole dataset unusable
    ref_poses = root / "reference/poses.txt"
    ref_poses.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"reference/poses\.txt:5"):
        load_dataset(root)


def test_unreadable_ground_truth_names_the_file(tmp_path: Path) -> None:
    root = make_runs_dataset(tmp_path)
    (root / "query_00/gt/000002.json").write_text("{not json")
    ds = load_dataset(root)
    with pytest.raises(DatasetError, match=r"000002\.json: ground truth is not valid JSON"):
        ds.queries[0].ground_truth(2)
    (root / "query_00/gt/000003.json").write_text(json.dumps({"objects": [{"kind": "added"}]}))
    with pytest.raises(DatasetError, match=r"000003\.json: objects\[0\]: 'bbox' is required"):
        ds.queries[0].ground_truth(3)
    assert ds.queries[0].ground_truth(1) is not None


def test_image_size_must_match_camera(tmp_path: Path) -> None:
    root = make_runs_dataset(tmp_path)
    f = root / "query_00/frames/000001.png"
    cv2.imwrite(str(f), np.zeros((H // 2, W // 2, 3), np.uint8))
    ds = load_dataset(root)
    with pytest.raises(DatasetError, match=rf"000001\.png: image is {W // 2}×{H // 2} but camera.toml says {W}×{H}"):
        ds.queries[0].image(1)
    with pytest.raises(DatasetError, match="not a readable image"):
        f.write_bytes(b"garbage")
        load_image(f)


def test_bad_camera_and_frames_files(tmp_path: Path) -> None:
    root = make_runs_dataset(tmp_path)
    cam = root / "reference/camera.toml"
    cam.write_text(cam.read_text().replace("fx = ", "focal = "))
    with pytest.raises(DatasetError, match=r"camera\.toml: \[camera\] lacks 'fx'"):
        load_dataset(root)
    frames = root / "query_00/frames.txt"
    lines = frames.read_text().splitlines()
    frames.write_text("\n".join([lines[1], lines[0], *lines[2:]]) + "\n")
    write_dataset_toml(root, "x", "runs", "query_00", [])
    with pytest.raises(DatasetError, match=r"frames\.txt:2: timestamps out of order"):
        load_dataset(root)
