"""Materials for the simulated site: procedural patterns and real photographs.

Feature matchers behave on rendered frames as on real ones only if the surfaces carry detail at several
scales (fractal noise, grain, grout, printed text) — and if some surfaces carry almost none (painted
walls, table tops, fabric, a switched-off TV), which is where real change detectors fail. Photographs
come from scikit-image's bundled data (no download); they serve as posters and as materials.

A ``Texture`` is a BGR uint8 image with a mip pyramid (the renderer picks the level whose texel size
matches the pixel footprint, so distant walls do not alias), a physical texel size in metres, and a flag
saying whether it tiles (tiled textures are power-of-two sized so every pyramid level wraps exactly).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

# Photographs bundled with scikit-image that load offline (others download on first use).
PHOTOS = (
    "astronaut", "coffee", "chelsea", "rocket", "camera", "coins", "cat",
    "stereo_motorcycle", "hubble_deep_field", "moon",
)
PHOTO_MATERIALS = ("brick", "grass", "gravel")


@dataclass
class Texture:
    """An image with its mip pyramid; ``m_per_texel`` is the physical size of one level-0 texel."""

    name: str
    levels: list[np.ndarray]  # BGRA uint8 (alpha unused: four bytes per texel let the renderer copy uint32s)
    m_per_texel: float
    tiled: bool
    textured: bool = True  # False for surfaces that carry (almost) no matchable detail

    @classmethod
    def from_image(cls, name: str, image: np.ndarray, m_per_texel: float, tiled: bool,
                   textured: bool = True) -> Texture:
        img = np.ascontiguousarray(image, dtype=np.uint8)
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        if tiled and (img.shape[0] & (img.shape[0] - 1) or img.shape[1] & (img.shape[1] - 1)):
            raise ValueError(f"tiled texture {name!r} must be power-of-two sized, got {img.shape[:2]}")
        levels = [img]
        while min(levels[-1].shape[:2]) > 8:
            levels.append(cv2.pyrDown(levels[-1], borderType=cv2.BORDER_WRAP if tiled else cv2.BORDER_REFLECT))
        levels = [np.ascontiguousarray(cv2.cvtColor(lv, cv2.COLOR_BGR2BGRA)) for lv in levels]
        return cls(name, levels, m_per_texel, tiled, textured)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of level 0 in texels."""
        return self.levels[0].shape[1], self.levels[0].shape[0]


# --------------------------------------------------------------------------- building blocks


