"""A simulated inspection site: the robot, the demo, the tests and every quality number run on it.

Usage::

    from agents.sim import make_site

    site = make_site("office", seed=1)              # SITES: office, office-dim, demo, warehouse, plant
    ref = site.run("reference")                     # the clean patrol (one loop, 5 Hz camera, 20 Hz poses)
    q = site.run("query", seed=3, changes={"added": 4, "removed": 1, "moved": 1}, nuisances="hard")
    q.camera, q.extrinsics                          # CameraModel; base → camera Pose (OpenCV optical frame)
    q.poses                                         # list[StampedPose]: reported (noisy) base poses in map
    for frame in q.frames():                        # rendered on demand; frame(i) is order-independent
        frame.stamp, frame.image, frame.gt, frame.true_camera_pose, frame.index

``Site.run(kind="reference"|"query", seed=0, changes=None, nuisances=None, camera=None, extrinsics=None,
n_frames=None, cam_rate_hz=5.0, pose_rate_hz=20.0, path="main", start_m=0.0, speed_mps=0.5, t0=None)``:

- ``changes`` (query runs): a dict merged into ``DEFAULT_CHANGES`` (counts of added / removed / moved
  objects, size classes, share of textureless ones, ...), or ``"none"`` for a nuisance-only run. Changes
  are placed ahead of the robot along the part of the path the run covers; the last
  ``clear_fraction`` of the run stays change-free.
- ``nuisances``: a preset name in ``NUISANCE_PRESETS`` ("none", "mild", "hard") or a dict merged into
  ``DEFAULT_NUISANCES`` (path deviation, localisation noise, lighting, exposure, noise, blur).
  Reference runs default to "none" (a camera still has noise and blur), query runs to "mild".
- ``camera``/``extrinsics``: default 640×480, f = 500 px, camera 0.2 m ahead and 1.2 m up looking forward,
  as in ``fleet.toml``; pass another ``CameraModel`` for a different FOV or resolution.
- ``path``: "main" (the patrol loop) or "second" (the same loop, starting half-way round — robot r2 of
  the demo), or a list of (x, y) waypoints. Every path of a site overlaps the reference's "main" loop.
- ``t0``: start time; reference runs start at ``REFERENCE_EPOCH``, query runs ``3600·(1 + seed)`` s later.

Frames: ``SimFrame(stamp, image: H×W×3 BGR uint8, gt: list[GtObject], true_camera_pose: Pose, index)``;
``GtObject(id, kind: added|removed|moved, bbox (x0, y0, x1, y1) exclusive, mask: bool H×W,
world (x, y, z), size: small|medium|large, textured: bool)``. Ground-truth rules are in
``agents.sim.runs``; objects with fewer than ``MIN_VISIBLE_PX`` = 150 visible pixels are not listed.

Object ids: 1…n_rooms are a room's walls, floor and ceiling; site objects count from 1000; added objects
and the new place of moved objects from 5000 (a moved object's old place keeps its site id).
``SimRun.render(i)`` gives the noise-free radiance, object-id buffer and depth of frame ``i``;
``SimRun.changes`` lists the ``Change`` records (kind, object, old object); an explicit list of them may
be passed as ``changes=`` instead of a dict.
Datasets: ``agents.sim.export.export_dataset`` / ``fleetwatch sim export`` (docs/dataset.md).
"""

from __future__ import annotations

from typing import Any

_EXPORTS = {
    "make_site": "agents.sim.site", "Site": "agents.sim.site", "SITES": "agents.sim.site",
    "SimRun": "agents.sim.runs", "SimFrame": "agents.sim.runs", "GtObject": "agents.sim.runs",
    "DEFAULT_CHANGES": "agents.sim.runs", "DEFAULT_NUISANCES": "agents.sim.runs",
    "NUISANCE_PRESETS": "agents.sim.runs", "MIN_VISIBLE_PX": "agents.sim.runs",
    "DEFAULT_CAMERA": "agents.sim.runs", "DEFAULT_EXTRINSICS": "agents.sim.runs",
    "REFERENCE_EPOCH": "agents.sim.runs", "Change": "agents.sim.runs", "added_object": "agents.sim.runs",
    "export_dataset": "agents.sim.export",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    """Lazy re-exports: importing ``agents.sim`` (e.g. for ``fleetwatch --help``) loads no OpenCV."""
    if name not in _EXPORTS:
        raise AttributeError(f"module 'agents.sim' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(_EXPORTS[name]), name)
