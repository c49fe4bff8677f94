"""Frame ↔ image: the one place image bytes are encoded and decoded.

Every component meets images as ``Frame.data`` (``jpeg`` | ``png`` | ``raw`` BGR8 row-major) or as a
reference keyframe's JPEG, and works on BGR ``uint8`` arrays [H x W x 3] (OpenCV's order). Written once
so that a raw frame of the wrong length, a JPEG that does not decode or a frame whose bytes disagree with
its stated size is the same clear ``ImageError`` wherever it arrives.

Bounded decoding: a compressed image's size is read from its header (PNG ``IHDR``, JPEG ``SOFn``) before
anything is decoded, and checked against a global pixel cap (``MAX_PIXELS``), the size the frame states
and, where a caller knows it, the camera's intrinsics. A 560 KB PNG that claims 16000×12000 pixels would
take ~576 MB to decode (and more inside OpenCV); here it is an ``ImageRejected`` without allocating a
pixel. The bytes must also be the format they are labelled as (a PNG is never accepted as a JPEG), so a
component that stores or serves "the JPEG" never hands out something else.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from fleet.messages import Frame

ENCODINGS = ("jpeg", "png", "raw")

MAX_PIXELS = 50_000_000
"""Global cap on one image's pixels (50 MP ≈ 150 MB as BGR): far above any inspection camera, far below a bomb."""

# Defence in depth for formats the header reader does not parse (files in other formats, read by OpenCV):
# OpenCV's own limit, read once at its first decode. Ours is checked first wherever a header is known.
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(MAX_PIXELS))

_PNG_SIG = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers carrying the image size (C4 = DHT, C8 = JPG extension, CC = DAC are not SOFs)
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


class ImageError(ValueError):
    """Image bytes that do not decode, or an array that is not a BGR ``uint8`` H×W×3 image."""


class ImageRejected(ImageError):
    """An image refused from its header alone: too many pixels, not the size it should be, or mislabelled."""


def probe(data: bytes) -> tuple[str, int, int]:
    """``(format, width, height)`` from the header of PNG or JPEG bytes, without decoding any pixel.

    Raises ``ImageError`` for bytes that are neither, or whose header is truncated.
    """
    mv = memoryview(data)
    if len(mv) >= 24 and mv[:8] == _PNG_SIG:
        if mv[12:16] != b"IHDR":
            raise ImageError("PNG data without an IHDR header chunk")
        w, h = struct.unpack(">II", mv[16:24])
        return "png", int(w), int(h)
    if len(mv) >= 4 and mv[0] == 0xFF and mv[1] == 0xD8:
        i, n = 2, len(mv)
        while i + 1 < n:
            if mv[i] != 0xFF:
                raise ImageError(f"JPEG data is corrupt: no marker at byte {i}")
            while i < n and mv[i] == 0xFF:  # fill bytes
                i += 1
            if i >= n:
                break
            marker = mv[i]
            i += 1
            if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:  # no length field
                continue
            if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
                raise ImageError("JPEG data has no frame header (SOF) before its scan data")
            if i + 2 > n:
                break
            (length,) = struct.unpack(">H", mv[i:i + 2])
            if length < 2:
                raise ImageError(f"JPEG data is corrupt: segment length {length} at byte {i}")
            if marker in _SOF:
                if i + 7 > n:
                    break
                h, w = struct.unpack(">HH", mv[i + 3:i + 7])
                return "jpeg", int(w), int(h)
            i += length
        raise ImageError("JPEG data is truncated before its frame header (SOF)")
    raise ImageError(f"not PNG or JPEG data (starts with {bytes(mv[:8]).hex() or 'nothing'})")


def check(data: bytes, encoding: str, width: int = 0, height: int = 0, *,
          max_pixels: int = MAX_PIXELS) -> tuple[int, int]:
    """Check image bytes from their header alone; returns ``(width, height)`` or raises ``ImageRejected``.

    ``width``/``height`` (when > 0) are the size the image must have — the frame's stated size or the
    camera's intrinsics. ``raw`` is checked by length. Nothing is decoded, so this is cheap enough for
    every message (a few µs).
    """
    if encoding == "raw":
        if width <= 0 or height <= 0:
            raise ImageRejected("a raw image needs its width and height")
        if width * height > max_pixels:
            raise ImageRejected(f"raw image of {width}×{height} is over the {max_pixels:,}-pixel cap")
        if len(data) != width * height * 3:
            raise ImageError(f"raw image data is {len(data)} bytes, not {width}×{height}×3")
        return width, height
    if encoding not in ENCODINGS:
        raise ImageError(f"encoding {encoding!r}: expected one of {', '.join(ENCODINGS)}")
    if not data:
        raise ImageError(f"the {encoding} data is empty")
    fmt, w, h = probe(data)
    if fmt != encoding:
        raise ImageRejected(f"data labelled {encoding} is {fmt}")
    if w <= 0 or h <= 0:
        raise ImageRejected(f"{fmt} header says {w}×{h}")
    if w * h > max_pixels:
        raise ImageRejected(f"{fmt} header says {w}×{h} = {w * h:,} pixels, over the {max_pixels:,}-pixel cap "
                            "(a decompression bomb?); not decoded")
    if width > 0 and height > 0 and (w, h) != (width, height):
        raise ImageRejected(f"{fmt} header says {w}×{h}, expected {width}×{height}; not decoded")
    return w, h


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


