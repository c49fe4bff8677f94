"""Self-calibrate Δ and DBSCAN's eps for one camera: ``fleetwatch calibrate FRAMES --camera NAME``.

FRAMES is one of
- a clean run in the dataset format (``docs/dataset.md``: ``frames.txt``, ``poses.txt``, ``camera.toml``):
  its pairs are chosen by ``detector.calibrate.choose_pairs`` (sideways / yaw by pose, else frames
  i, i + 1);
- a folder of consecutive frames, e.g. a slow horizontal pan (sorted by file name; each frame and the next
  form a pair);
- a text file with one pair per line, ``ref_path query_path`` (relative to the file's folder; ``#``
  starts a comment): the user's own shifted pairs, used as given.
Then, as the store does at its first start, the camera's comparison method is chosen on the same clean
frames (``detector.calibrate.check_method``: the homography method where it reports at most
``METHOD_MAX_FALSE`` regions per clean pair, else the preset's): a run's pairs a revisit's baseline apart
by pose (``method_pairs``), a folder's consecutive files, a pairs file's pairs. ``fleetwatch detect
--calibration`` then compares by that method, so the CLI and the fleet decide the same way for one camera;
``--no-method-check`` skips it (only the parallax method is ever switched, so ``homography`` and ``paper`` are
not checked).
Writes the calibration JSON (``--out``) and, with ``--plot``, the paper's figure; prints Δ*, eps, the
method and the pairs used. Exit codes: 0 calibrated (also with a documented fallback), 2 bad input or
configuration.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("frames", help="folder of consecutive frames, or a text file of 'ref query' pairs")
    parser.add_argument("--camera", required=True, help="camera name recorded in the calibration")
    parser.add_argument("--backend", default="xfeat-lighterglue", help="keypoint backend (default xfeat-lighterglue)")
    parser.add_argument("--out", metavar="FILE", help="calibration JSON to write (default calibration-CAMERA.json)")
    parser.add_argument("--plot", metavar="PNG", help="write the cv/mp curve with its knee")
    parser.add_argument("--max-pairs", type=int, default=0, help="use at most this many pairs (0 = all)")
    parser.add_argument("--preset", default="default",
                        help="pipeline preset whose comparison method is checked (default 'default')")
    parser.add_argument("--no-method-check", action="store_true",
                        help="do not choose the camera's comparison method on the clean frames")
    parser.add_argument("--method-pairs", type=int, default=12,
                        help="clean pairs the method check compares at most (default 12, as the store)")


def list_pairs(source: str | Path, max_pairs: int = 0, for_method: bool = False) -> tuple[list[tuple[Path, Path]], str]:
    """The frame pairs of a run, a folder (consecutive files) or a pairs file, and how they were chosen.

    ``for_method``: the method check's pairs instead of Δ's — a run's by ``method_pairs`` (a revisit's
    baseline apart), a folder's and a pairs file's the same as for Δ. Bad input raises ValueError naming the
    file."""
    from detector.calibrate import choose_pairs, method_pairs
    from fleet.dataset import DatasetError, read_run

    src = Path(source)
    if src.is_dir() and (src / "frames.txt").is_file():
        try:
            run, problems = read_run(src)
        except DatasetError as e:
            raise ValueError(f"{src}: not a readable run: {e}") from e
        poses = [run.camera_pose(i) for i in range(len(run))]
        usable = [i not in run.missing for i in range(len(run))]
        chosen, rule = (method_pairs(poses, max_pairs, usable) if for_method
                        else choose_pairs(poses, max_pairs, usable=usable))
        if not chosen and not for_method:
            raise ValueError(f"{src}: no pair of frames to calibrate from ({len(run)} frames)")
        return [(run.frames[i][1], run.frames[j][1]) for i, j in chosen], f"{rule} of the run {src.name!r}"
    pairs, rule = _listed_pairs(src)
    return (pairs[:max_pairs] if max_pairs > 0 else pairs), rule


def _listed_pairs(src: Path) -> tuple[list[tuple[Path, Path]], str]:
    if src.is_dir():
        frames = sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if len(frames) < 2:
            raise ValueError(f"{src}: need at least 2 image files ({', '.join(IMAGE_SUFFIXES)}), found {len(frames)}")
        return list(zip(frames[:-1], frames[1:], strict=True)), f"consecutive files of the folder {src.name!r}"
    if src.is_file():
        try:
            text = src.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise ValueError(f"{src}: cannot read pairs file: {e}") from e
        pairs = []
        for n, line in enumerate(text.splitlines(), 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.split()
            if len(parts) != 2:
                raise ValueError(f"{src}:{n}: expected 'ref_path query_path', got {line!r}")
            pairs.append((src.parent / parts[0], src.parent / parts[1]))
        if not pairs:
            raise ValueError(f"{src}: no pairs listed")
        return pairs, f"the pairs listed in {src.name}"
    raise ValueError(f"{src}: no such folder or pairs file")


def run(args: argparse.Namespace) -> int:
    import warnings

    from detector.calibrate import (
        CalibrationError,
        calibrate,
        check_camera_method,
        plot_calibration,
        save_calibration,
        switches_method,
        with_method,
    )
    from detector.features import FeatureError
    from detector.pipeline import Pipeline, read_image
    from detector.presets import resolve_conf
    from fleet.conf import ConfigError

    def fail(msg: str) -> int:
        print(f"fleetwatch calibrate: {msg}", file=sys.stderr)
        return 2

    try:  # before anything slow: a typo in the preset is said first
        resolve_conf(args.preset)
    except ConfigError as e:
        return fail(str(e))
    try:
        pairs, rule = list_pairs(args.frames, args.max_pairs)
    except ValueError as e:
        return fail(str(e))
    try:  # the pipeline's own backend: Δ is calibrated on what the comparisons will run
        pipe = Pipeline(preset=args.preset, backend=args.backend)
    except ImportError as e:
        return fail(f"backend {args.backend!r} is not available here: {e}")
    except (ConfigError, FeatureError) as e:
        return fail(f"configuration error: {e}")
    check = not args.no_method_check and switches_method(pipe)
    mpairs, mrule = list_pairs(args.frames, args.method_pairs, for_method=True) if check else ([], "")
    backend = pipe.backend
    cache: dict[Path, tuple[object, object]] = {}

    def loaded(path: Path):
        # consecutive pairs share frames: read and extract each frame once
        if path not in cache:
            if len(cache) > 4:
                cache.clear()
            img = read_image(path)
            cache[path] = (img, pipe.extract(img))
        return cache[path]

    def gen():
        for a, b in pairs:
            yield loaded(a)[1], loaded(b)[1]

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            cal = calibrate(backend, gen(), camera=args.camera, progress=True, total=len(pairs),
                            pair_names=[f"{a.name} → {b.name}" for a, b in pairs], pair_rule=rule)
    except FeatureError as e:
        return fail(str(e))
    except CalibrationError as e:
        return fail(str(e))
    for w in caught:
        print(f"fleetwatch calibrate: warning: {w.message}", file=sys.stderr)
    if check:  # as the store does at its first start
        cal = with_method(cal, check_camera_method(pipe, mpairs, mrule, loaded, cal.delta, cal.eps))
    out = Path(args.out or f"calibration-{args.camera}.json")
    try:
        save_calibration(cal, out)
        if args.plot:
            plot_calibration(cal, args.plot)
    except OSError as e:
        return fail(f"cannot write {e.filename}: {e.strerror}")
    print(summary(cal, out))
    return 0


def summary(cal, out: Path) -> str:
    """What ``fleetwatch calibrate`` prints: Δ* and how it was found, eps, and the pairs used."""
    how = f"fallback: {cal.fallback}" if cal.fallback else "knee"
    if cal.knee_from and not cal.fallback:
        how += f", sought from Δ = {cal.knee_from:g} after the curve's falling start"
    eps = (f"DBSCAN eps = {cal.eps:.2f} px (mean of {len(cal.eps_per_image)} clean frames' k-distance knees, "
           f"minPts {cal.eps_min_pts})" if not cal.eps_fallback else
           f"DBSCAN eps = {cal.eps:.2f} px (fallback: {cal.eps_fallback})")
    shown = ", ".join(cal.pairs[:8]) + (f", … ({len(cal.pairs)} in all)" if len(cal.pairs) > 8 else "")
    return "\n".join([
        f"camera {cal.camera}, backend {cal.backend}: Δ* = {cal.delta:g} ({how}) from {cal.n_pairs} usable pairs",
        eps,
        *([f"method: {cal.method or 'of the preset'} ({cal.method_why})"] if cal.method_why else []),
        f"pairs ({cal.pair_rule}): {shown}",
        f"→ {out}",
    ])
