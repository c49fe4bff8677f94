"""Self-calibration of Δ: the knee, determinism, fallbacks, the file format, the CLI, DBSCAN's eps."""

from __future__ import annotations

import json
import warnings

import cv2
import numpy as np
import pytest

from detector.calibrate import (
    DELTAS,
    METHOD_MAX_FALSE,
    CalibrationError,
    MethodCheck,
    calibrate,
    check_method,
    curve_shape,
    dbscan_eps,
    find_knee,
    load_calibration,
    plot_calibration,
    save_calibration,
    search_start,
    synthetic_shift,
    with_method,
)
from detector.features import get_backend
from detector.synth import shifted_sequence


@pytest.fixture(scope="module")
def sift():
    return get_backend("sift", {"max_keypoints": 600})


@pytest.fixture(scope="module")
def frames():
    return shifted_sequence(5, size=(320, 240), scene="chelsea", seed=1)


def test_sweep_is_the_papers():
    assert len(DELTAS) == 10 and DELTAS[0] == 0.0 and DELTAS[-1] == 0.9
    np.testing.assert_allclose(np.diff(DELTAS), 0.1)


# The paper's calibration figure: mean cv/mp per Δ = 0.0 … 0.9 and the Δ* the paper reports.
PAPER_CURVES = {
    "L515": ([0.0032752, 0.0032503, 0.0032552, 0.0032647, 0.0033126, 0.0033897, 0.0035278, 0.0037416,
              0.0039905, 0.0046723], 0.6),
    "RGB camera 1": ([0.0035139, 0.0035436, 0.0035541, 0.0035529, 0.0037000, 0.0038702, 0.0044817,
                      0.0048061, 0.0054194, 0.0062179], 0.5),
    "RGB camera 2": ([0.0037516, 0.0038290, 0.0038319, 0.0037313, 0.0038372, 0.0039635, 0.0045655,
                      0.0051103, 0.0063846, 0.0084903], 0.5),
}


@pytest.mark.parametrize("name", list(PAPER_CURVES))
def test_knee_of_the_papers_published_curves(name):
    curve, paper_delta = PAPER_CURVES[name]
    assert curve_shape(curve) == ""
    assert find_knee(DELTAS, curve) == pytest.approx(paper_delta)


def test_knee_of_a_constructed_curve():
    """Flat until Δ = 0.5, then a steep rise: the knee is 0.5. Flat, noisy or falling curves have none."""
    x = DELTAS
    bend = np.where(x <= 0.5, 1 + 0.05 * x, 1.025 + 4 * (x - 0.5))
    assert find_knee(x, bend) == pytest.approx(0.5)
    with_gap = bend.copy()
    with_gap[-1] = np.nan  # no pair kept 3 matches at Δ = 0.9
    assert find_knee(x, with_gap) == pytest.approx(0.5)
    # a steep falling start (SIFT at Δ = 0 keeps every wrong match) is skipped; the paper's small dips are not
    dipped = bend.copy()
    dipped[:2] = (3.0, 1.6)
    assert search_start(dipped) == 2 and find_knee(x, dipped) == pytest.approx(0.5)
    assert search_start(PAPER_CURVES["RGB camera 2"][0]) == 0
    assert find_knee(x, np.ones(10)) is None
    assert find_knee(x, 1 - x) is None
    assert "does not rise" in curve_shape(1 - x)
    assert find_knee(x[:2], bend[:2]) is None
    with pytest.raises(CalibrationError, match="10 Δ values but 9"):
        find_knee(x, bend[:9])


def test_flat_tolerance_means_something():
    """Relative noise of 1e-7 (or 0.3 %) on a constant curve is flat, not a knee at an arbitrary Δ."""
    rng = np.random.default_rng(3)
    for rel in (1e-7, 3e-3):
        noisy = 0.004 * (1 + rel * rng.standard_normal(10))
        assert "flat" in curve_shape(noisy)
        assert find_knee(DELTAS, noisy) is None
    # a bend smaller than the pairs' own scatter is noise: 4 pairs, each ±30 % around a 3 % bend
    bend = np.where(DELTAS <= 0.5, 1.0, 1.0 + 0.1 * (DELTAS - 0.5))
    rows = bend * (1 + 0.3 * rng.standard_normal((4, 10)))
    assert "noise" in curve_shape(bend, rows)
    assert curve_shape(bend, bend * (1 + 1e-4 * rng.standard_normal((4, 10)))) == ""


