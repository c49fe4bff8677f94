"""Self-calibration of Δ: the knee, determinism, fallbacks, the file format, the CLI, DBSCAN's eps."""

from __future__ import annotations

import json
import warnings

import cv2
import numpy as np
import pytest

from detector.calibrate import (
    DELTAS,
    CalibrationError,
    calibrate,
    dbscan_eps,
    find_knee,
    load_calibration,
    plot_calibration,
    save_calibration,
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


def test_knee_of_a_constructed_curve():
    """Flat until Δ = 0.5, then a steep rise: the knee is 0.5. Flat or falling curves have none."""
    x = DELTAS
    bend = np.where(x <= 0.5, 1 + 0.05 * x, 1.025 + 4 * (x - 0.5))
    assert find_knee(x, bend) == pytest.approx(0.5)
    # the same bend after an initial dip (wrong matches removed first) and with a degenerate tail
    dipped = bend.copy()
    dipped[0] = 3.0
    dipped[-1] = np.nan
    assert find_knee(x, dipped) == pytest.approx(0.5)
    assert find_knee(x, np.ones(10)) is None
    assert find_knee(x, 1 - x) is None
    assert find_knee(x[:2], bend[:2]) is None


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
    assert "no knee" in cal.fallback and cal.delta == sift.default_delta
    assert any("no knee" in str(x.message) for x in w)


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
    assert "Δ* =" in capsys.readouterr().out
    assert load_calibration(out).camera == "front" and plot.exists()
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("frames/000.png frames/001.png\nframes/001.png\n")
    assert main(args[:1] + [str(pairs)] + args[2:]) == 2
    assert "pairs.txt:2: expected 'ref_path query_path'" in capsys.readouterr().err
    assert main(args[:1] + [str(tmp_path / "nope")] + args[2:]) == 2
    assert "no such folder" in capsys.readouterr().err
    (d / "001.png").write_bytes(b"not a png")
    assert main(args) == 2
    assert "001.png: not a readable image" in capsys.readouterr().err