def periodic_noise(rng: np.random.Generator, size: int, cells: int, periodic: bool = True) -> np.ndarray:
    """Smooth noise in [-1, 1] on a ``size``² grid from a ``cells``² random grid; tiles if ``periodic``."""
    g = rng.uniform(-1.0, 1.0, (cells, cells)).astype(np.float32)
    if not periodic:
        return cv2.resize(g, (size, size), interpolation=cv2.INTER_CUBIC)
    if size % cells:  # no integer scale: upsample three periods and keep the middle one
        up = cv2.resize(np.tile(g, (3, 3)), (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)
        return up[size:2 * size, size:2 * size]
    k, pad = size // cells, 2  # wrap-pad two cells (bicubic reads ±2), upsample, crop
    up = cv2.resize(np.pad(g, pad, mode="wrap"), ((cells + 2 * pad) * k,) * 2, interpolation=cv2.INTER_CUBIC)
    # cv2.resize aligns pixel centres: output pixel i samples input (i + 0.5) / k - 0.5
    return up[pad * k:(pad + cells) * k, pad * k:(pad + cells) * k]


def fractal(rng: np.random.Generator, size: int, base: int = 4, octaves: int = 6, gain: float = 0.55,
            periodic: bool = True) -> np.ndarray:
    """Fractal (multi-octave) noise normalised to zero mean, unit std: detail at every scale."""
    out = np.zeros((size, size), np.float32)
    amp, cells = 1.0, base
    for _ in range(octaves):
        if cells > size:
            break
        out += amp * periodic_noise(rng, size, cells, periodic)
        amp *= gain
        cells *= 2
    out -= out.mean()
    return out / (out.std() + 1e-6)


def colorize(gray: np.ndarray, color: tuple[float, float, float], contrast: float) -> np.ndarray:
    """A BGR image ``color * (1 + contrast * gray)`` clipped to uint8."""
    c = np.asarray(color, np.float32)[None, None, :]
    return np.clip(c * (1.0 + contrast * gray[..., None]), 0, 255).astype(np.uint8)


def wrap_blur(img: np.ndarray, sx: float, sy: float | None = None) -> np.ndarray:
    """Gaussian blur with wrap-around borders (OpenCV's blur rejects BORDER_WRAP), keeping tiles seamless."""
    sy = sx if sy is None else sy
    p = int(3 * max(sx, sy)) + 1
    pad = ((p, p), (p, p)) + ((0, 0),) * (img.ndim - 2)
    out = cv2.GaussianBlur(np.pad(img, pad, mode="wrap"), (0, 0), sigmaX=sx, sigmaY=sy)
    return out[p:-p, p:-p]


@functools.lru_cache(maxsize=32)
def photo(name: str) -> np.ndarray:
    """A scikit-image bundled photograph as BGR uint8 (cached per process)."""
    import skimage.data  # lazy: importing skimage costs ~0.3 s

    if name not in PHOTOS + PHOTO_MATERIALS:
        raise ValueError(f"unknown photo {name!r} (valid: {', '.join(PHOTOS + PHOTO_MATERIALS)})")
    img = getattr(skimage.data, name)()
    if isinstance(img, tuple):  # stereo_motorcycle returns (left, right, disparity)
        img = img[0]
    img = np.asarray(img)
    if img.dtype != np.uint8:
        img = np.clip(img * (255.0 if img.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    return cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2BGR)


# --------------------------------------------------------------------------- procedural materials
# Each maker returns (image, m_per_texel, textured). Colours are BGR.


def _plaster(rng, color=(200, 205, 210)):
    n = fractal(rng, 256, base=4, octaves=7, gain=0.6)
    return colorize(n, color, 0.035), 0.008, False


def _paint(rng, color=(150, 170, 185)):
    n = fractal(rng, 128, base=2, octaves=3, gain=0.5)
    return colorize(n, color, 0.01), 0.03, False


def _concrete(rng, color=(150, 152, 155)):
    n = fractal(rng, 512, base=8, octaves=7, gain=0.75)  # flatter spectrum: grain at every scale
    speck = (rng.random((512, 512)) < 0.01).astype(np.float32)
    speck = wrap_blur(speck, 0.8) * -6.0
    stain = periodic_noise(rng, 512, 4) * 0.4
    return colorize(n * 0.9 + speck + stain, color, 0.07), 0.004, True


def _carpet(rng, color=(90, 80, 70)):
    n = fractal(rng, 256, base=8, octaves=6, gain=0.8)
    return colorize(n, color, 0.18), 0.003, True


def _tiles(rng, color=(185, 190, 190), n_tiles=4, tile_m=0.3):
    size = 512
    step = size // n_tiles
    base = fractal(rng, size, base=8, octaves=6, gain=0.6) * 0.5
    shade = np.kron(rng.normal(0, 0.6, (n_tiles, n_tiles)), np.ones((step, step))).astype(np.float32)
    grout = np.zeros((size, size), np.float32)
    grout[np.arange(size) % step < 4, :] = -4.0
    grout[:, np.arange(size) % step < 4] = -4.0
    return colorize(base + shade + grout, color, 0.08), tile_m / step, True


def _wood(rng, color=(60, 110, 160), contrast=0.18):
    size = 512
    y, x = np.mgrid[0:size, 0:size].astype(np.float32)
    warp = periodic_noise(rng, size, 4) * 6.0 + periodic_noise(rng, size, 16) * 1.0
    rings = np.sin(2 * np.pi * (y / size * 24 + warp))
    grain = fractal(rng, size, base=16, octaves=5, gain=0.6)
    grain = cv2.resize(cv2.resize(grain, (size // 16, size)), (size, size))  # stretched along x
    del x
    return colorize(0.6 * rings + 0.5 * grain, color, contrast), 0.002, True


def _laminate(rng, color=(150, 170, 190)):
    """A table top: smooth, blurred, nearly featureless (the paper's chaining hard case)."""
    img, m, _ = _wood(rng, color, contrast=0.04)
    return wrap_blur(img, 3.0), m * 2, False


def _fabric(rng, color=(120, 80, 90)):
    """Soft fabric: a fine weave, blurred; low texture."""
    size = 256
    y, x = np.mgrid[0:size, 0:size].astype(np.float32)
    weave = np.sin(2 * np.pi * x / 4) * np.sin(2 * np.pi * y / 4)
    n = fractal(rng, size, base=4, octaves=5, gain=0.5)
    img = colorize(0.3 * weave + 0.8 * n, color, 0.06)
    return wrap_blur(img, 1.5), 0.003, False


def _metal(rng, color=(170, 165, 160)):
    size = 256
    n = rng.normal(0, 1, (size, size)).astype(np.float32)
    brushed = wrap_blur(n, 12.0, 0.6)
    brushed /= brushed.std() + 1e-6
    low = fractal(rng, size, base=2, octaves=3)
    return colorize(0.5 * brushed + 0.4 * low, color, 0.08), 0.004, True


def _corrugated(rng, color=(140, 150, 150)):
    size = 256
    x = np.arange(size, dtype=np.float32)
    ribs = np.tile(np.sin(2 * np.pi * x / 32)[None, :], (size, 1))
    n = fractal(rng, size, base=4, octaves=6, gain=0.6)
    rust = np.clip(periodic_noise(rng, size, 4), 0.4, 1.0) - 0.4
    img = colorize(0.5 * ribs + 0.5 * n, color, 0.15).astype(np.float32)
    img[..., 2] += rust * 120  # reddish streaks
    img[..., 0] -= rust * 60
    return np.clip(img, 0, 255).astype(np.uint8), 0.006, True


def tileable(img: np.ndarray) -> np.ndarray:
    """Make a photo wrap without seams: cross-fade it with its half-period shift (weight 0 at the edges)."""
    h, w = img.shape[:2]
    wy = np.sin(np.pi * (np.arange(h) + 0.5) / h) ** 2
    wx = np.sin(np.pi * (np.arange(w) + 0.5) / w) ** 2
    wgt = (wy[:, None] * wx[None, :]).astype(np.float32)
    if img.ndim == 3:
        wgt = wgt[..., None]
    shifted = np.roll(img, (h // 2, w // 2), axis=(0, 1)).astype(np.float32)
    return np.clip(wgt * img + (1 - wgt) * shifted, 0, 255).astype(np.uint8)


def _brick_photo(rng, color=(70, 90, 150)):
    """Running-bond bricks and mortar; the bricks' surface grain comes from scikit-image's brick photo."""
    size, rows, cols = 512, 8, 4  # 512 texels x 2.5 mm = 1.28 m: 16 cm courses, 32 cm bricks
    g = cv2.cvtColor(photo("brick"), cv2.COLOR_BGR2GRAY).astype(np.float32)
    g = tileable(cv2.resize(g, (size, size)).astype(np.uint8)).astype(np.float32)
    g = (g - g.mean()) / (g.std() + 1e-6)
    bh, bw = size // rows, size // cols
    shade = np.zeros((size, size), np.float32)
    y, x = np.mgrid[0:size, 0:size]
    row = y // bh
    xo = (x + (row % 2) * (bw // 2)) % size
    brick_id = row * cols + xo // bw
    shade = rng.normal(0, 0.5, rows * cols + 1).astype(np.float32)[brick_id]
    mortar = ((y % bh) < 5) | ((xo % bw) < 5)
    img = colorize(shade + 0.5 * g, color, 0.12)
    img[mortar] = colorize(0.5 * g, (160, 170, 175), 0.1)[mortar]
    return img, 0.0025, True


def _photo_material(name: str) -> Callable:
    def make(rng, tint=(1.0, 1.0, 1.0)):
        img = photo(name).astype(np.float32) * np.asarray(tint, np.float32)
        img = cv2.resize(np.clip(img, 0, 255).astype(np.uint8), (512, 512), interpolation=cv2.INTER_AREA)
        return tileable(img), 0.004, True

    return make


def _panel(rng, color=(90, 95, 100)):
    """An equipment front: switches, lamps, labels with printed text — high, man-made texture."""
    w, h = 512, 384
    img = colorize(fractal(rng, 512, base=4, octaves=5, periodic=False)[:h, :w], color, 0.05)
    for _ in range(int(rng.integers(6, 12))):
        x0, y0 = int(rng.integers(10, w - 90)), int(rng.integers(10, h - 60))
        x1, y1 = x0 + int(rng.integers(30, 90)), y0 + int(rng.integers(20, 60))
        c = tuple(int(v) for v in rng.integers(20, 230, 3))
        cv2.rectangle(img, (x0, y0), (x1, y1), c, -1)
        cv2.rectangle(img, (x0, y0), (x1, y1), (20, 20, 20), 2)
    for _ in range(int(rng.integers(4, 10))):
        c = (int(rng.integers(0, 80)), int(rng.integers(80, 255)), int(rng.integers(80, 255)))
        cv2.circle(img, (int(rng.integers(20, w - 20)), int(rng.integers(20, h - 20))), int(rng.integers(5, 14)), c, -1)
    for _ in range(int(rng.integers(3, 7))):
        text = "".join(rng.choice(list("ABCDEFGHKLMNPRSTUVWXYZ0123456789-"), int(rng.integers(3, 9))))
        org = (int(rng.integers(5, w - 150)), int(rng.integers(25, h - 5)))
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.5, 1.2)), (235, 235, 235), 2,
                    cv2.LINE_AA)
    return img, 0.0, True  # fitted to its face


def _label_sheet(rng, color=(215, 215, 210)):
    """Printed sheets (signs, book spines, box labels): text and stripes on a light background."""
    w, h = 384, 256
    img = colorize(fractal(rng, 512, base=8, octaves=4, periodic=False)[:h, :w], color, 0.03)
    y = 20
    while y < h - 10:
        if rng.random() < 0.25:
            c = tuple(int(v) for v in rng.integers(0, 200, 3))
            cv2.rectangle(img, (0, y - 14), (w, y + 4), c, -1)
        else:
            text = " ".join("".join(rng.choice(list("abcdefghiklmnoprstu"), int(rng.integers(2, 8))))
                            for _ in range(int(rng.integers(2, 5))))
            cv2.putText(img, text, (8, y), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (30, 30, 30), 1, cv2.LINE_AA)
        y += int(rng.integers(18, 30))
    return img, 0.0, True


def _screen(rng, color=(28, 26, 25)):
    """A switched-off TV / large flat plastic: uniform, with a faint sheen (the textureless hard case)."""
    h, w = 64, 128
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    sheen = 0.25 * np.exp(-(((x - 0.7 * w) / (0.35 * w)) ** 2 + ((y - 0.3 * h) / (0.6 * h)) ** 2))
    return colorize(sheen, color, 1.0), 0.0, False


def _flat(color):
    def make(rng):
        n = fractal(rng, 64, base=2, octaves=2)
        return colorize(n, color, 0.008), 0.05, False

    return make


MAKERS: dict[str, Callable] = {
    "plaster": _plaster,
    "plaster_warm": lambda rng: _plaster(rng, (170, 200, 215)),
    "paint_blue": lambda rng: _paint(rng, (170, 140, 110)),
    "paint_green": lambda rng: _paint(rng, (120, 160, 130)),
    "concrete": _concrete,
    "concrete_dark": lambda rng: _concrete(rng, (105, 108, 110)),
    "carpet": _carpet,
    "carpet_blue": lambda rng: _carpet(rng, (110, 70, 50)),
    "tiles": _tiles,
    "ceiling_tiles": lambda rng: _tiles(rng, (225, 228, 228), n_tiles=2, tile_m=0.6),
    "wood": _wood,
    "wood_dark": lambda rng: _wood(rng, (40, 70, 110)),
    "laminate": _laminate,
    "fabric": _fabric,
    "fabric_gray": lambda rng: _fabric(rng, (110, 110, 105)),
    "metal": _metal,
    "metal_yellow": lambda rng: _metal(rng, (40, 190, 220)),
    "corrugated": _corrugated,
    "brick": _brick_photo,
    "grass": _photo_material("grass"),
    "gravel": _photo_material("gravel"),
    "panel": _panel,
    "label": _label_sheet,
    "screen": _screen,
    "flat_white": _flat((230, 230, 230)),
    "flat_red": _flat((50, 50, 190)),
    "flat_blue": _flat((170, 90, 40)),
    "flat_gray": _flat((128, 128, 128)),
    "flat_yellow": _flat((40, 200, 220)),
}
PROCEDURAL_VARIANTS = ("panel", "label")  # makers drawn anew per instance (panel_3, label_7 ...)


@functools.lru_cache(maxsize=512)
def make_texture(name: str, seed: int) -> Texture:
    """Build the named material (``photo:<name>`` for a poster, ``panel_3`` for a panel variant).

    Cached per process: sites with the same seed share their (read-only) textures.
    """
    rng = np.random.default_rng([seed, *name.encode()])
    if name.startswith("photo:"):
        img = photo(name[6:])
        scale = 512.0 / max(img.shape[:2])
        img = cv2.resize(img, (round(img.shape[1] * scale), round(img.shape[0] * scale)), interpolation=cv2.INTER_AREA)
        return Texture.from_image(name, img, 0.0, tiled=False)
    base = name.rsplit("_", 1)[0] if name.rsplit("_", 1)[-1].isdigit() else name
    if base not in MAKERS:
        raise ValueError(f"unknown material {name!r} (valid: {', '.join(sorted(MAKERS))}, photo:<name>)")
    img, m_per_texel, textured = MAKERS[base](rng)
    tiled = m_per_texel > 0
    return Texture.from_image(name, img, m_per_texel, tiled=tiled, textured=textured)


class TextureBank:
    """Textures of one site, built on first use and kept (they are shared by every run of the site)."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self._cache: dict[str, Texture] = {}

    def __getitem__(self, name: str) -> Texture:
        tex = self._cache.get(name)
        if tex is None:
            tex = self._cache[name] = make_texture(name, self.seed)
        return tex
