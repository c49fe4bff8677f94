"""Classical keypoint backends (OpenCV): SIFT, ORB, AKAZE — no torch, no weights.

Matching is brute-force kNN (k = 2) in both directions, kept where the two directions agree (mutual
nearest neighbours). The confidence of a match is ``1 − d1/d2`` (Lowe's ratio turned around), the worse of
the two directions, so the match threshold Δ means the same thing as for learned matchers: a ratio test
at 0.8 is ``Matches.above(0.2)``. ``match`` applies no ratio cut (the Matches contract: every mutual
candidate at Δ = 0), so a calibration sweep over Δ needs one matching pass per pair.
"""

from __future__ import annotations

import logging
from typing import Any, ClassVar

import cv2
import numpy as np

from detector.features import BACKENDS, Backend, FeatureError, Features, Matches, as_gray
from fleet.conf import ConfigError

log = logging.getLogger(__name__)


def _empty_features(dim: int, dtype: type, size: tuple[int, int], backend: str) -> Features:
    return Features(
        keypoints=np.zeros((0, 2), np.float32),
        scores=np.zeros(0, np.float32),
        descriptors=np.zeros((0, dim), dtype),
        image_size=size,
        backend=backend,
    )


def _ratio_confidence(knn: list, n_other: int, n_self: int) -> tuple[np.ndarray, np.ndarray]:
    """Best neighbour index and ``1 − d1/d2`` per query row of a kNN result (−1 where none)."""
    best = np.full(n_self, -1, np.int64)
    conf = np.zeros(n_self, np.float32)
    for row in knn:
        if not row:
            continue
        m = row[0]
        best[m.queryIdx] = m.trainIdx
        if len(row) > 1 and row[1].distance > 0:
            conf[m.queryIdx] = max(0.0, 1.0 - m.distance / row[1].distance)
        # one candidate only (n_other == 1) or d2 == 0: the ratio says nothing → confidence 0
    return best, conf


