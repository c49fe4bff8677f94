"""One interface for every keypoint backend: ``extract(image) -> Features``, ``match(ref, query) -> Matches``.

Array contracts (N keypoints, M matches):
- ``Features.keypoints``   float32 [N x 2]  (x, y) in pixels of the *original* image
- ``Features.scores``      float32 [N]      detector confidence
- ``Features.descriptors`` [N x D]          float32 (learned, SIFT) or uint8 (ORB/AKAZE, packed bits)
- ``Matches.ref`` / ``Matches.query`` int64 [M]  indices into the reference / query keypoints
- ``Matches.confidence``   float32 [M]      in [0, 1], comparable to the match threshold Δ

``match`` returns every mutual candidate at Δ = 0; ``Matches.above(delta)`` thresholds afterwards, so a
self-calibration sweep over Δ costs one forward pass per pair.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from typing import Any, ClassVar

import msgspec
import numpy as np

from fleet.conf import ConfigError, merge_conf


def _enc_hook(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


def _dec_hook(typ: type, obj: Any) -> Any:
    if typ is np.ndarray:
        return np.frombuffer(obj["data"], dtype=np.dtype(obj["dtype"])).reshape(obj["shape"]).copy()
    raise NotImplementedError(f"cannot decode {typ}")


ENCODER = msgspec.msgpack.Encoder(enc_hook=_enc_hook)
"""msgpack encoder that also knows numpy arrays (dtype, shape, raw bytes)."""


def decoder(typ: type) -> msgspec.msgpack.Decoder:
    """msgpack decoder for ``typ`` that restores numpy arrays."""
    return msgspec.msgpack.Decoder(typ, dec_hook=_dec_hook)


class Features(msgspec.Struct):
    """Keypoints of one image, cacheable and serialisable (``to_bytes`` / ``from_bytes``)."""

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: np.ndarray
    image_size: tuple[int, int]  # (width, height) of the original image
    backend: str

    def __len__(self) -> int:
        return int(len(self.keypoints))

    def to_bytes(self) -> bytes:
        return ENCODER.encode(self)

    @classmethod
    def from_bytes(cls, data: bytes) -> Features:
        return _FEATURES_DECODER.decode(data)


class Matches(msgspec.Struct):
    """Mutual matches between a reference and a query image with a confidence in [0, 1] each."""

    ref: np.ndarray
    query: np.ndarray
    confidence: np.ndarray

    def __len__(self) -> int:
        return int(len(self.ref))

    def above(self, delta: float) -> Matches:
        """The matches whose confidence exceeds the threshold Δ (SuperGlue's ``match_threshold``)."""
        keep = self.confidence > delta
        return Matches(self.ref[keep], self.query[keep], self.confidence[keep])

    def subset(self, keep: np.ndarray) -> Matches:
        return Matches(self.ref[keep], self.query[keep], self.confidence[keep])

    @classmethod
    def empty(cls) -> Matches:
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))


_FEATURES_DECODER = decoder(Features)


class FeatureError(ValueError):
    """An image or feature set a backend cannot work with (empty, wrong dtype, mismatched backend)."""


class WeightsError(FeatureError):
    """Model weights that cannot be found, read or fitted to the network; the message says how to fix it."""


class WeightsNotFoundError(WeightsError, FileNotFoundError):
    """A weights file, folder or package that is not there; the message names it and where to get it."""


def as_gray(image: np.ndarray) -> np.ndarray:
    """Validate an image (H×W or H×W×3 BGR, uint8) and return it as H×W uint8 grey."""
    import cv2

    if not isinstance(image, np.ndarray):
        raise FeatureError(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim not in (2, 3) or image.size == 0 or min(image.shape[:2]) < 8:
        raise FeatureError(f"image has unusable shape {image.shape}; expected H×W or H×W×3 with H, W ≥ 8")
    if image.dtype != np.uint8:
        raise FeatureError(f"image dtype must be uint8, got {image.dtype}")
    if image.ndim == 3:
        if image.shape[2] == 1:
            return image[:, :, 0]
        if image.shape[2] != 3:
            raise FeatureError(f"image must have 1 or 3 channels, got {image.shape[2]}")
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return image


class Backend(ABC):
    """Base of every keypoint backend; subclasses set ``name`` and ``default_conf``.

    Common settings every backend understands (subclasses may add their own):
    ``max_keypoints`` (cap after NMS), ``resize`` (longest side in px the network sees, 0 = native),
    ``threads`` (torch / OpenCV threads, 0 = library default).
    """

    name: ClassVar[str] = ""
    default_conf: ClassVar[dict[str, Any]] = {}

    def __init__(self, conf: dict[str, Any] | None = None) -> None:
        self.conf = merge_conf(self.default_conf, conf, f"backend {self.name!r}")

    @abstractmethod
    def extract(self, image: np.ndarray) -> Features:
        """Detect and describe keypoints of one BGR or grey uint8 image."""

    @abstractmethod
    def match(self, ref: Features, query: Features) -> Matches:
        """All mutual matches ``ref → query`` with their confidences (thresholded later by Δ)."""

    def dense(self, image: np.ndarray) -> Any:
        """The backend's dense descriptor map of ``image`` (``detector.registration.DenseMap``), or None when
        the backend has none (then registration uses H alone and no descriptor evidence)."""
        return None

    def check_pair(self, ref: Features, query: Features) -> None:
        for f, role in ((ref, "reference"), (query, "query")):
            if f.backend != self.name:
                raise FeatureError(
                    f"{role} features come from backend {f.backend!r}, not {self.name!r}; re-extract them"
                )

    def settings(self) -> dict[str, Any]:
        """The merged configuration, recorded in calibration files and reports for provenance."""
        return dict(self.conf)


# name -> "module:Class"; imported lazily so classical backends never import torch.
BACKENDS: dict[str, str] = {
    "sift": "detector.classical:SIFT",
    "orb": "detector.classical:ORB",
    "akaze": "detector.classical:AKAZE",
    "xfeat-lighterglue": "detector.learned:XFeatLighterGlue",
    "aliked-lightglue": "detector.learned:AlikedLightGlue",
    "disk-lightglue": "detector.learned:DiskLightGlue",
    "superpoint-superglue": "detector.superglue:SuperPointSuperGlue",
}


def get_backend(name: str, conf: dict[str, Any] | None = None) -> Backend:
    """Instantiate a backend by name; an unknown name lists the valid ones."""
    if name not in BACKENDS:
        raise ConfigError(f"unknown backend {name!r} (valid: {', '.join(BACKENDS)})")
    module, cls = BACKENDS[name].split(":")
    return getattr(importlib.import_module(module), cls)(conf)
