"""Instance segmentation of the query inside the overlap: the paper's Mask R-CNN step, pluggable.

A segmenter turns a BGR image and a region of interest into ``Instance`` masks. The pipeline's instance
rule then keeps instances whose keypoints are mostly unmatched. Segmenters by name (``SEGMENTERS``):

- ``regions`` (default, weights-free, class-agnostic): graph-based segmentation (Felzenszwalb) of a
  downscaled image, or SLIC superpixels, or a marker watershed on the colour gradient. Chosen by the
  measurements in the module's report (felzenszwalb at ¼ scale: ~11 ms at 640×480 on this CPU).
- ``maskrcnn``: COCO Mask R-CNN (torchvision) — ``detector.maskrcnn:MaskRCNNSegmenter``; labels are COCO
  classes. Needs torchvision and its weights.

OpenCV's graph segmentation (``cv2.ximgproc``) lives in the contrib build, not in the headless wheel we
depend on, so it is not offered.

Measured (2026-12-13, this 2-core machine under load, 640×480): felzenszwalb 343 ms at full scale,
64 ms at ½, 11 ms at ¼; SLIC 202 / 51 / 13 ms; marker watershed 13 / 3 / 0.7 ms. On generated pairs (ORB,
4 scenes × 3 seeds × added/removed/none) the default preset scored object F1 0.98 with no segmenter and
0.52 / 0.24 / 0.31 with felzenszwalb / SLIC / watershed segments (each object split into fragments that
all pass the rule); the paper preset scored F1 0.02 / 0.003 / 0.004 with 45 / 90 / 74 false alarms per
change-free pair. Hence ``felzenszwalb`` at ¼ scale as the ``regions`` default, and no segmenter in the
pipeline's default preset.
"""

from __future__ import annotations

import importlib
import logging
from typing import Any, ClassVar, Protocol, runtime_checkable

import cv2
import msgspec
import numpy as np

from fleet.conf import ConfigError, merge_conf

log = logging.getLogger(__name__)


class Instance(msgspec.Struct):
    """One segment: bool mask (H×W, query pixels), class label where known, segmenter confidence."""

    mask: np.ndarray
    label: str | None = None
    score: float = 1.0


@runtime_checkable
class Segmenter(Protocol):
    name: str

    def segment(self, image_bgr: np.ndarray, roi: np.ndarray | tuple[int, int, int, int] | None = None
                ) -> list[Instance]:
        """Instances of ``image_bgr`` (H×W×3 uint8 BGR) inside ``roi``; masks are bool H×W of the full image.

        ``roi``: a bool H×W mask, a box (x0, y0, x1, y1) exclusive, or None for the whole image.
        """
        ...




def roi_mask(roi: np.ndarray | tuple[int, int, int, int] | None, shape: tuple[int, int]) -> np.ndarray:
    """A bool H×W mask from any ``roi`` form a segmenter accepts."""
    if roi is None:
        return np.ones(shape, bool)
    if isinstance(roi, np.ndarray) and roi.shape == shape:
        return roi.astype(bool)
    x0, y0, x1, y1 = (int(v) for v in roi)
    m = np.zeros(shape, bool)
    m[max(0, y0) : max(0, y1), max(0, x0) : max(0, x1)] = True
    return m


SEGMENTERS: dict[str, str] = {
    "regions": "detector.segment:RegionSegmenter",
    "maskrcnn": "detector.maskrcnn:MaskRCNNSegmenter",
}


def get_segmenter(name: str, conf: dict[str, Any] | None = None) -> Segmenter:
    """Instantiate a segmenter by name; unknown names list the valid ones."""
    if name not in SEGMENTERS:
        raise ConfigError(f"unknown segmenter {name!r} (valid: {', '.join(SEGMENTERS)})")
    module, cls = SEGMENTERS[name].split(":")
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise ConfigError(f"segmenter {name!r} is not available here: {e}") from e
    return getattr(mod, cls)(conf)