def decode(data: bytes, encoding: str = "jpeg", width: int = 0, height: int = 0, *,
           max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Bytes in ``encoding`` → BGR ``uint8`` [H x W x 3], after ``check`` (header, cap, expected size).

    ``raw`` needs ``width`` and ``height``; for ``jpeg`` / ``png`` they are optional (0: any size under the cap).
    """
    check(data, encoding, width, height, max_pixels=max_pixels)
    if encoding == "raw":
        return np.frombuffer(data, np.uint8).reshape(height, width, 3)
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise ImageError(f"the {encoding} data does not decode")
    return img


def read_file(path: str | Path, *, max_pixels: int = MAX_PIXELS, grayscale: bool = False) -> np.ndarray:
    """An image file (PNG or JPEG; other formats OpenCV reads, under its own pixel cap) → BGR (or gray) uint8.

    The header is checked before decoding, so a bomb on disk is refused like one on the bus.
    """
    import cv2

    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise ImageError(f"{p}: cannot read ({e.strerror})") from e
    if not data:
        raise ImageError(f"{p}: empty file")
    try:
        fmt, _, _ = probe(data)
    except ImageError:
        fmt = None  # BMP, TIFF, WebP…: OpenCV's own OPENCV_IO_MAX_IMAGE_PIXELS cap applies
    try:
        if fmt is not None:
            check(data, fmt, max_pixels=max_pixels)
    except ImageError as e:
        raise type(e)(f"{p}: {e}") from e
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise ImageError(f"{p}: not a readable image (corrupt, truncated, too large or unsupported format)")
    return img


def check_frame(frame: Frame, expected: tuple[int, int] | None = None, *, max_pixels: int = MAX_PIXELS) -> None:
    """Header-only check of a frame: its bytes are its encoding, its stated size, and ``expected`` (the
    camera's intrinsics ``(width, height)``, when the receiver knows them). Raises ``ImageRejected``/``ImageError``."""
    if expected is not None and expected[0] > 0 and (frame.width, frame.height) != tuple(expected):
        raise ImageRejected(f"frame says {frame.width}×{frame.height} but the camera's intrinsics are "
                            f"{expected[0]}×{expected[1]}; not decoded")
    if frame.width <= 0 or frame.height <= 0:
        raise ImageRejected(f"frame says {frame.width}×{frame.height}")
    check(bytes(frame.data), frame.encoding, frame.width, frame.height, max_pixels=max_pixels)


def frame_image(frame: Frame, expected: tuple[int, int] | None = None) -> np.ndarray:
    """The frame's image, decoded only once ``check_frame`` has passed (its size must be the one it states)."""
    check_frame(frame, expected)
    img = decode(bytes(frame.data), frame.encoding, frame.width, frame.height)
    if (frame.width, frame.height) != (img.shape[1], img.shape[0]):
        raise ImageError(f"frame says {frame.width}×{frame.height} but the image is {img.shape[1]}×{img.shape[0]}")
    return img


def frame_jpeg(frame: Frame, jpeg_quality: int = 92, expected: tuple[int, int] | None = None) -> bytes:
    """The frame as JPEG: its own bytes when it is one already (checked, no re-encoding), else encoded once."""
    if frame.encoding == "jpeg":
        check_frame(frame, expected)
        return bytes(frame.data)
    return encode(frame_image(frame, expected), "jpeg", jpeg_quality=jpeg_quality)


def is_jpeg(data: bytes, max_pixels: int = MAX_PIXELS) -> bool:
    """True when ``data`` is a JPEG (by its header) within the pixel cap: what may be served as ``image/jpeg``."""
    try:
        check(data, "jpeg", max_pixels=max_pixels)
    except ImageError:
        return False
    return True
