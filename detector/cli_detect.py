"""Compare a query image with a reference image: ``fleetwatch detect REF QUERY`` (or ``--demo DIR``).

Prints the regions found (or the report as JSON with ``--json``) and optionally writes the paper-style
panel of every step (``--out panel.png``). Exit codes: 0 compared (with or without anomalies),
1 cannot compare (the reason is printed), 2 bad input or configuration (message on stderr).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("ref", nargs="?", help="reference image (PNG/JPEG)")
    parser.add_argument("query", nargs="?", help="query image (PNG/JPEG)")
    parser.add_argument("--demo", metavar="DIR", nargs="?", const="fleetwatch-demo",
                        help="generate a synthetic pair with a pasted object into DIR (default ./fleetwatch-demo) "
                             "and run on it")
    parser.add_argument("--demo-kind", choices=["added", "removed", "none"], default="added",
                        help="change in the demo pair (default added)")
    parser.add_argument("--backend", help="keypoint backend (default: the preset's, xfeat-lighterglue)")
    parser.add_argument("--preset", default="default", help="pipeline preset: default | homography | paper")
    parser.add_argument("--calibration", metavar="FILE",
                        help="calibration JSON from `fleetwatch calibrate` (sets Δ, eps and the comparison method)")
    parser.add_argument("--delta", type=float, help="match threshold Δ (overrides the calibration)")
    parser.add_argument("--weights", metavar="DIR",
                        help="folder with superpoint_v1.pth and superglue_{indoor,outdoor}.pth (backend "
                             "superpoint-superglue; the paper preset uses it when this is given)")
    parser.add_argument("--maskrcnn-weights", metavar="FILE",
                        help="COCO state dict of torchvision's maskrcnn_resnet50_fpn (segmenter maskrcnn)")
    parser.add_argument("--segmenter", help="segmenter: regions | maskrcnn (default: the preset's)")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument("--out", metavar="PANEL.png", help="write the step-by-step panel image")


def _fail(msg: str) -> int:
    print(f"fleetwatch detect: {msg}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    import cv2
    import msgspec

    from detector.calibrate import CalibrationError, load_calibration
    from detector.features import FeatureError
    from detector.pipeline import Pipeline, read_image
    from fleet.conf import ConfigError

    if args.demo is not None:
        if args.ref or args.query:
            return _fail("give either REF QUERY or --demo DIR, not both")
        from detector.synth import make_pair

        out = Path(args.demo)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            return _fail(f"cannot create demo folder {out}: {e.strerror or e}")
        pair = make_pair(args.demo_kind, seed=0)
        ref_path, query_path = out / "reference.png", out / "query.png"
        cv2.imwrite(str(ref_path), pair.ref)
        cv2.imwrite(str(query_path), pair.query)
        for i, m in enumerate(pair.masks):
            cv2.imwrite(str(out / f"gt_{pair.kinds[i]}_{i}.png"), m.astype("uint8") * 255)
        print(f"demo pair written to {out}/ (ground truth {pair.kinds[0] if pair.kinds else 'none'}: "
              f"{pair.boxes()[0] if pair.masks else 'no change'})")
        args.ref, args.query = str(ref_path), str(query_path)
        if args.out is None:
            args.out = str(out / "panel.png")
    if not args.ref or not args.query:
        return _fail("need REF and QUERY images (or --demo DIR)")
    conf: dict = {}
    method = ""  # the camera's comparison method from its calibration (detector.calibrate.check_method)
    if args.calibration:
        try:
            cal = load_calibration(args.calibration)
        except CalibrationError as e:
            return _fail(str(e))
        conf["delta"] = cal.delta
        if cal.eps is not None:
            conf["eps"] = cal.eps  # the camera's DBSCAN eps, calibrated once (calibration version ≥ 2)
        method = cal.method  # version ≥ 3; "" = the preset's own (the paper preset never switches)
        if args.backend is None:
            args.backend = cal.backend
        elif args.backend != cal.backend:
            return _fail(f"calibration {args.calibration} is for backend {cal.backend!r}, not {args.backend!r}")
    if args.delta is not None:
        if not 0 <= args.delta < 1:
            return _fail(f"--delta must be in [0, 1), got {args.delta}")
        conf["delta"] = args.delta
    if args.segmenter:
        conf["segmenter"] = args.segmenter
    if args.weights:
        if args.backend is None and args.preset == "paper":
            args.backend = "superpoint-superglue"  # the paper's stack when its weights are given
        if args.backend != "superpoint-superglue":
            return _fail(f"--weights is for backend superpoint-superglue, not {args.backend or 'the default'}")
        conf["backend_conf"] = {"weights_dir": args.weights}
    if args.maskrcnn_weights:
        conf["segmenter"] = conf.get("segmenter", "maskrcnn")
        conf["segmenter_conf"] = {"weights": args.maskrcnn_weights}
    try:
        images = [read_image(p) for p in (args.ref, args.query)]
    except FeatureError as e:
        return _fail(str(e))
    try:
        pipe = Pipeline(preset=args.preset, conf=conf or None, backend=args.backend)
    except (ConfigError, FeatureError) as e:
        return _fail(f"configuration error: {e}")
    report, trace = pipe.compare_traced(images[0], images[1], method=method or None)
    print(f"components: {pipe.components}", file=sys.stderr if args.json else sys.stdout)
    if method and pipe.conf["method"] == "parallax":
        print(f"method: {method} (the camera's calibration {args.calibration})",
              file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(msgspec.json.format(report.to_json(), indent=2).decode())
    elif report.status == "ok":
        print(f"{len(report.regions)} region(s); {report.n_matches} matches, {report.n_inliers} inliers, "
              f"Δ={report.delta:g}, backend {report.backend}, compare {report.timings_ms.get('compare', 0):.0f} ms")
        for r in report.regions:
            print(f"  {r.kind:8s} bbox={r.bbox} score={r.score:.2f} source={r.source}"
                  + (f" label={r.label}" if r.label else ""))
        if report.unseen:  # the service asks the next reference about these (detector.compare)
            print(f"{len(report.unseen)} change(s) this reference cannot tell: every test held but its view of "
                  "their surroundings (not reported; a second reference would decide)")
            for r in report.unseen:
                print(f"  unseen   bbox={r.bbox} score={r.score:.2f}")
    else:
        print(f"cannot compare: {report.reason}")
    if args.out:
        from detector.panel import save_panel

        try:
            save_panel(args.out, images[0], images[1], report, trace)
        except OSError as e:
            return _fail(str(e))
        print(f"panel written to {args.out}", file=sys.stderr if args.json else sys.stdout)
    return 0 if report.status == "ok" else 1
