"""Every kind of source, opened from its string; and a simulated pass written to MCAP.

The sources live in the packages that own what they read — the simulator, run folders, cameras, ROS
bags and live ROS 2 robots in ``agents.sources``, recordings in ``store.mcap_source`` — and meet only
here, at the composition root, so neither package imports the other: the agent publishes a
``fleet.source.Source`` and the store writes one, whoever made it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from agents import sources as robot_sources
from fleet.config import CameraConf
from fleet.source import CameraSpec, Source, parse_source
from store import mcap_source, record


def open_source(spec: str, cameras: dict[str, CameraSpec] | None = None, pose_rate_hz: float = 20.0,
                progress: bool = False) -> Source:
    """Open any source string (``fleet.source`` has the grammar); ``SourceError`` names what is wrong.

    ``cameras`` (name → intrinsics, extrinsics, rate) is the robot's config: the simulator renders what
    those cameras would see. ``progress``: a bag shows a progress bar on stderr.
    """
    if parse_source(spec).kind == "mcap":
        return mcap_source.open_mcap(spec)
    return robot_sources.open_source(spec, cameras, pose_rate_hz, progress=progress)


def write_sim_run(path: str | Path, site: str, seed: int, robot_id: str, camera_conf: list[CameraConf],
                  kind: str = "reference", *, run_seed: int = 0, sim_path: str = "main", n_frames: int | None = None,
                  duration: float | None = None, pose_rate_hz: float = 20.0, nuisances: str | None = None,
                  encoding: str = "jpeg", jpeg_quality: int = 90, views: bool = True,
                  progress: Any = None, workers: int = 1) -> record.RecordCounts:
    """Write one simulated pass of sim site ``site`` (e.g. ``office``) for ``robot_id`` straight to MCAP.

    ``seed`` builds the site, ``run_seed`` the pass (noise, changes); ``sim_path`` is the route ("main",
    "second"). Frames are encoded as the agent would publish them, so a clean run exported here and one
    recorded from the bus are interchangeable for the store. Stamps are the simulator's clock.
    ``workers``: rendering processes (the frames are the same for any number; spawning them costs ~2 s,
    so it pays for a whole pass, not for a few frames).
    """
    cams = {c.name: (c.intrinsics, c.extrinsics, c.rate_hz) for c in camera_conf}
    src = robot_sources.SimSource(f"sim:{site}:seed={seed}:kind={kind}", site, seed=seed, kind=kind,
                                  run_seed=run_seed, path=sim_path, n_frames=n_frames, duration=duration,
                                  nuisances=nuisances, cameras=cams, pose_rate_hz=pose_rate_hz,
                                  render_workers=workers)
    meta = {"robot_id": robot_id, "kind": kind, "sim_site": site, "seed": str(seed), "run_seed": str(run_seed),
            "path": sim_path}
    total = sum(len(r) for r in src.runs.values())
    tell = None if progress is None else (lambda n: progress(n, total))  # (frames written, frames in the pass)
    with src:
        return record.write_run(path, src, robot_id, camera_conf, metadata=meta, encoding=encoding,
                                jpeg_quality=jpeg_quality, views=views, progress=tell)
