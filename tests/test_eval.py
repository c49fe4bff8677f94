"""``fleetwatch eval``: pose-based reference selection, self-calibration from the clean run, the report.

The harness is tested with a small stand-in detector (phase-correlation shift + image difference, real
SIFT features for the self-calibration), so its bookkeeping is checked independently of the pipeline's
quality; ``test_eval_cli.py`` runs the real pipeline through the console script.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_dataset import STEP_M, make_pairs_dataset, make_runs_dataset

from detector.evaluate import build_jobs, default_conf, evaluate
from fleet.conf import ConfigError, merge_conf
from fleet.dataset import load_dataset
from fleet.geometry import Pose
from fleet.index import KeyframeIndex
from fleet.report import Region, Report, cannot_compare


class DiffDetector:
    """Stand-in for ``detector.pipeline.Pipeline``: align by phase correlation, threshold the difference."""

    def __init__(self) -> None:
        from detector.features import get_backend

        self.backend = get_backend("sift", {"max_keypoints": 400})
        self.deltas: list[float | None] = []

    def extract(self, image: np.ndarray):
        return self.backend.extract(image)

    def compare(self, ref_image, query_image, ref_feats=None, query_feats=None, delta=None) -> Report:
        assert ref_feats is not None and query_feats is not None  # the harness passes cached features
        self.deltas.append(delta)
        r = cv2.cvtColor(ref_image, cv2.COLOR_BGR2GRAY).astype(np.float32)
        q = cv2.cvtColor(query_image, cv2.COLOR_BGR2GRAY).astype(np.float32)
        (dx, dy), _ = cv2.phaseCorrelate(r, q)
        r, q = ref_image.astype(np.float32), query_image.astype(np.float32)
        h, w = q.shape[:2]
        if abs(dx) > w / 2:
            return cannot_compare("too little overlap", image_size=(w, h))
        shift = np.array([[1, 0, dx], [0, 1, dy]], np.float32)
        warped = cv2.warpAffine(r, shift, (w, h))
        valid = cv2.warpAffine(np.ones((h, w), np.float32), shift, (w, h)) > 0.99
        valid = cv2.erode(valid.astype(np.uint8), np.ones((3, 3))) > 0
        diff = (np.abs(warped - q).max(axis=2) > 40) & valid
        diff = cv2.morphologyEx(diff.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3)))
        diff = cv2.dilate(diff, np.ones((5, 5)))
        n, _, stats, _ = cv2.connectedComponentsWithStats(diff)
        regions = [
            Region(kind="added", source="segment", bbox=(int(x), int(y), int(x + bw), int(y + bh)), score=1.0)
            for x, y, bw, bh, area in stats[1:n] if area >= 60
        ]
        return Report(status="ok", regions=regions, delta=float(delta or 0), backend="diff", image_size=(w, h),
                      timings_ms={"diff": 1.0})

    def compare_traced(self, ref_image, query_image, ref_feats=None, query_feats=None, delta=None,
                       regions_needed=None):
        return self.compare(ref_image, query_image, ref_feats, query_feats, delta), None  # no keypoint trace


def test_reference_selection_picks_nearest_admissible_and_refuses_beyond_limits() -> None:
    def cam(x: float, yaw_deg: float = 0.0) -> Pose:
        from scipy.spatial.transform import Rotation

        from fleet.geometry import OPTICAL_FROM_BASE_FORWARD

        base = Pose.from_rt(Rotation.from_euler("z", yaw_deg, degrees=True), (x, 0.0, 0.0))
        return base.compose(Pose.from_rt(OPTICAL_FROM_BASE_FORWARD, (0.0, 0.0, 1.0)))

    index = KeyframeIndex([cam(0.0), cam(0.5), cam(1.0, yaw_deg=50.0), cam(3.0)])
    got = index.query(cam(0.6), max_distance=1.0, max_angle_deg=30.0)
    assert [c.index for c in got] == [1]
    # the nearest frame (1.0 m) looks 50° away: refused, the admissible 0.5 m one is chosen
    assert index.query(cam(0.95), 1.0, 30.0)[0].index == 1
    assert index.query(cam(2.0), 0.8, 30.0) == []  # nothing within 0.8 m


def test_jobs_choose_reference_by_pose(tmp_path: Path) -> None:
    ds = load_dataset(make_runs_dataset(tmp_path))
    jobs, problems, counts = build_jobs(ds, merge_conf(default_conf, {}, "eval"))
    assert not problems and counts == {}
    assert len(jobs) == 12
    # query frame k is 0.05 m beside reference frames k and k+1: either is the nearest (ties → lower index)
    for k, job in enumerate(jobs[:-1]):
        assert job.ref_key[1] in (k, k + 1)
        assert job.selection["distance_m"] == pytest.approx(STEP_M / 2, abs=1e-6)
    far = jobs[-1]
    assert far.ref_key is None and "no reference frame within 1.0 m" in far.reason


def test_evaluate_runs_mode_end_to_end(tmp_path: Path) -> None:
    root = make_runs_dataset(tmp_path / "ds")
    det = DiffDetector()
    out = tmp_path / "out"
    r = evaluate(root, out, {"progress": False, "delta_subset": 4, "panels": 3}, pipeline=det)
    m = r["metrics"]
    assert r["frames_scored"] == 12 and m["cannot_compare_frames"] == 1
    assert r["cannot_compare"] == {"reference selection: no reference frame within 1.0 m and 30.0°": 1}
    assert m["change_free_frames"] >= 3 and m["frames_with_changes"] >= 4
    assert set(m["recall_by_kind"]) == {"added", "removed"}
    # every found object has an added / removed kind here, so each is scored for the kind its region says
    assert m["kind_right"]["n"] == m["object"]["tp"] > 0
    # the stand-in finds the pasted objects when (and only when) the right references are chosen
    assert m["object"]["recall"] >= 0.8 and m["object"]["precision"] >= 0.8
    assert m["pixel"]["frames"] == 12 and m["pixel"]["iou"] > 0.3
    # the trivial full-frame box scores nothing under the one-to-one IoU ≥ 0.3 rule
    assert r["trivial_full_frame"]["object"]["tp"] == 0
    # Δ came from the reference run, and the same Δ was passed to every comparison
    assert "self-calibrated" in r["delta_source"] or "failed" in r["delta_source"]
    assert "reference run 'reference'" in r["delta_source"]
    assert set(det.deltas[:11]) == {r["delta"]}
    # the camera slides sideways along the wall: the pairs are chosen by pose, the documented rule's first case
    assert "pairs chosen by pose (sideways" in r["delta_source"]
    assert r["calibration"]["pairs"] and all("→" in p for p in r["calibration"]["pairs"])
    assert r["calibration"]["eps"] is not None and r["calibration"]["eps"] > 0
    report = (out / "report.md").read_text()
    for needle in ("trivial full-frame box", "## Definitions", "pairing", "no reference frame within",
                   "peak memory", "| diff |", "frames that could not be compared: 1**", "false regions / frame",
                   "calibration pairs: ", "DBSCAN eps = ", "Kind right (added → `added`"):
        assert needle in report, needle
    assert json.loads((out / "metrics.json").read_text())["metrics"]["object"]["tp"] == m["object"]["tp"]
    assert len((out / "frames.jsonl").read_text().splitlines()) == 12
    for png in ("f1_vs_delta.png", "recall_by_kind.png", "recall_by_size.png"):
        assert cv2.imread(str(out / png)) is not None, png
    assert len(r["delta_sweep"]) == 10 and r["delta_sweep"][0]["frames"] == 4
    assert all((out / p).is_file() for p in r["panels"])


class BlankRefusingDetector(DiffDetector):
    """The stand-in, refusing a blank reference as the pipeline does (too few keypoints in it)."""

    def compare(self, ref_image, query_image, ref_feats=None, query_feats=None, delta=None) -> Report:
        if ref_image.std() < 1:
            return cannot_compare("too few keypoints in the reference (0 < 8): blank, dark, blurred or "
                                  "textureless frame")
        return super().compare(ref_image, query_image, ref_feats, query_feats, delta)


def test_a_frame_whose_reference_cannot_be_compared_is_compared_with_the_next_by_pose(tmp_path: Path) -> None:
    """As the service does: a reference keyframe that cannot be compared (here a blank one) gives way to the
    next one by pose, so its query frames are still scored; the record names the reference compared."""
    root = make_runs_dataset(tmp_path / "ds")
    jobs, _, _ = build_jobs(load_dataset(root), merge_conf(default_conf, {}, "eval"))
    blank = next(j for j in jobs if j.ref_key is not None and j.others).ref_key[1]
    path = root / "reference" / f"frames/{blank:06d}.png"
    cv2.imwrite(str(path), np.full_like(cv2.imread(str(path)), 127))
    r = evaluate(root, tmp_path / "out", {"progress": False, "delta_subset": 0, "panels": 12},
                 pipeline=BlankRefusingDetector())
    recs = [json.loads(x) for x in (tmp_path / "out" / "frames.jsonl").read_text().splitlines()]
    fell_back = [x for x in recs if x.get("reference") == blank]
    assert fell_back and all(x["status"] == "ok" and x["compared_with"] != str(blank) for x in fell_back)
    assert r["metrics"]["cannot_compare_frames"] == 1  # only the frame with no reference near it
    assert all((tmp_path / "out" / p).is_file() for p in r["panels"])  # drawn with the reference compared


class MethodDetector(DiffDetector):
    """The stand-in as a parallax-method pipeline: it records the ``method`` of every comparison, and its
    "homography method" adds ``loud`` false regions to every report (a room it cannot register)."""

    conf = {"method": "parallax"}

    def __init__(self, loud: int) -> None:
        super().__init__()
        self.loud = loud
        self.methods: list[str | None] = []

    def compare(self, ref_image, query_image, ref_feats=None, query_feats=None, delta=None, eps=None,
                method=None) -> Report:
        self.methods.append(method)
        rep = super().compare(ref_image, query_image, ref_feats, query_feats, delta)
        if method == "homography" and self.loud and rep.status == "ok":
            extra = Region(kind="added", source="change", bbox=(0, 0, 10, 10), score=1.0)
            rep = Report(status="ok", regions=list(rep.regions) + [extra] * self.loud, delta=rep.delta,
                         backend=rep.backend, image_size=rep.image_size)
        return rep

    def compare_traced(self, ref_image, query_image, ref_feats=None, query_feats=None, delta=None, method=None,
                       regions_needed=None):
        return self.compare(ref_image, query_image, ref_feats, query_feats, delta, method=method), None


def test_the_camera_method_is_chosen_on_the_clean_run_and_runs_every_comparison(tmp_path: Path) -> None:
    """The eval scores what the service runs: the method check on the reference run's calibration pairs, then
    every comparison of the camera (first reference, confirmation, Δ sweep, panels) by the chosen method."""
    root = make_runs_dataset(tmp_path / "ds")
    for loud, want in ((0, "homography"), (2, "")):
        det = MethodDetector(loud)
        out = tmp_path / f"out{loud}"
        r = evaluate(root, out, {"progress": False, "delta_subset": 2, "panels": 1}, pipeline=det)
        cal = r["calibration"]
        n = cal["method_pairs"]  # consecutive reference frames, every one compared here
        assert cal["method"] == want and n >= 3, cal["method_source"]
        assert cal["method_false"] == (0.0 if not loud else pytest.approx(loud, abs=0.5))
        assert det.methods[:n] == ["homography"] * n  # the check
        assert set(det.methods[n:]) == {want or None}  # every comparison after it
        name = want or "the preset's own"
        assert f"- method: **{name}**" in (out / "report.md").read_text()
    det = MethodDetector(0)
    r = evaluate(root, None, {"progress": False, "delta_subset": 0, "method_check": False}, pipeline=det)
    assert r["calibration"]["method"] == "" and set(det.methods) == {None}
    # a pipeline of another method (the paper's; DiffDetector has no ``conf``) is never checked or switched
    assert evaluate(root, None, {"progress": False, "delta_subset": 0}, pipeline=DiffDetector())["calibration"][
        "method"] == ""


def test_evaluate_pairs_mode(tmp_path: Path) -> None:
    root = make_pairs_dataset(tmp_path / "ds")
    r = evaluate(root, None, {"progress": False}, pipeline=DiffDetector())
    assert r["mode"] == "pairs" and r["frames_scored"] == 6 and r["frames_listed_unlabelled"] == 1
    assert "consecutive pairs' reference images" in r["delta_source"]
    assert r["metrics"]["object"]["f1"] >= 0.8


def test_bad_frames_are_listed_and_the_rest_scored(tmp_path: Path) -> None:
    root = make_runs_dataset(tmp_path / "ds")
    (root / "query_00/frames/000002.png").unlink()
    (root / "query_00/gt/000003.json").write_text("{oops")
    cv2.imwrite(str(root / "query_00/frames/000004.png"), np.zeros((10, 10, 3), np.uint8))
    r = evaluate(root, tmp_path / "out", {"progress": False, "delta_subset": 0, "panels": 0},
                 pipeline=DiffDetector())
    assert r["frames_scored"] == 9 and r["delta_sweep"] == []  # delta_subset 0: no sweep
    msgs = "\n".join(f"{p['path']}: {p['message']}" for p in r["problems"])
    assert "000002.png" in msgs and "image file is missing" in msgs
    assert "000003.json: ground truth is not valid JSON" in msgs
    assert "000004.png: image is 10×10 but camera.toml says" in msgs
    report = (tmp_path / "out/report.md").read_text()
    assert "000003.json" in report and "## Input problems (not scored)" in report


class CountingDetector(DiffDetector):
    """The stand-in, recording each comparison's keypoints per side and whether it is a confirmation's."""

    def __init__(self) -> None:
        super().__init__()
        self.sides: list[tuple[int, int, bool, float]] = []

    def compare(self, ref_image, query_image, ref_feats=None, query_feats=None, delta=None, regions_needed=None
                ) -> Report:
        self.sides.append((len(ref_feats), len(query_feats), regions_needed is not None,
                           float(np.min(query_feats.scores))))
        return super().compare(ref_image, query_image, ref_feats, query_feats, delta)

    def compare_traced(self, ref_image, query_image, ref_feats=None, query_feats=None, delta=None,
                       regions_needed=None):
        return self.compare(ref_image, query_image, ref_feats, query_feats, delta, regions_needed), None


def test_the_eval_confirms_at_the_strongest_keypoints_as_the_service_does(tmp_path: Path) -> None:
    """``confirm_keypoints`` (the service's): the confirmation's comparisons match the strongest n keypoints
    of each side, every other comparison all of them; 0: all; a bad value is an error naming the setting."""
    root = make_runs_dataset(tmp_path / "ds")
    for n in (40, 0):
        det = CountingDetector()
        evaluate(root, None, {"progress": False, "delta_subset": 0, "confirm_keypoints": n}, pipeline=det)
        firsts = [s for s in det.sides if not s[2]]
        seconds = [s for s in det.sides if s[2]]
        assert seconds and min(min(a, b) for a, b, _, _ in firsts) > 40  # confirmations ran; more points than n
        if n:
            assert all(a == b == n for a, b, _, _ in seconds)
            weakest_first = min(s[3] for s in firsts)
            assert min(s[3] for s in seconds) > weakest_first  # the weak points left out
        else:
            assert all(a > n and b > n for a, b, _, _ in seconds)
    with pytest.raises(ConfigError, match="confirm_keypoints"):
        evaluate(root, None, {"progress": False, "confirm_keypoints": -1}, pipeline=DiffDetector())