def test_calibration_is_deterministic_and_lands_on_the_bend(sift, frames):
    pairs = list(zip(frames[:-1], frames[1:], strict=True))
    a = calibrate(sift, pairs, camera="cam0")
    b = calibrate(sift, pairs, camera="cam0")
    assert a == b
    assert a.fallback == "" and a.n_pairs == 4 and a.backend == "sift"
    assert a.backend_settings["max_keypoints"] == 600
    assert a.delta == find_knee(a.deltas, a.curve)
    y = np.array([np.nan if v is None else v for v in a.curve])
    k = a.deltas.index(a.delta)
    lo = int(np.nanargmin(y))
    assert lo < k < 9
    # SIFT at Δ = 0 keeps every wrong match: the steep falling start is skipped and recorded
    assert a.knee_from == a.deltas[lo] > 0
    # where it bends: the curve rises much faster after Δ* than between its minimum and Δ*
    slope_before = (y[k] - y[lo]) / (k - lo)
    slope_after = np.nanmax(np.diff(y[k:]))
    assert slope_after > 3 * slope_before
    lo_band = np.array([np.nan if v is None else v for v in a.band_min])
    hi_band = np.array([np.nan if v is None else v for v in a.band_max])
    ok = np.isfinite(y)
    assert (lo_band[ok] <= y[ok] + 1e-12).all() and (y[ok] <= hi_band[ok] + 1e-12).all()


def test_features_input_equals_image_input(sift, frames):
    pairs = list(zip(frames[:-1], frames[1:], strict=True))
    feats = [sift.extract(f) for f in frames]
    a = calibrate(sift, pairs, camera="c")
    b = calibrate(sift, list(zip(feats[:-1], feats[1:], strict=True)), camera="c")
    assert a.curve == b.curve and a.delta == b.delta


def test_too_few_usable_pairs_falls_back_with_reason(sift, frames):
    blank = np.full((240, 320, 3), 90, np.uint8)
    with pytest.warns(UserWarning, match="usable pair"):
        cal = calibrate(sift, [(frames[0], frames[1]), (blank, blank)], camera="c")
    assert cal.n_pairs == 1 and "only 1 usable pair" in cal.fallback
    assert cal.delta == sift.default_delta
    with pytest.raises(CalibrationError, match="no frame pairs"):
        calibrate(sift, [], camera="c")


def test_flat_curve_falls_back(sift, monkeypatch, frames):
    import detector.calibrate as cal_mod

    monkeypatch.setattr(cal_mod, "pair_scores", lambda *a, **k: np.ones(len(DELTAS)))
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        cal = calibrate(sift, [(frames[0], frames[1])] * 3, camera="c")
    assert "flat" in cal.fallback and cal.delta == sift.default_delta
    assert any("flat" in str(x.message) for x in w)


def test_save_load_and_bad_files(sift, frames, tmp_path):
    cal = calibrate(sift, list(zip(frames[:-1], frames[1:], strict=True)), camera="front")
    path = tmp_path / "cal.json"
    save_calibration(cal, path)
    assert load_calibration(path) == cal
    assert json.loads(path.read_text())["delta"] == cal.delta
    with pytest.raises(CalibrationError, match="cannot read calibration file .*missing.json"):
        load_calibration(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"camera": "x"}')
    with pytest.raises(CalibrationError, match="bad.json is not a valid calibration"):
        load_calibration(bad)
    bad.write_text(path.read_text().replace(f'"delta": {cal.delta}', '"delta": 3.0'))
    with pytest.raises(CalibrationError, match="outside"):
        load_calibration(bad)
    png = tmp_path / "curve.png"
    plot_calibration(cal, png)
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 200


def test_dbscan_eps_from_k_distance_knee():
    rng = np.random.default_rng(0)
    clusters = np.concatenate([rng.normal(c, 3.0, (40, 2)) for c in ((100, 100), (300, 200))])
    noise = rng.uniform(0, 640, (15, 2))
    eps = dbscan_eps(np.concatenate([clusters, noise]), k=5)
    assert 2.0 < eps < 60.0  # above the clusters' spacing, below the noise's
    assert dbscan_eps(clusters[:4], k=5, fallback=17.0) == 17.0
    assert dbscan_eps(np.zeros((20, 2)), k=5, fallback=9.0) == 9.0