class _OpenCVBackend(Backend):
    """Shared extract/match of the OpenCV detectors; subclasses build the detector and pick the norm."""

    norm: ClassVar[int] = cv2.NORM_L2
    descriptor_dim: ClassVar[int] = 128
    descriptor_dtype: ClassVar[type] = np.float32

    def __init__(self, conf: dict[str, Any] | None = None) -> None:
        super().__init__(conf)
        for key in ("max_keypoints", "resize", "threads"):
            v = self.conf[key]
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ConfigError(f"backend {self.name!r}: {key} must be an integer ≥ 0, got {v!r}")
        self._detector = self._create()
        self._matcher = cv2.BFMatcher(self.norm, crossCheck=False)

    def _create(self) -> Any:
        raise NotImplementedError

    def extract(self, image: np.ndarray) -> Features:
        gray = as_gray(image)
        h, w = gray.shape
        if self.conf["threads"]:
            cv2.setNumThreads(self.conf["threads"])  # process-wide in OpenCV
        scale = 1.0
        if self.conf["resize"] and max(h, w) > self.conf["resize"]:
            scale = self.conf["resize"] / max(h, w)
            gray = cv2.resize(gray, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
        kps, desc = self._detector.detectAndCompute(gray, None)
        if not kps or desc is None:
            return _empty_features(self.descriptor_dim, self.descriptor_dtype, (w, h), self.name)
        scores = np.array([k.response for k in kps], np.float32)
        order = np.argsort(-scores, kind="stable")
        if self.conf["max_keypoints"]:
            order = order[: self.conf["max_keypoints"]]
        xy = np.array([k.pt for k in kps], np.float32)[order] / scale
        return Features(
            keypoints=xy.astype(np.float32),
            scores=scores[order],
            descriptors=np.ascontiguousarray(desc[order].astype(self.descriptor_dtype)),
            image_size=(w, h),
            backend=self.name,
        )

    def match(self, ref: Features, query: Features) -> Matches:
        self.check_pair(ref, query)
        if len(ref) == 0 or len(query) == 0:
            return Matches.empty()
        for f, role in ((ref, "reference"), (query, "query")):
            if f.descriptors.ndim != 2 or f.descriptors.shape[1] != self.descriptor_dim:
                raise FeatureError(
                    f"{role} descriptors have shape {f.descriptors.shape}, expected [N x {self.descriptor_dim}]"
                )
        dr = np.ascontiguousarray(ref.descriptors.astype(self.descriptor_dtype))
        dq = np.ascontiguousarray(query.descriptors.astype(self.descriptor_dtype))
        fwd, cf = _ratio_confidence(self._matcher.knnMatch(dr, dq, k=2), len(query), len(ref))
        bwd, cb = _ratio_confidence(self._matcher.knnMatch(dq, dr, k=2), len(ref), len(query))
        i = np.flatnonzero(fwd >= 0)
        j = fwd[i]
        mutual = bwd[j] == i
        i, j = i[mutual], j[mutual]
        conf = np.minimum(cf[i], cb[j]).astype(np.float32)
        return Matches(i.astype(np.int64), j.astype(np.int64), conf)


class SIFT(_OpenCVBackend):
    """SIFT (float descriptors, L2); the most precise classical choice, ~70 ms at 640×480."""

    name = "sift"
    default_conf: ClassVar[dict[str, Any]] = {
        "max_keypoints": 2000,  # keep the strongest N after detection (0 = all)
        "resize": BACKENDS[name].input_size,  # longest side in px before detection (0 = native)
        "threads": 0,  # OpenCV threads (0 = library default); process-wide
        "contrast_threshold": 0.04,  # lower finds more keypoints in low-contrast scenes
        "edge_threshold": 10.0,  # higher keeps more edge-like keypoints
        "n_octave_layers": 3,
    }

    def _create(self) -> Any:
        c = self.conf
        return cv2.SIFT_create(
            nfeatures=c["max_keypoints"],
            nOctaveLayers=int(c["n_octave_layers"]),
            contrastThreshold=float(c["contrast_threshold"]),
            edgeThreshold=float(c["edge_threshold"]),
        )


class ORB(_OpenCVBackend):
    """ORB (binary descriptors, Hamming); the fastest choice, ~10 ms extraction at 640×480."""

    name = "orb"
    norm = cv2.NORM_HAMMING
    descriptor_dim = 32
    descriptor_dtype = np.uint8
    default_conf: ClassVar[dict[str, Any]] = {
        "max_keypoints": 2000,
        "resize": BACKENDS[name].input_size,
        "threads": 0,
        "fast_threshold": 20,  # lower finds more corners on blurry frames
        "n_levels": 8,
        "scale_factor": 1.2,
    }

    def _create(self) -> Any:
        c = self.conf
        return cv2.ORB_create(
            nfeatures=c["max_keypoints"] or 100000,
            scaleFactor=float(c["scale_factor"]),
            nlevels=int(c["n_levels"]),
            fastThreshold=int(c["fast_threshold"]),
        )


class AKAZE(_OpenCVBackend):
    """AKAZE (binary M-LDB descriptors, Hamming); needs an OpenCV build that still ships it."""

    name = "akaze"
    norm = cv2.NORM_HAMMING
    descriptor_dim = 61
    descriptor_dtype = np.uint8
    default_conf: ClassVar[dict[str, Any]] = {
        "max_keypoints": 2000,
        "resize": BACKENDS[name].input_size,
        "threads": 0,
        "threshold": 0.001,  # detector response threshold; lower finds more keypoints
    }

    def _create(self) -> Any:
        if not hasattr(cv2, "AKAZE_create"):
            raise ConfigError(
                f"backend 'akaze' needs cv2.AKAZE_create, which OpenCV {cv2.__version__} does not provide "
                "(removed from the 5.x main module); use 'sift' or 'orb', or install an OpenCV 4.x build"
            )
        return cv2.AKAZE_create(threshold=float(self.conf["threshold"]))
