"""Reader and writer of the fleetwatch dataset format (``docs/dataset.md``).

A dataset scores the same way whether the simulator or a real robot wrote it. Reading is strict about
what makes the whole dataset unusable (no ``dataset.toml``, an unreadable reference run) and lenient
about what spoils single frames or query runs: those become ``Problem`` entries, so an evaluation scores
what it can and lists the rest. Images and ground truth load lazily, one frame at a time.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import tomllib

from fleet.geometry import CameraModel, Pose, StampedPose, TumFormatError, interpolate, read_tum

log = logging.getLogger(__name__)

Mode = Literal["runs", "pairs"]
KINDS = ("added", "removed", "moved")


class DatasetError(ValueError):
    """Input that does not follow ``docs/dataset.md``; the message names the file (and line) at fault."""


@dataclass(frozen=True)
class Problem:
    """Something in the dataset that could not be used; the evaluation lists these instead of scoring."""

    path: str  # the file at fault
    message: str


@dataclass(frozen=True)
class GtBox:
    """One changed object in query-image pixels (``bbox`` x0, y0, x1, y1 with x1/y1 exclusive)."""

    id: int | str
    kind: str | None  # added | removed | moved | None (unknown)
    bbox: tuple[float, float, float, float]
    mask_path: Path | None = None
    world: tuple[float, float, float] | None = None
    size: str | None = None  # the exporter's size label, e.g. "small"
    textured: bool | None = None

    @property
    def area(self) -> float:
        return max(0.0, self.bbox[2] - self.bbox[0]) * max(0.0, self.bbox[3] - self.bbox[1])


@dataclass(frozen=True)
class GroundTruth:
    """The changed objects visible in one query frame; ``objects == []`` means change-free."""

    path: Path  # the JSON file
    frame: str
    objects: list[GtBox]
    attrs: dict[str, Any] = field(default_factory=dict)  # other top-level keys (e.g. nuisance tags)

    @property
    def change_free(self) -> bool:
        return not self.objects

    def load_mask(self, box: GtBox, image_size: tuple[int, int]) -> np.ndarray | None:
        """The object's boolean mask (H×W), or ``None`` when the JSON names none.

        Raises ``DatasetError`` when a named mask is missing, unreadable or of the wrong size.
        """
        if box.mask_path is None:
            return None
        m = load_image(box.mask_path, image_size, grayscale=True)
        return m > 0


@dataclass
class Run:
    """One pass of one camera: intrinsics, extrinsics, frames and the base trajectory."""

    dir: Path
    camera: CameraModel
    extrinsics: Pose  # base → camera
    frames: list[tuple[float, Path]]  # (stamp, absolute image path), time-sorted
    poses: list[StampedPose]  # base in map
    camera_name: str = "camera"
    missing: set[int] = field(default_factory=set)  # frame indices whose image file is absent

    @property
    def name(self) -> str:
        return self.dir.name

    def __len__(self) -> int:
        return len(self.frames)

    def camera_pose(self, i: int, max_gap: float = 1.0) -> Pose | None:
        """Camera pose in the map of frame ``i``: interpolate(poses, stamp) ∘ extrinsics, or ``None``."""
        base = interpolate(self.poses, self.frames[i][0], max_gap=max_gap)
        return None if base is None else base.compose(self.extrinsics)

    def image(self, i: int) -> np.ndarray:
        """BGR uint8 image of frame ``i``; ``DatasetError`` names the file when it is absent or wrong."""
        return load_image(self.frames[i][1], (self.camera.width, self.camera.height))

    def gt_path(self, i: int) -> Path:
        return self.dir / "gt" / (self.frames[i][1].stem + ".json")

    def ground_truth(self, i: int) -> GroundTruth | None:
        """Ground truth of frame ``i``; ``None`` when the frame is unlabelled (no JSON file)."""
        p = self.gt_path(i)
        if not p.exists():
            return None
        return read_ground_truth(p, self.dir)

    def frame_id(self, i: int) -> str:
        return f"{self.name}/{self.frames[i][1].name}"


@dataclass(frozen=True)
class Pair:
    """Pairs mode: a reference image, a query image and its ground truth (``None`` = unlabelled)."""

    reference: Path
    query: Path
    gt: Path | None
    line: int = 0  # line in pairs.txt, for messages

    def ground_truth(self, root: Path) -> GroundTruth | None:
        return None if self.gt is None else read_ground_truth(self.gt, root)


@dataclass
class Dataset:
    """A whole dataset: the reference run and query runs (runs mode) or explicit pairs (pairs mode)."""

    root: Path
    name: str
    mode: Mode
    reference: Run | None
    queries: list[Run]
    pairs: list[Pair]
    problems: list[Problem] = field(default_factory=list)


# ----------------------------------------------------------------------------------------------- reading


def load_image(path: Path, expected_size: tuple[int, int] | None = None, grayscale: bool = False) -> np.ndarray:
    """Read an image with OpenCV; a missing, unreadable or wrongly sized file is a ``DatasetError``."""
    from fleet import images

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: image file is missing")
    try:  # header checked before decoding (pixel cap): a bomb in a dataset is refused, not decoded
        img = images.read_file(path, grayscale=grayscale)
    except images.ImageError as e:
        raise DatasetError(f"{e} (PNG or JPEG expected)") from e
    if expected_size is not None:
        w, h = expected_size
        if img.shape[1] != w or img.shape[0] != h:
            raise DatasetError(
                f"{path}: image is {img.shape[1]}×{img.shape[0]} but camera.toml says {w}×{h}"
            )
    return img


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: file is missing") from e
    except OSError as e:
        raise DatasetError(f"{path}: cannot read ({e.strerror})") from e
    except tomllib.TOMLDecodeError as e:
        raise DatasetError(f"{path}: not valid TOML: {e}") from e


def _numbers(value: Any, n: int, where: str) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise DatasetError(f"{where}: expected a list of {n} numbers, got {value!r}")
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{where}: expected numbers, got {value!r}") from e
    if not all(math.isfinite(v) for v in out):
        raise DatasetError(f"{where}: non-finite value in {value!r}")
    return out


def read_camera(path: Path) -> tuple[str, CameraModel, Pose]:
    """``camera.toml`` → (name, intrinsics, base→camera extrinsics)."""
    raw = _read_toml(path)
    cam = raw.get("camera")
    if not isinstance(cam, dict):
        raise DatasetError(f"{path}: missing [camera] table (name, width, height, fx, fy, cx, cy)")
    try:
        model = CameraModel(
            width=int(cam["width"]), height=int(cam["height"]), fx=float(cam["fx"]), fy=float(cam["fy"]),
            cx=float(cam["cx"]), cy=float(cam["cy"]),
        )
    except KeyError as e:
        raise DatasetError(f"{path}: [camera] lacks {e.args[0]!r}") from e
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{path}: [camera] has a non-numeric value ({e})") from e
    if model.width <= 0 or model.height <= 0 or model.fx <= 0 or model.fy <= 0:
        raise DatasetError(f"{path}: [camera] has non-positive size or focal length")
    ext = raw.get("extrinsics", {})
    if not isinstance(ext, dict):
        raise DatasetError(f"{path}: [extrinsics] must be a table")
    pos = _numbers(ext.get("position", [0.0, 0.0, 0.0]), 3, f"{path}: extrinsics.position")
    q = np.asarray(_numbers(ext.get("orientation", [0.0, 0.0, 0.0, 1.0]), 4, f"{path}: extrinsics.orientation"))
    if np.linalg.norm(q) < 1e-9:
        raise DatasetError(f"{path}: extrinsics.orientation is a zero quaternion")
    q = q / np.linalg.norm(q)
    return str(cam.get("name", "camera")), model, Pose(pos, tuple(float(v) for v in q))


def read_frames(path: Path, run_dir: Path) -> list[tuple[float, Path]]:
    """``frames.txt``: ``timestamp path`` per line, time-sorted; paths relative to the run directory."""
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: file is missing") from e
    out: list[tuple[float, Path]] = []
    for n, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split(maxsplit=1)
        if len(parts) != 2:
            raise DatasetError(f"{path}:{n}: expected 'timestamp path', got {line!r}")
        try:
            stamp = float(parts[0])
        except ValueError as e:
            raise DatasetError(f"{path}:{n}: timestamp {parts[0]!r} is not a number") from e
        if out and stamp < out[-1][0]:
            raise DatasetError(f"{path}:{n}: timestamps out of order ({stamp} after {out[-1][0]})")
        out.append((stamp, run_dir / parts[1].strip()))
    return out


def read_run(run_dir: str | Path) -> tuple[Run, list[Problem]]:
    """Read one run directory. Fatal problems raise ``DatasetError``; missing frames become problems."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise DatasetError(f"{run_dir}: run directory is missing")
    name, camera, extrinsics = read_camera(run_dir / "camera.toml")
    frames = read_frames(run_dir / "frames.txt", run_dir)
    try:
        poses = read_tum(run_dir / "poses.txt")
    except TumFormatError as e:
        raise DatasetError(str(e)) from e
    problems: list[Problem] = []
    missing: set[int] = set()
    for i, (_, p) in enumerate(frames):
        if not p.is_file():
            missing.add(i)
            problems.append(Problem(str(p), "frame listed in frames.txt but the image file is missing"))
    run = Run(run_dir, camera, extrinsics, frames, poses, camera_name=name, missing=missing)
    return run, problems