def test_cli_calibrate(tmp_path, frames, capsys):
    from fleetwatch.cli import main

    d = tmp_path / "frames"
    d.mkdir()
    for i, f in enumerate(frames[:3]):
        cv2.imwrite(str(d / f"{i:03d}.png"), f)
    out, plot = tmp_path / "cal.json", tmp_path / "cal.png"
    args = ["calibrate", str(d), "--camera", "front", "--backend", "sift", "--out", str(out), "--plot", str(plot)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "Δ* =" in printed and "DBSCAN eps = " in printed
    assert "pairs (consecutive files of the folder 'frames'): 000.png → 001.png, 001.png → 002.png" in printed
    cal = load_calibration(out)
    assert cal.camera == "front" and plot.exists() and cal.eps is not None and len(cal.pairs) == 2
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("frames/000.png frames/001.png\nframes/001.png\n")
    assert main(args[:1] + [str(pairs)] + args[2:]) == 2
    assert "pairs.txt:2: expected 'ref_path query_path'" in capsys.readouterr().err
    assert main(args[:1] + [str(tmp_path / "nope")] + args[2:]) == 2
    assert "no such folder" in capsys.readouterr().err
    (d / "001.png").write_bytes(b"not a png")
    assert main(args) == 2
    assert "001.png: not a readable image" in capsys.readouterr().err


def test_calibrated_eps_gives_no_cluster_on_a_change_free_sim_pair():
    """eps once per camera (mean of the clean frames' k-distance knees), stored with Δ: a change-free
    simulated pair (a query run at the reference's poses, nothing changed) then has no DBSCAN cluster,
    where the per-frame knee of the query's own unmatched points finds some on the same pair."""
    from agents.sim import make_site
    from detector.homography import dbscan as _dbscan
    from detector.pipeline import Pipeline
    from fleet.geometry import CameraModel

    cam = CameraModel(width=320, height=240, fx=250.0, fy=250.0, cx=160.0, cy=120.0)
    site = make_site("office", 1)
    ref = site.run("reference", n_frames=12, camera=cam)
    query = site.run("query", seed=3, n_frames=12, camera=cam, changes="none", nuisances="none")
    frames = [ref.frame(i).image for i in range(12)]
    pipe = Pipeline("paper", backend="orb", conf={"segmenter": None})
    cal = calibrate(pipe.backend, list(zip(frames[:-1], frames[1:], strict=True)), camera="front")
    assert cal.eps is not None and cal.eps_fallback == "" and len(cal.eps_per_image) >= 6
    assert cal.eps == pytest.approx(np.mean(cal.eps_per_image), rel=1e-3)
    pipe.conf["eps"] = cal.eps
    report, trace = pipe.compare_traced(frames[0], query.frame(0).image, delta=cal.delta)
    assert report.status == "ok" and report.n_matches > 20
    assert [r for r in report.regions if r.source == "cluster"] == []
    unmatched = trace.query_kp[~trace.query_matched]
    per_frame = dbscan_eps(unmatched, k=5)
    assert len(set(_dbscan(unmatched, per_frame, 5)) - {-1}) >= 1


def test_calibration_file_version_3_and_old_files(sift, frames, tmp_path):
    cal = calibrate(sift, list(zip(frames[:-1], frames[1:], strict=True)), camera="front",
                    pair_names=["a → b"] * 4, pair_rule="consecutive frames")
    assert cal.version == 3 and cal.eps is not None and cal.pairs == ["a → b"] * 4
    assert cal.method == "" and cal.method_false is None  # the method check is the caller's (it needs a pipeline)
    checked = with_method(cal, MethodCheck("homography", 0.25, 4, "quiet"))
    path = tmp_path / "v3.json"
    save_calibration(checked, path)
    assert load_calibration(path).method == "homography" and load_calibration(path).method_pairs == 4
    path = tmp_path / "v1.json"
    old = json.loads(msgspec_json(cal))
    for k in ("knee_from", "pair_rule", "pairs", "eps", "eps_per_image", "eps_min_pts", "eps_fallback", "method",
              "method_false", "method_pairs", "method_why"):
        old.pop(k)
    old["version"] = 1
    path.write_text(json.dumps(old))
    v1 = load_calibration(path)
    assert v1.version == 1 and v1.delta == cal.delta and v1.eps is None and v1.pairs == [] and v1.method == ""
    old["version"] = 7
    path.write_text(json.dumps(old))
    with pytest.raises(CalibrationError, match="version 7 is not one this fleetwatch reads"):
        load_calibration(path)


def msgspec_json(obj) -> str:
    import msgspec

    return msgspec.json.encode(obj).decode()


def test_pairs_are_chosen_by_pose_else_consecutive():
    """Sideways translation or pure yaw by pose first; a run that only drives forward gets frames i, i+1."""
    from scipy.spatial.transform import Rotation

    from detector.calibrate import choose_pairs, pair_motion
    from fleet.geometry import OPTICAL_FROM_BASE_FORWARD, Pose

    cam = OPTICAL_FROM_BASE_FORWARD  # optical frame of a camera looking along the base's x axis

    def pose(x: float, y: float, yaw_deg: float = 0.0) -> Pose:
        return Pose.from_rt(Rotation.from_euler("z", yaw_deg, degrees=True) * cam, (x, y, 1.0))

    forward = [pose(0.1 * i, 0.0) for i in range(8)]
    pairs, rule = choose_pairs(forward, 4)
    assert rule.startswith("pairs of frames i, i+1") and "0 pose-chosen" in rule
    assert len(pairs) == 4 and all(j == i + 1 for i, j in pairs)
    sideways = [pose(0.0, -0.1 * i) for i in range(8)]  # moving along the camera's x (right) axis
    assert pair_motion(0, 1, sideways[0], sideways[1]).kind == "sideways"
    pairs, rule = choose_pairs(sideways, 4)
    assert "chosen by pose (sideways" in rule and len(pairs) == 4
    turning = [pose(0.0, 0.0, 5.0 * i) for i in range(8)]  # turning in place
    m = pair_motion(0, 1, turning[0], turning[1])
    assert m.kind == "yaw" and m.rot_deg == pytest.approx(5.0)
    assert pair_motion(0, 6, turning[0], turning[6]).kind == ""  # 30°: too far for a shifted pair
    assert "yaw" in choose_pairs(turning, 4)[1]
    pairs, _ = choose_pairs(forward, 0, usable=[i != 3 for i in range(8)])
    assert (2, 3) not in pairs and (3, 4) not in pairs and len(pairs) == 5
    assert "no pose" in choose_pairs([None] * 4, 3)[1]


def test_synthetic_shift_is_exact():
    img = np.arange(48 * 64, dtype=np.uint8).reshape(48, 64)
    a, b = synthetic_shift(img, 8)
    assert a.shape == b.shape == (48, 56) and np.array_equal(a[:, 8:], b[:, :-8])
    with pytest.raises(CalibrationError, match="shift 40 px"):
        synthetic_shift(img, 40)


def test_cli_calibrate_chooses_the_method_as_the_store_does_and_detect_uses_it(tmp_path, frames, capsys):
    """`fleetwatch calibrate` runs the store's method check on the clean frames, and `fleetwatch detect
    --calibration` compares by its outcome: one camera gets one method whichever way it is calibrated."""
    from fleetwatch.cli import main

    d = tmp_path / "frames"
    d.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(d / f"{i:03d}.png"), f)
    out = tmp_path / "cal.json"
    args = ["calibrate", str(d), "--camera", "front", "--backend", "sift", "--out", str(out)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    cal = load_calibration(out)
    # a planar scene slid sideways: the homography method stays quiet over its 4 consecutive pairs
    assert cal.method == "homography" and cal.method_pairs == 4 and cal.method_false <= METHOD_MAX_FALSE
    assert "consecutive files of the folder 'frames'" in cal.method_why
    assert "method: homography (the homography method reported" in printed
    assert main(["detect", str(d / "000.png"), str(d / "002.png"), "--calibration", str(out)]) == 0
    assert f"method: homography (the camera's calibration {out})" in capsys.readouterr().out
    # turned off, or a preset whose method is never switched: nothing chosen, nothing printed
    for extra in (["--no-method-check"], ["--preset", "paper"]):
        assert main(args + extra) == 0
        assert "method:" not in capsys.readouterr().out
        assert load_calibration(out).method == "" and load_calibration(out).method_why == "", extra
    assert main(args + ["--preset", "fast"]) == 2
    assert "unknown preset 'fast'" in capsys.readouterr().err


def test_cli_calibrate_a_clean_run_chooses_pairs_by_pose(tmp_path, capsys):
    """A run in the dataset format: pairs by the documented rule (here the camera slides sideways)."""
    from test_dataset import make_runs_dataset

    from fleetwatch.cli import main

    root = make_runs_dataset(tmp_path / "ds")
    out = tmp_path / "cal.json"
    assert main(["calibrate", str(root / "reference"), "--camera", "front", "--backend", "orb",
                 "--out", str(out), "--max-pairs", "4"]) == 0
    printed = capsys.readouterr().out
    assert "pairs (pairs chosen by pose (sideways" in printed
    cal = load_calibration(out)
    assert len(cal.pairs) == 4 and "sideways" in cal.pair_rule


def _report(n_regions: int, status: str = "ok"):
    from fleet.report import Region, Report

    return Report(status, regions=[Region(kind="added", source="change", bbox=(0, 0, 8, 8), score=1.0)] * n_regions)


def test_method_check_takes_the_homography_method_only_where_it_is_quiet_on_the_clean_run():
    pairs = [(i, i + 1) for i in range(6)]

    def quiet(a, b):  # one false region over six clean pairs
        return _report(1 if a == 2 else 0)

    chk = check_method(quiet, pairs)
    assert chk.method == "homography" and chk.pairs == 6 and chk.false_per_pair == pytest.approx(1 / 6)
    assert "used" in chk.why
    # a real room: the homography method flags depth edges and lighting on every clean pair
    chk = check_method(lambda a, b: _report(4), pairs)
    assert chk.method == "" and chk.false_per_pair == 4.0 and "preset's method" in chk.why
    # the bound (issue 8's ≤ 0.5 false alarms per change-free frame) is inclusive and configurable
    assert METHOD_MAX_FALSE == 0.5
    assert check_method(lambda a, b: _report(a % 2), pairs).method == "homography"  # 3 over 6 pairs: 0.5
    assert check_method(lambda a, b: _report(1), pairs).method == ""
    assert check_method(lambda a, b: _report(1), pairs, max_false=1.0).method == "homography"

    # pairs it cannot compare (no overlap) or that fail do not count; too few left → the preset's method
    def sparse(a, b):
        if a == 0:
            raise RuntimeError("undecodable keyframe")
        return _report(0, "ok" if a in (1, 2) else "cannot_compare")

    chk = check_method(sparse, pairs)
    assert chk.method == "" and chk.pairs == 2 and chk.false_per_pair is None and "compared 2" in chk.why
    # several pairs at once (the store's first start) count the same
    assert check_method(sparse, pairs, workers=3) == chk
    assert check_method(quiet, pairs, workers=2) == check_method(quiet, pairs)


def test_method_pairs_take_a_revisits_baseline_not_the_recording_rate():
    from scipy.spatial.transform import Rotation

    from detector.calibrate import method_pairs
    from fleet.geometry import Pose

    def run(step_m: float, n: int, yaw_deg: float = 0.0) -> list:
        return [Pose((i * step_m, 0.0, 1.0), tuple(Rotation.from_euler("z", i * yaw_deg, degrees=True).as_quat()))
                for i in range(n)]

    # 20 Hz at 0.6 m/s: frames 3 cm apart, where one homography explains any room → pairs 4 frames apart
    pairs, rule = method_pairs(run(0.03, 40), 0)
    assert pairs and all(j - i == 4 for i, j in pairs) and "0.1–0.3 m apart" in rule
    assert len(method_pairs(run(0.03, 40), 5)[0]) == 5  # spread over the run
    # 1 Hz: frames 0.5 m apart, wider than a revisit → none, and the check keeps the preset's method
    assert method_pairs(run(0.5, 20), 0)[0] == []
    # turning 15° per frame → none; two robots' runs are never paired across
    assert method_pairs(run(0.1, 20, yaw_deg=15.0), 0)[0] == []
    groups = ["a"] * 5 + ["b"] * 5
    pairs, _ = method_pairs(run(0.1, 10), 0, groups=groups)
    assert pairs and all(groups[i] == groups[j] for i, j in pairs)
    # no poses (pairs-mode datasets): consecutive frames
    pairs, rule = method_pairs([None] * 6, 0)
    assert pairs == [(i, i + 1) for i in range(5)] and "no poses" in rule
