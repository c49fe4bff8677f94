"""``fleetwatch eval`` through the console script, with the real pipeline, in both dataset modes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from test_dataset import make_pairs_dataset, make_runs_dataset

from fleetwatch.cli import main


def _eval(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "fleetwatch", "eval", *args, "--no-progress"],
                          capture_output=True, text=True, env=env, timeout=300)


def test_missing_dataset_toml_exits_nonzero_naming_the_file(tmp_path: Path, capsys) -> None:
    assert main(["eval", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'dataset.toml'}: file is missing" in err


def test_no_usable_reference_frame_exits_nonzero(tmp_path: Path, capsys) -> None:
    root = make_runs_dataset(tmp_path / "ds", n_ref=3, n_query=3)
    for f in (root / "reference/frames").iterdir():
        f.unlink()
    assert main(["eval", str(root), "--no-progress"]) == 2
    assert "no reference frame has both an image and a pose" in capsys.readouterr().err


@pytest.mark.parametrize("mode", ["runs", "pairs"])
def test_eval_cli_end_to_end(tmp_path: Path, mode: str) -> None:
    root = make_runs_dataset(tmp_path / "ds") if mode == "runs" else make_pairs_dataset(tmp_path / "ds")
    out = tmp_path / "report"
    # runs mode with the default preset's own (learned) backend, pairs mode with SIFT to keep the test short
    backend = [] if mode == "runs" else ["--backend", "sift"]
    p = _eval(str(root), "--out", str(out), "--limit", "8", "--sweep", "1", "--panels", "2", "--threads", "1",
              *backend)
    assert p.returncode == 0, p.stderr
    assert "object P/R/F1" in p.stdout and str(out / "report.md") in p.stdout
    m = json.loads((out / "metrics.json").read_text())
    n = 8 if mode == "runs" else 6  # --limit 8 of 12 query frames; pairs mode has 6 labelled pairs
    assert m["mode"] == mode and m["frames_scored"] == n and m["preset"] == "default"
    from detector.presets import DEFAULT_CONF

    assert m["backend"] == (DEFAULT_CONF["backend"] if mode == "runs" else "sift")
    assert m["metrics"]["frames"] == n and "object" in m["trivial_full_frame"]
    assert m["timings_ms"]["compare_total"]["n"] >= 1 and m["peak_rss_mb"] > 0
    report = (out / "report.md").read_text()
    assert "## Definitions" in report and "trivial full-frame box" in report
    assert len(m["delta_sweep"]) == 10 and (out / "f1_vs_delta.png").is_file()


def test_eval_paper_preset_names_its_stand_ins(tmp_path: Path) -> None:
    """Without SuperPoint/SuperGlue or Mask R-CNN weights the paper preset runs stand-ins, and says so in
    the CLI line, report.md and metrics.json; its eps is the camera's calibrated one."""
    root = make_runs_dataset(tmp_path / "ds")
    out = tmp_path / "report"
    p = _eval(str(root), "--preset", "paper", "--backend", "sift", "--out", str(out), "--limit", "4",
              "--sweep", "0", "--panels", "0", "--threads", "1")
    assert p.returncode == 0, p.stderr
    stand_in = "sift standing in for SuperPoint + SuperGlue (no SuperPoint/SuperGlue weights named)"
    assert f"components: {stand_in}" in p.stdout
    m = json.loads((out / "metrics.json").read_text())
    assert m["components"].startswith(stand_in) and "standing in for Mask R-CNN" in m["components"]
    assert f"eps {m['calibration']['eps']:.2f} px" in m["components"]
    assert f"components that ran: {stand_in}" in (out / "report.md").read_text()


def test_eval_weights_options_are_checked(tmp_path: Path, capsys) -> None:
    root = make_runs_dataset(tmp_path / "ds", n_ref=3, n_query=3)
    assert main(["eval", str(root), "--backend", "sift", "--weights", str(tmp_path)]) == 2
    assert "--weights is for backend superpoint-superglue, not sift" in capsys.readouterr().err
    assert main(["eval", str(root), "--segmenter", "regions", "--maskrcnn-weights", str(tmp_path / "m.pth")]) == 2
    assert "--maskrcnn-weights is for segmenter maskrcnn, not regions" in capsys.readouterr().err
    # the paper's matcher is selected by naming its weights; a folder without them is a clear error
    assert main(["eval", str(root), "--preset", "paper", "--weights", str(tmp_path), "--no-progress"]) == 2
    assert "superpoint_v1.pth" in capsys.readouterr().err