def read_ground_truth(path: Path, root: Path) -> GroundTruth:
    """One ground-truth JSON; mask paths are relative to ``root`` (the run directory or DATASET/)."""
    try:
        raw = json.loads(Path(path).read_text())
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: ground-truth file is missing") from e
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: cannot read ground truth ({e})") from e
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: ground truth is not valid JSON ({e})") from e
    if not isinstance(raw, dict) or not isinstance(raw.get("objects"), list):
        raise DatasetError(f"{path}: ground truth must be an object with an 'objects' list")
    objects: list[GtBox] = []
    for k, o in enumerate(raw["objects"]):
        where = f"{path}: objects[{k}]"
        if not isinstance(o, dict):
            raise DatasetError(f"{where}: expected an object")
        if "bbox" not in o:
            raise DatasetError(f"{where}: 'bbox' is required")
        bbox = _numbers(o["bbox"], 4, f"{where}.bbox")
        if bbox[2] <= bbox[0] or bbox[3] <= bbox[1]:
            raise DatasetError(f"{where}.bbox {list(bbox)} is empty (need x1 > x0 and y1 > y0)")
        kind = o.get("kind")
        if kind is not None and kind not in KINDS:
            raise DatasetError(f"{where}.kind {kind!r} is not one of {', '.join(KINDS)}")
        world = o.get("world")
        objects.append(GtBox(
            id=o.get("id", k),
            kind=kind,
            bbox=bbox,  # type: ignore[arg-type]
            mask_path=(root / o["mask"]) if o.get("mask") else None,
            world=_numbers(world, 3, f"{where}.world") if world is not None else None,  # type: ignore[arg-type]
            size=o.get("size"),
            textured=o.get("textured"),
        ))
    attrs = {k: v for k, v in raw.items() if k not in ("frame", "objects")}
    return GroundTruth(Path(path), str(raw.get("frame", "")), objects, attrs)


