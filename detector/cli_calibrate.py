"""Self-calibrate the match threshold Δ for one camera: ``fleetwatch calibrate FRAMES --camera NAME``.

FRAMES is a folder of consecutive frames from a slow horizontal pan (sorted by file name; each frame and
the next form a shifted pair), or a text file with one pair per line, ``ref_path query_path`` (relative
to the file's folder; ``#`` starts a comment). Writes the calibration JSON (``--out``) and, with
``--plot``, the paper's figure. Exit codes: 0 calibrated (also with a documented fallback Δ),
2 bad input or configuration.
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


def list_pairs(source: str | Path) -> list[tuple[Path, Path]]:
    """The frame pairs of a folder (consecutive files) or a pairs file; bad input raises ValueError."""
    src = Path(source)
    if src.is_dir():
        frames = sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if len(frames) < 2:
            raise ValueError(f"{src}: need at least 2 image files ({', '.join(IMAGE_SUFFIXES)}), found {len(frames)}")
        return list(zip(frames[:-1], frames[1:], strict=True))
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
        return pairs
    raise ValueError(f"{src}: no such folder or pairs file")


def run(args: argparse.Namespace) -> int:
    import warnings

    from detector.calibrate import CalibrationError, calibrate, plot_calibration, save_calibration
    from detector.features import FeatureError, get_backend
    from detector.pipeline import read_image
    from fleet.conf import ConfigError

    def fail(msg: str) -> int:
        print(f"fleetwatch calibrate: {msg}", file=sys.stderr)
        return 2

    try:
        pairs = list_pairs(args.frames)
    except ValueError as e:
        return fail(str(e))
    if args.max_pairs > 0:
        pairs = pairs[: args.max_pairs]
    try:
        backend = get_backend(args.backend)
    except ImportError as e:
        return fail(f"backend {args.backend!r} is not available here: {e}")
    except ConfigError as e:
        return fail(f"configuration error: {e}")
    cache: dict[Path, object] = {}

    def features(path: Path):
        # consecutive pairs share frames: extract each frame once
        if path not in cache:
            if len(cache) > 4:
                cache.clear()
            cache[path] = backend.extract(read_image(path))
        return cache[path]

    def gen():
        for a, b in pairs:
            yield features(a), features(b)

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            cal = calibrate(backend, gen(), camera=args.camera, progress=True, total=len(pairs))
    except FeatureError as e:
        return fail(str(e))
    except CalibrationError as e:
        return fail(str(e))
    for w in caught:
        print(f"fleetwatch calibrate: warning: {w.message}", file=sys.stderr)
    out = Path(args.out or f"calibration-{args.camera}.json")
    try:
        save_calibration(cal, out)
        if args.plot:
            plot_calibration(cal, args.plot)
    except OSError as e:
        return fail(f"cannot write {e.filename}: {e.strerror}")
    how = f"fallback ({cal.fallback})" if cal.fallback else "knee"
    print(f"camera {cal.camera}, backend {cal.backend}: Δ* = {cal.delta:g} ({how}) from {cal.n_pairs} pairs → {out}")
    return 0
