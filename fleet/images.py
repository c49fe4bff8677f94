"""Frame ↔ image: the one place image bytes are encoded and decoded.

Every component meets images as ``Frame.data`` (``jpeg`` | ``png`` | ``raw`` BGR8 row-major) or as a
reference keyframe's JPEG, and works on BGR ``uint8`` arrays [H x W x 3] (OpenCV's order). Written once
so that a raw frame of the wrong length, a JPEG that does not decode or a frame whose bytes disagree with
its stated size is the same clear ``ImageError`` wherever it arrives.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from fleet.messages import Frame

ENCODINGS = ("jpeg", "png", "raw")


class ImageError(ValueError):
    """Image bytes that do not decode, or an array that is not a BGR ``uint8`` H×W×3 image."""


def encode(image: np.ndarray, encoding: str = "jpeg", *, jpeg_quality: int = 90, png_compression: int = 1) -> bytes:
    """BGR ``uint8`` [H x W x 3] → bytes in ``encoding`` (``jpeg`` | ``png`` | ``raw``)."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        what = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise ImageError(f"expected a BGR uint8 H×W×3 image, got {what}")
    if encoding == "raw":
        return np.ascontiguousarray(image).tobytes()
    import cv2

    if encoding == "jpeg":
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    elif encoding == "png":
        ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)])
    else:
        raise ImageError(f"encoding {encoding!r}: expected one of {', '.join(ENCODINGS)}")
    if not ok:
        raise ImageError(f"OpenCV could not encode a {image.shape} image as {encoding}")
    return buf.tobytes()


def decode(data: bytes, encoding: str = "jpeg", width: int = 0, height: int = 0) -> np.ndarray:
    """Bytes in ``encoding`` → BGR ``uint8`` [H x W x 3]; ``raw`` needs ``width`` and ``height``."""
    if encoding == "raw":
        if width <= 0 or height <= 0 or len(data) != width * height * 3:
            raise ImageError(f"raw image data is {len(data)} bytes, not {width}×{height}×3")
        return np.frombuffer(data, np.uint8).reshape(height, width, 3)
    if encoding not in ENCODINGS:
        raise ImageError(f"encoding {encoding!r}: expected one of {', '.join(ENCODINGS)}")
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if img is None or img.size == 0:
        raise ImageError(f"the {encoding} data does not decode")
    return img


def frame_image(frame: Frame) -> np.ndarray:
    """The frame's image; its size must be the one the frame states."""
    img = decode(bytes(frame.data), frame.encoding, frame.width, frame.height)
    if (frame.width, frame.height) != (img.shape[1], img.shape[0]):
        raise ImageError(f"frame says {frame.width}×{frame.height} but the image is {img.shape[1]}×{img.shape[0]}")
    return img


def frame_jpeg(frame: Frame, jpeg_quality: int = 92) -> bytes:
    """The frame as JPEG: its own bytes when it is one already (no re-encoding), else encoded once."""
    if frame.encoding == "jpeg":
        return bytes(frame.data)
    return encode(frame_image(frame), "jpeg", jpeg_quality=jpeg_quality)
