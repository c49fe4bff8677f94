"""Simulated inspection site: export datasets (``fleetwatch sim export``), list sites, preview a run."""

from __future__ import annotations

import argparse
import logging
import sys

logger = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="sim_command", metavar="ACTION")
    ex = sub.add_parser("export", help="render a reference run and query runs into a dataset (docs/dataset.md)")
    ex.add_argument("--site", default="office", help="site name (see `fleetwatch sim list`)")
    ex.add_argument("--seed", type=int, default=1, help="site seed (layout, materials, furniture)")
    ex.add_argument("--out", required=True, help="dataset directory to create (must be new or empty)")
    ex.add_argument("--queries", type=int, default=2, help="number of query runs")
    ex.add_argument("--frames", type=int, default=None, help="frames per run (default: one patrol loop)")
    ex.add_argument("--mode", choices=("runs", "pairs"), default="runs", help="dataset mode")
    ex.add_argument("--nuisances", default="mild", help="query nuisance preset: none, mild, hard")
    ex.add_argument("--width", type=int, default=None, help="image width (scales the default camera)")
    ex.add_argument("--added", type=int, default=None, help="objects added per query run (default 3)")
    ex.add_argument("--removed", type=int, default=None, help="objects removed per query run (default 1)")
    ex.add_argument("--moved", type=int, default=None, help="objects moved per query run (default 1)")
    sub.add_parser("list", help="list the named sites")
    pv = sub.add_parser("preview", help="write a contact sheet of a query run next to its reference")
    pv.add_argument("--site", default="office")
    pv.add_argument("--seed", type=int, default=1)
    pv.add_argument("--out", required=True, help="PNG file to write")
    pv.add_argument("--frames", type=int, default=40)
    pv.add_argument("--nuisances", default="mild")


def _camera(width: int | None):
    from agents.sim.runs import DEFAULT_CAMERA
    from fleet.geometry import CameraModel

    if width is None:
        return None
    if width < 32:
        raise ValueError(f"--width must be ≥ 32, got {width}")
    s = width / DEFAULT_CAMERA.width
    c = DEFAULT_CAMERA
    return CameraModel(width, round(c.height * s), c.fx * s, c.fy * s, c.cx * s, c.cy * s)


def _preview(args) -> int:
    import cv2
    import numpy as np

    from agents.sim.site import make_site

    site = make_site(args.site, args.seed)
    ref = site.run("reference", n_frames=args.frames)
    q = site.run("query", seed=1, n_frames=args.frames, nuisances=args.nuisances)
    rows = []
    for i in np.linspace(0, len(q) - 1, 6).astype(int):
        r, f = ref.frame(int(i)), q.frame(int(i))
        im = f.image.copy()
        for g in f.gt:
            col = {"added": (0, 255, 0), "removed": (0, 0, 255), "moved": (255, 0, 255)}[g.kind]
            cv2.rectangle(im, g.bbox[:2], (g.bbox[2] - 1, g.bbox[3] - 1), col, 2)
        rows.append(np.hstack([r.image, im]))
    if not cv2.imwrite(args.out, np.vstack(rows)):
        print(f"fleetwatch sim preview: cannot write {args.out}", file=sys.stderr)
        return 1
    print(args.out)
    return 0


def run(args) -> int:
    from agents.sim.site import SITES

    if args.sim_command == "list":
        for name, spec in SITES.items():
            print(f"{name}\t{spec.grid[0]}x{spec.grid[1]} rooms of {spec.room[0]}x{spec.room[1]} m")
        return 0
    if args.sim_command not in ("export", "preview"):
        print("fleetwatch sim: choose an action: export, list, preview", file=sys.stderr)
        return 2
    if args.site not in SITES:
        print(f"fleetwatch sim: unknown site {args.site!r} (valid: {', '.join(sorted(SITES))})", file=sys.stderr)
        return 2
    try:
        if args.sim_command == "preview":
            return _preview(args)
        from agents.sim.export import export_dataset

        changes = {k: getattr(args, k) for k in ("added", "removed", "moved") if getattr(args, k) is not None}
        if any(v < 0 for v in changes.values()):
            raise ValueError("--added/--removed/--moved must be ≥ 0")
        out = export_dataset(args.site, args.seed, args.out, queries=args.queries, frames=args.frames,
                             mode=args.mode, nuisances=args.nuisances, changes=changes or None,
                             camera=_camera(args.width))
    except (ValueError, FileExistsError, OSError) as e:
        print(f"fleetwatch sim {args.sim_command}: {e}", file=sys.stderr)
        return 2
    print(out)
    return 0
