"""Keypoints and matches as data: the types every backend returns and the store sends over the bus.

They live in the contract (not in ``detector/``) because the wire messages carry them: a reference
keyframe travels with its features, so decoding a ``ReferenceReply`` must not need the detector package.

Array contracts (N keypoints, M matches):
- ``Features.keypoints``   float32 [N x 2]  (x, y) in pixels of the *original* image
- ``Features.scores``      float32 [N]      detector confidence
- ``Features.descriptors`` [N x D]          float32 (learned, SIFT) or uint8 (ORB/AKAZE, packed bits)
- ``Matches.ref`` / ``Matches.query`` int64 [M]  indices into the reference / query keypoints
- ``Matches.confidence``   float32 [M]      in [0, 1], comparable to the match threshold Δ
"""

from __future__ import annotations

from typing import Any

import msgspec
import numpy as np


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


def decoder(typ: Any) -> msgspec.msgpack.Decoder:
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


class DenseFeatures(msgspec.Struct):
    """A backend's dense descriptor map as its network returned it, before normalisation, so that the
    receiver normalises it exactly as the backend does (``detector.learned``): ``raw`` [C x h x w] of
    ``dtype`` ("float32", or "bfloat16" kept as its int16 bit pattern: numpy has no bfloat16), for a network
    input of ``size`` (w, h) px. The store sends it with a reference keyframe, so a detector does not run
    the network on the reference again for every comparison."""

    raw: np.ndarray
    dtype: str
    size: tuple[int, int]
    backend: str

    def to_bytes(self) -> bytes:
        return ENCODER.encode(self)

    @classmethod
    def from_bytes(cls, data: bytes) -> DenseFeatures:
        return decoder(DenseFeatures).decode(data)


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