def read_pairs(path: Path, root: Path) -> list[Pair]:
    """``pairs.txt``: ``reference_path query_path gt_path`` per line (``-`` = no ground truth)."""
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: file is missing (pairs mode needs it)") from e
    out: list[Pair] = []
    for n, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 3:
            raise DatasetError(f"{path}:{n}: expected 'reference_path query_path gt_path', got {line!r}")
        gt = None if parts[2] == "-" else root / parts[2]
        out.append(Pair(root / parts[0], root / parts[1], gt, n))
    return out


def load_dataset(root: str | Path) -> Dataset:
    """Read ``DATASET/`` (see ``docs/dataset.md``).

    Raises ``DatasetError`` for what makes the dataset unusable: no or bad ``dataset.toml``, an
    unreadable reference run, no ``pairs.txt`` in pairs mode. A query run that cannot be read and a
    frame whose image is missing are recorded in ``Dataset.problems`` and the rest is kept.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset directory is missing")
    meta_path = root / "dataset.toml"
    if not meta_path.is_file():
        raise DatasetError(f"{meta_path}: file is missing; every dataset needs one (see docs/dataset.md)")
    meta = _read_toml(meta_path)
    mode = meta.get("mode", "runs")
    if mode not in ("runs", "pairs"):
        raise DatasetError(f"{meta_path}: mode {mode!r} is not 'runs' or 'pairs'")
    name = str(meta.get("name", root.name))
    problems: list[Problem] = []
    if mode == "pairs":
        pairs = read_pairs(root / "pairs.txt", root)
        for p in pairs:
            for f in (p.reference, p.query):
                if not f.is_file():
                    problems.append(Problem(str(f), f"pairs.txt line {p.line}: image file is missing"))
        return Dataset(root, name, "pairs", None, [], pairs, problems)
    ref_name = meta.get("reference")
    if not isinstance(ref_name, str):
        raise DatasetError(f"{meta_path}: runs mode needs reference = \"DIR\" (the clean run)")
    queries = meta.get("queries", [])
    if not isinstance(queries, list) or not all(isinstance(q, str) for q in queries):
        raise DatasetError(f"{meta_path}: queries must be a list of run directory names")
    reference, ref_problems = read_run(root / ref_name)
    problems += ref_problems
    runs: list[Run] = []
    for q in queries:
        try:
            run, run_problems = read_run(root / q)
        except DatasetError as e:
            problems.append(Problem(str(root / q), f"query run not scored: {e}"))
            log.warning("query run %s not scored: %s", q, e)
            continue
        problems += run_problems
        runs.append(run)
    return Dataset(root, name, "runs", reference, runs, [], problems)


# ----------------------------------------------------------------------------------------------- writing


def _fmt(v: float) -> str:
    return repr(float(v))


def write_camera(path: Path, camera: CameraModel, extrinsics: Pose, name: str = "camera") -> None:
    c = camera
    text = (
        f'[camera]\nname = "{name}"\nwidth = {c.width}\nheight = {c.height}\n'
        f"fx = {_fmt(c.fx)}\nfy = {_fmt(c.fy)}\ncx = {_fmt(c.cx)}\ncy = {_fmt(c.cy)}\n\n"
        f"[extrinsics]\nposition = [{', '.join(_fmt(v) for v in extrinsics.position)}]\n"
        f"orientation = [{', '.join(_fmt(v) for v in extrinsics.orientation)}]\n"
    )
    Path(path).write_text(text)


def write_run(
    run_dir: str | Path,
    camera: CameraModel,
    extrinsics: Pose,
    frames: Sequence[tuple[float, str]],
    poses: Iterable[StampedPose],
    camera_name: str = "camera",
) -> Path:
    """Write ``camera.toml``, ``frames.txt`` (paths relative to the run) and ``poses.txt``.

    The caller writes the images themselves (and ground truth with ``write_ground_truth``).
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_camera(run_dir / "camera.toml", camera, extrinsics, camera_name)
    (run_dir / "frames.txt").write_text("".join(f"{s:.6f} {p}\n" for s, p in frames))
    # stamps with 6 decimals: ``fleet.geometry.write_tum``'s %.9g would round epoch stamps to whole seconds
    lines = ["# timestamp tx ty tz qx qy qz qw"] + [
        f"{p.stamp:.6f} " + " ".join(f"{v:.9g}" for v in (*p.pose.position, *p.pose.orientation)) for p in poses
    ]
    (run_dir / "poses.txt").write_text("\n".join(lines) + "\n")
    return run_dir


def write_ground_truth(path: str | Path, frame: str, objects: Sequence[dict[str, Any]], **attrs: Any) -> None:
    """Write one ground-truth JSON (``objects`` as in ``docs/dataset.md``; ``[]`` = change-free)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"frame": frame, "objects": list(objects), **attrs}))


def write_dataset_toml(
    root: str | Path, name: str, mode: Mode = "runs", reference: str | None = "reference",
    queries: Sequence[str] = (),
) -> None:
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    lines = [f"name = {json.dumps(name)}", f"mode = {json.dumps(mode)}"]
    if mode == "runs":
        lines += [f"reference = {json.dumps(reference)}", f"queries = {json.dumps(list(queries))}"]
    (root / "dataset.toml").write_text("\n".join(lines) + "\n")


def write_pairs(root: str | Path, pairs: Sequence[tuple[str, str, str | None]]) -> None:
    """Write ``pairs.txt``: paths relative to ``root``; ``None`` ground truth becomes ``-``."""
    Path(root, "pairs.txt").write_text("".join(f"{r} {q} {g or '-'}\n" for r, q, g in pairs))
