"""The detector pipeline as ``fleet.toml`` configures it, built in one place.

Shared by the store (reference features, calibration) and the detector service (query features,
comparison), so both sides extract features the same way.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from detector.pipeline import Pipeline
    from fleet.config import FleetConfig


def build_pipeline(conf: FleetConfig, backend: str | None = None) -> Pipeline:
    """The pipeline for ``backend`` (default: the configured one) with fleet.toml's preset and settings;
    the ``[detector.backend_conf]`` table applies to the configured backend only."""
    from detector.features import get_backend
    from detector.pipeline import Pipeline

    name = backend or conf.detector.backend
    backend_conf = conf.backend_conf() if name == conf.detector.backend else None
    return Pipeline(conf.detector.preset, conf.detector.pipeline or None, get_backend(name, backend_conf))
