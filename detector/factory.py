"""The detector pipeline as ``fleet.toml`` configures it, built in one place.

Shared by the store (reference features, calibration) and the detector service (query features,
comparison), so both sides extract features the same way.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from detector.pipeline import Pipeline
    from fleet.config import FleetConfig


def build_pipeline(conf: FleetConfig, backend: str | None = None, threads: int | None = None) -> Pipeline:
    """The pipeline for ``backend`` (default: the configured one) with fleet.toml's preset and settings;
    the ``[detector.backend_conf]`` table applies to the configured backend only. ``[detector] device``
    reaches every backend that runs on torch (its own ``device`` setting, when given, wins); ``threads``
    (a worker process's one thread) replaces the backend's."""
    from detector.features import backend_spec, get_backend
    from detector.pipeline import Pipeline
    from detector.runtime import resolve_device

    name = backend or conf.detector.backend
    backend_conf = dict(conf.backend_conf()) if name == conf.detector.backend else {}
    device = resolve_device(conf.detector.device)  # "cuda" without CUDA: a clear error, before any model loads
    module, cls = backend_spec(name).cls.split(":")
    defaults = getattr(getattr(importlib.import_module(module), cls), "default_conf", {})
    if "device" in defaults:
        backend_conf.setdefault("device", device)
    if threads is not None and "threads" in defaults:
        backend_conf["threads"] = int(threads)
    return Pipeline(conf.detector.preset, conf.detector.pipeline or None, get_backend(name, backend_conf or None))

