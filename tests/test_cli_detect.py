"""``fleetwatch detect`` as a user runs it (a subprocess): exit codes 0 / 1 / 2 and what it prints."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest

from detector.synth import make_pair


def detect(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fleetwatch", "detect", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("detect")
    p = make_pair("added", seed=0, size=(320, 240))
    paths = {"ref": d / "ref.png", "query": d / "query.png", "blank": d / "blank.png", "bad": d / "bad.png"}
    cv2.imwrite(str(paths["ref"]), p.ref)
    cv2.imwrite(str(paths["query"]), p.query)
    cv2.imwrite(str(paths["blank"]), np.full((240, 320, 3), 127, np.uint8))
    paths["bad"].write_bytes(paths["ref"].read_bytes()[:100])
    return {k: str(v) for k, v in paths.items()} | {"dir": d, "gt": p.boxes()[0]}


def test_detect_json_and_panel(files):
    panel = files["dir"] / "panel.png"
    r = detect(files["ref"], files["query"], "--backend", "sift", "--json", "--out", str(panel))
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["status"] == "ok" and rep["backend"] == "sift" and len(rep["regions"]) == 1
    x0, y0, x1, y1 = rep["regions"][0]["bbox"]
    gx0, gy0, gx1, gy1 = files["gt"]
    assert abs(x0 - gx0) < 15 and abs(y1 - gy1) < 15
    img = cv2.imread(str(panel))
    assert img is not None and img.shape[0] == 2 * 240 and img.shape[1] == 4 * 320


def test_detect_demo(tmp_path):
    r = detect("--demo", str(tmp_path / "demo"), "--backend", "orb")
    assert r.returncode == 0, r.stderr
    assert "demo pair written" in r.stdout
    assert re.search(r"^\s+added\s+bbox=", r.stdout, re.M), r.stdout  # the pasted object: a region of kind added
    assert (tmp_path / "demo" / "panel.png").exists() and (tmp_path / "demo" / "query.png").exists()


def test_detect_cannot_compare_exits_1(files):
    r = detect(files["ref"], files["blank"], "--backend", "sift")
    assert r.returncode == 1
    assert "cannot compare: too few keypoints in the query" in r.stdout


def test_detect_bad_input_exits_2(files, tmp_path, capsys):
    r = detect(files["ref"], files["bad"], "--backend", "sift")
    assert r.returncode == 2 and "bad.png: not a readable image" in r.stderr
    # the other bad inputs in-process (same code path, no interpreter start-up each)
    from fleetwatch.cli import main

    cal = tmp_path / "cal.json"
    cal.write_text("{not json")
    for args, msg in (
        ([files["ref"], str(tmp_path / "nope.png"), "--backend", "sift"], "nope.png: no such image file"),
        ([files["ref"], files["query"], "--backend", "sift", "--delta", "1.5"], "--delta must be in [0, 1)"),
        ([files["ref"], files["query"], "--backend", "surf"], "unknown backend 'surf'"),
        ([files["ref"], files["query"], "--backend", "sift", "--preset", "fast"], "unknown preset 'fast'"),
        ([files["ref"], files["query"], "--calibration", str(cal)], "cal.json is not a valid calibration"),
        ([files["ref"], files["query"], "--calibration", str(tmp_path / "none.json")], "cannot read calibration"),
        ([files["ref"]], "need REF and QUERY"),
    ):
        assert main(["detect", *args]) == 2, args
        assert msg in capsys.readouterr().err, args


def test_detect_uses_calibration(files, tmp_path, capsys):
    from detector.calibrate import Calibration, save_calibration
    from fleetwatch.cli import main

    cal = Calibration(camera="front", backend="sift", backend_settings={}, deltas=[0.0], curve=[1.0],
                      band_min=[1.0], band_max=[1.0], delta=0.3, n_pairs=4)
    path = tmp_path / "cal.json"
    save_calibration(cal, path)
    assert main(["detect", files["ref"], files["query"], "--calibration", str(path), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["delta"] == 0.3 and rep["backend"] == "sift"  # Δ and backend from the file
    assert main(["detect", files["ref"], files["query"], "--calibration", str(path), "--backend", "orb"]) == 2
    assert "is for backend 'sift', not 'orb'" in capsys.readouterr().err
    # the paper preset takes the camera's DBSCAN eps from the file and names what ran
    cal2 = Calibration(camera="front", backend="sift", backend_settings={}, deltas=[0.0], curve=[1.0],
                       band_min=[1.0], band_max=[1.0], delta=0.3, n_pairs=4, eps=6.25)
    save_calibration(cal2, path)
    main(["detect", files["ref"], files["query"], "--calibration", str(path), "--preset", "paper"])
    out = capsys.readouterr().out
    assert "components: sift standing in for SuperPoint + SuperGlue" in out and "eps 6.25 px" in out


def test_detect_weights_select_the_paper_stack_and_missing_files_are_named(files, tmp_path):
    r = detect(files["ref"], files["query"], "--preset", "paper", "--weights", str(tmp_path / "nowhere"))
    assert r.returncode == 2
    assert "superpoint_v1.pth" in r.stderr and "nowhere" in r.stderr
    r = detect(files["ref"], files["query"], "--backend", "sift", "--weights", str(tmp_path))
    assert r.returncode == 2 and "--weights is for backend superpoint-superglue" in r.stderr
