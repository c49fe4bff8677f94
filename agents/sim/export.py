"""Write simulator runs as a dataset in the format of ``docs/dataset.md`` (runs or pairs mode).

Layout written::

    OUT/dataset.toml            name, mode, reference = "reference", queries = ["query_00", ...]
    OUT/reference/              camera.toml, frames.txt, poses.txt (TUM, base in map), frames/NNNNNN.png
    OUT/query_KK/               the same, plus gt/NNNNNN.json for every frame (``"objects": []`` when the
                                frame is change-free) and gt/NNNNNN_<id>.png instance masks (0/255)
    OUT/pairs.txt               pairs mode only: "reference_path query_path gt_path" per query frame

In pairs mode each query frame is paired with the reference frame whose *true* camera pose is nearest
(within 1 m and 30°, as ``fleet.toml``'s reference limits); query frames with none are left out.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from agents.sim.runs import SimRun
from agents.sim.site import make_site
from fleet.geometry import CameraModel, Pose, write_tum

logger = logging.getLogger(__name__)

PAIR_MAX_DISTANCE_M = 1.0
PAIR_MAX_ANGLE_DEG = 30.0


def _toml_list(v) -> str:
    return "[" + ", ".join(repr(float(x)) for x in v) + "]"


def write_camera_toml(path: Path, camera: CameraModel, extrinsics: Pose, name: str = "front") -> None:
    text = (
        "[camera]\n"
        f'name = "{name}"\n'
        f"width = {int(camera.width)}\nheight = {int(camera.height)}\n"
        f"fx = {float(camera.fx)!r}\nfy = {float(camera.fy)!r}\ncx = {float(camera.cx)!r}\ncy = {float(camera.cy)!r}\n"
        "\n[extrinsics]\n"
        f"position = {_toml_list(extrinsics.position)}\n"
        f"orientation = {_toml_list(extrinsics.orientation)}\n"
    )
    path.write_text(text)


def write_run(run: SimRun, run_dir: Path, with_gt: bool) -> list[Pose]:
    """Render every frame of ``run`` into ``run_dir``; returns the true camera poses (for pairing)."""
    (run_dir / "frames").mkdir(parents=True, exist_ok=True)
    if with_gt:
        (run_dir / "gt").mkdir(exist_ok=True)
    write_camera_toml(run_dir / "camera.toml", run.camera, run.extrinsics)
    write_tum(run_dir / "poses.txt", run.poses)
    lines, poses = [], []
    for fr in run.frames():
        stem = f"{fr.index:06d}"
        rel = f"frames/{stem}.png"
        if not cv2.imwrite(str(run_dir / rel), fr.image):
            raise OSError(f"cannot write {run_dir / rel}")
        lines.append(f"{fr.stamp:.6f} {rel}")
        poses.append(fr.true_camera_pose)
        if with_gt:
            objects = []
            for g in fr.gt:
                mask_rel = f"gt/{stem}_{g.id}.png"
                cv2.imwrite(str(run_dir / mask_rel), g.mask.astype(np.uint8) * 255)
                objects.append({"id": g.id, "kind": g.kind, "bbox": list(g.bbox), "mask": mask_rel,
                                "world": [round(v, 4) for v in g.world], "size": g.size, "textured": g.textured})
            (run_dir / "gt" / f"{stem}.json").write_text(json.dumps({"frame": rel, "objects": objects}) + "\n")
    (run_dir / "frames.txt").write_text("\n".join(lines) + "\n")
    return poses


def export_dataset(site: str, seed: int, out: str | Path, queries: int = 2, frames: int | None = None,
                   mode: str = "runs", nuisances: Mapping[str, Any] | str | None = "mild",
                   changes: Mapping[str, Any] | None = None, camera: CameraModel | None = None,
                   extrinsics: Pose | None = None) -> Path:
    """Render a reference run and ``queries`` query runs of ``site``/``seed`` into the dataset ``out``."""
    if mode not in ("runs", "pairs"):
        raise ValueError(f"mode must be 'runs' or 'pairs', got {mode!r}")
    if queries < 1:
        raise ValueError(f"need at least one query run, got {queries}")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out}: directory exists and is not empty; choose a new --out")
    s = make_site(site, seed)
    # every run is set up (cheap: frames render lazily) before anything is written, so a bad option leaves
    # no half-written dataset behind
    ref = s.run("reference", seed=0, n_frames=frames, camera=camera, extrinsics=extrinsics)
    qs = [s.run("query", seed=k + 1, n_frames=frames, changes=changes, nuisances=nuisances, camera=camera,
                extrinsics=extrinsics) for k in range(queries)]
    out.mkdir(parents=True, exist_ok=True)
    logger.info("writing reference run (%d frames)", len(ref))
    ref_poses = write_run(ref, out / "reference", with_gt=False)
    names, pairs = [], []
    for k, q in enumerate(qs):
        name = f"query_{k:02d}"
        logger.info("writing %s (%d frames, %d changes)", name, len(q), len(q.changes))
        q_poses = write_run(q, out / name, with_gt=True)
        names.append(name)
        if mode == "pairs":
            pairs += _pairs(ref_poses, q_poses, name)
    toml = (f'name = "sim-{site}-seed{seed}"\nmode = "{mode}"\nreference = "reference"\n'
            f"queries = [{', '.join(repr(n).replace(chr(39), chr(34)) for n in names)}]\n")
    (out / "dataset.toml").write_text(toml)
    if mode == "pairs":
        (out / "pairs.txt").write_text("\n".join(pairs) + "\n")
    return out


def _pairs(ref_poses: list[Pose], q_poses: list[Pose], qname: str) -> list[str]:
    from fleet.index import KeyframeIndex

    index = KeyframeIndex(ref_poses)
    lines = []
    for i, p in enumerate(q_poses):
        best = index.query(p, PAIR_MAX_DISTANCE_M, PAIR_MAX_ANGLE_DEG, top_k=1)
        if not best:
            logger.info("%s frame %d: no reference frame within %.1f m / %.0f°; not paired", qname, i,
                        PAIR_MAX_DISTANCE_M, PAIR_MAX_ANGLE_DEG)
            continue
        lines.append(f"reference/frames/{best[0].index:06d}.png {qname}/frames/{i:06d}.png {qname}/gt/{i:06d}.json")
    return lines