class RegionSegmenter:
    """Weights-free, class-agnostic segments: every region of similar colour is an instance."""

    name = "regions"
    default_conf: ClassVar[dict[str, Any]] = {
        "method": "felzenszwalb",  # felzenszwalb | slic | watershed
        "scale": 0.25,  # image scale the segmentation runs at (speed: ¼ → ~16× fewer pixels)
        "felzenszwalb_k": 60.0,  # Felzenszwalb's scale parameter at the working scale (larger → larger segments)
        "sigma": 0.6,  # pre-smoothing
        "segment_px": 600,  # target segment area in full-resolution pixels (min size / superpixel size)
        "min_area": 150,  # drop instances smaller than this (full-resolution px)
        "max_area_frac": 0.3,  # drop instances larger than this share of the ROI (walls, floor)
    }

    def __init__(self, conf: dict[str, Any] | None = None) -> None:
        self.conf = merge_conf(self.default_conf, conf, "segmenter 'regions'")
        if self.conf["method"] not in ("felzenszwalb", "slic", "watershed"):
            raise ConfigError(
                f"segmenter 'regions': method must be felzenszwalb, slic or watershed, got {self.conf['method']!r}"
            )
        if not 0 < float(self.conf["scale"]) <= 1:
            raise ConfigError(f"segmenter 'regions': scale must be in (0, 1], got {self.conf['scale']!r}")
        if self.conf["method"] != "watershed":
            import skimage.segmentation  # noqa: F401  (imported once here, not inside the first frame's timing)

    def labels(self, image_bgr: np.ndarray) -> np.ndarray:
        """Label image (int32 H×W at full resolution)."""
        c = self.conf
        h, w = image_bgr.shape[:2]
        s = float(c["scale"])
        small = cv2.resize(image_bgr, (max(8, round(w * s)), max(8, round(h * s))), interpolation=cv2.INTER_AREA)
        px = max(4, int(c["segment_px"] * s * s))
        if c["method"] == "felzenszwalb":
            from skimage.segmentation import felzenszwalb

            lab = felzenszwalb(small[:, :, ::-1], scale=float(c["felzenszwalb_k"]), sigma=float(c["sigma"]),
                               min_size=px)
        elif c["method"] == "slic":
            from skimage.segmentation import slic

            n = max(8, int(small.shape[0] * small.shape[1] / px))
            lab = slic(small[:, :, ::-1], n_segments=n, compactness=10.0, sigma=float(c["sigma"]), start_label=0)
        else:
            lab_img = cv2.cvtColor(small, cv2.COLOR_BGR2LAB)
            grad = cv2.morphologyEx(lab_img, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
            step = max(3, int(np.sqrt(px)))
            markers = np.zeros(small.shape[:2], np.int32)
            ys, xs = np.mgrid[step // 2 : small.shape[0] : step, step // 2 : small.shape[1] : step]
            markers[ys, xs] = np.arange(1, ys.size + 1).reshape(ys.shape)
            lab = cv2.watershed(grad, markers)
            lab[lab < 0] = 0
        return cv2.resize(lab.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST)

    def segment(self, image_bgr: np.ndarray, roi: np.ndarray | tuple[int, int, int, int] | None = None
                ) -> list[Instance]:
        """Every segment inside ``roi`` (see ``Segmenter``). One full-size mask per segment is heavy:
        the pipeline uses ``labels`` directly where a segmenter has it."""
        lab = self.labels(image_bgr)
        roi = roi_mask(roi, lab.shape)
        roi_area = max(1, int(roi.sum()))
        ids, counts = np.unique(lab[roi], return_counts=True)
        out = []
        for i, n in zip(ids, counts, strict=True):
            if n < self.conf["min_area"] or n > self.conf["max_area_frac"] * roi_area:
                continue
            out.append(Instance(mask=(lab == i) & roi, label=None, score=1.0))
        return out
