"""The simulated site: rooms joined by doorways, furnished with textured solids, lit by ceiling lights.

Everything is built from planar convex faces (``Face``): walls, floors and ceilings split into tiles,
boxes (tables, cabinets, shelves, crates) and prisms (pipes, barrels, tanks) made of faces. A face knows
its texture mapping ``world = origin + s·u + t·v`` (``s, t`` in level-0 texels), which is all the
renderer needs for an exact perspective-correct warp.

Scale: map metres, z up. A robot at 1.2 m camera height patrols a loop through the rooms; walls stand
2–6 m from it, furniture and equipment are 0.2–1.5 m. The layout, materials and furniture are a pure
function of (site name, seed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from agents.sim.textures import PHOTOS, TextureBank

# ----------------------------------------------------------------------------------------------- faces


class Face:
    """A planar convex polygon with a texture mapping, belonging to one object and one room."""

    __slots__ = ("verts", "origin", "u", "v", "normal", "texture", "obj", "room")

    def __init__(self, verts, origin, u, v, texture: str, obj: int, room: int) -> None:
        self.verts = np.asarray(verts, np.float64)
        self.origin = np.asarray(origin, np.float64)
        self.u = np.asarray(u, np.float64)
        self.v = np.asarray(v, np.float64)
        n = np.cross(self.v, self.u)  # (down × right) = outward normal
        self.normal = n / np.linalg.norm(n)
        self.texture = texture
        self.obj = obj
        self.room = room

    def transformed(self, R: np.ndarray, t: np.ndarray) -> Face:
        return Face(self.verts @ R.T + t, R @ self.origin + t, R @ self.u, R @ self.v, self.texture, self.obj,
                    self.room)


def rect_faces(bank: TextureBank, top_left, right, down, width: float, height: float, texture: str, obj: int,
               room: int, tile: float = 0.0, tex_offset=(0.0, 0.0), wrap_s: float = 0.0) -> list[Face]:
    """A rectangle (optionally split into ≤ ``tile`` m pieces) mapped with one continuous texture.

    A texture without a physical texel size (a photo, a panel) is fitted to the whole rectangle; for a
    tiled one ``wrap_s`` metres shift it along ``right`` (continuity around a prism).
    """
    tl, r, d = (np.asarray(a, np.float64) for a in (top_left, right, down))
    tex = bank[texture]
    if tex.m_per_texel > 0:
        u, v = r * tex.m_per_texel, d * tex.m_per_texel
        origin = tl - tex_offset[0] * u - tex_offset[1] * v - wrap_s * r
    else:
        tw, th = tex.size
        u = r * (width / tw)
        v = d * (height / th)
        origin = tl
    nx = max(1, math.ceil(width / tile - 1e-9)) if tile > 0 else 1
    ny = max(1, math.ceil(height / tile - 1e-9)) if tile > 0 else 1
    faces = []
    for i in range(nx):
        for j in range(ny):
            a0, a1 = width * i / nx, width * (i + 1) / nx
            b0, b1 = height * j / ny, height * (j + 1) / ny
            verts = [tl + a0 * r + b0 * d, tl + a1 * r + b0 * d, tl + a1 * r + b1 * d, tl + a0 * r + b1 * d]
            faces.append(Face(verts, origin, u, v, texture, obj, room))
    return faces


# ----------------------------------------------------------------------------------------------- parts
# Parts live in an object's local frame: x = the object's front, z up, origin at the floor centre.


@dataclass(frozen=True)
class Box:
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    side: str
    top: str | None = None  # default: side
    front: str | None = None  # the +x face; default: side

    def faces(self, bank: TextureBank, obj: int, room: int, rng: np.random.Generator) -> list[Face]:
        c = np.asarray(self.center, np.float64)
        h = np.asarray(self.size, np.float64) / 2
        X, Y, Z = np.eye(3)
        out: list[Face] = []
        off = tuple(rng.uniform(0, 256, 2))
        for n, tex in ((X, self.front or self.side), (-X, self.side), (Y, self.side), (-Y, self.side)):
            down = -Z
            right = np.cross(n, down)
            hr = abs(right @ h)
            tl = c + n * abs(n @ h) - right * hr + Z * h[2]
            out += rect_faces(bank, tl, right, down, 2 * hr, 2 * h[2], tex, obj, room, tex_offset=off)
        top = self.top or self.side
        out += rect_faces(bank, c + Z * h[2] - X * h[0] - Y * h[1], Y, X, 2 * h[1], 2 * h[0], top, obj, room,
                          tex_offset=off)
        out += rect_faces(bank, c - Z * h[2] - X * h[0] + Y * h[1], -Y, X, 2 * h[1], 2 * h[0], self.side, obj,
                          room, tex_offset=off)
        return out


@dataclass(frozen=True)
class Cylinder:
    """An n-sided prism along local ``axis`` ("x", "y" or "z"), e.g. a pipe, barrel, can or tank."""

    center: tuple[float, float, float]
    axis: str
    radius: float
    length: float
    side: str
    cap: str | None = None
    sides: int = 12

    def faces(self, bank: TextureBank, obj: int, room: int, rng: np.random.Generator) -> list[Face]:
        c = np.asarray(self.center, np.float64)
        a = np.eye(3)["xyz".index(self.axis)]
        e1 = np.eye(3)[("xyz".index(self.axis) + 1) % 3]
        e2 = np.cross(a, e1)
        n_s = self.sides
        half = math.pi / n_s
        width = 2 * self.radius * math.sin(half)
        apothem = self.radius * math.cos(half)
        out: list[Face] = []
        tex = bank[self.side]
        fitted = tex.m_per_texel <= 0
        for k in range(n_s):
            ang = 2 * math.pi * (k + 0.5) / n_s
            n = math.cos(ang) * e1 + math.sin(ang) * e2
            down = -a  # texture rows run along the axis
            right = np.cross(n, down)
            mid = c + n * apothem
            tl = mid - right * width / 2 - down * self.length / 2
            if fitted:  # one label wrapped once around the prism
                tw, th = tex.size
                circ = width * n_s
                u, v = right * (circ / tw), down * (self.length / th)
                origin = tl - right * (k * width)
                out.append(Face([tl, tl + width * right, tl + width * right + self.length * down,
                                 tl + self.length * down], origin, u, v, self.side, obj, room))
            else:
                out += rect_faces(bank, tl, right, down, width, self.length, self.side, obj, room,
                                  wrap_s=k * width)
        cap = self.cap or self.side
        ctex = bank[cap]
        for sgn in (1.0, -1.0):
            n = sgn * a
            right = e1
            down = np.cross(n, right)  # cross(down, right) must equal n
            down = -down if np.dot(np.cross(down, right), n) < 0 else down
            cc = c + n * self.length / 2
            angs = [2 * math.pi * k / n_s for k in range(n_s)]
            ring = [cc + self.radius * (math.cos(t) * e1 + math.sin(t) * e2) for t in angs]
            # order vertices counter-clockwise seen from outside (along -n)
            if np.dot(np.cross(ring[1] - ring[0], ring[2] - ring[1]), n) < 0:
                ring = ring[::-1]
            m = ctex.m_per_texel if ctex.m_per_texel > 0 else 2 * self.radius / ctex.size[0]
            origin = cc - self.radius * (right + down)
            out.append(Face(ring, origin, right * m, down * m, cap, obj, room))
        return out


@dataclass(frozen=True)
class Quad:
    """A flat sheet on the local +x side (posters, signs, screens): centre, width along y, height along z."""

    center: tuple[float, float, float]
    width: float
    height: float
    texture: str

    def faces(self, bank: TextureBank, obj: int, room: int, rng: np.random.Generator) -> list[Face]:
        c = np.asarray(self.center, np.float64)
        X, Y, Z = np.eye(3)
        right = np.cross(X, -Z)
        tl = c - right * self.width / 2 + Z * self.height / 2
        return rect_faces(bank, tl, right, -Z, self.width, self.height, self.texture, obj, room)


Part = Box | Cylinder | Quad

# ----------------------------------------------------------------------------------------------- objects

SIZE_SMALL_M = 0.35  # an object's largest dimension below this is "small"
SIZE_LARGE_M = 0.8  # at or above this it is "large"; in between "medium"


def size_class(dims: tuple[float, float, float]) -> str:
    """small / medium / large from the largest dimension (thresholds SIZE_SMALL_M, SIZE_LARGE_M)."""
    m = max(dims)
    return "small" if m < SIZE_SMALL_M else ("medium" if m < SIZE_LARGE_M else "large")


@dataclass(frozen=True)
class SceneObject:
    """A rigid object: parts in its local frame, placed at (x, y, z) with heading ``yaw`` (radians)."""

    id: int
    category: str
    parts: tuple[Part, ...]
    dims: tuple[float, float, float]  # local bounding box (x depth, y width, z height), origin at floor centre
    x: float
    y: float
    z: float = 0.0
    yaw: float = 0.0
    room: int = 0
    textured: bool = True
    movable: bool = True
    support: float | None = None  # height (above z) of a flat top that can carry small objects
    seed: int = 0

    def rotation(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    @property
    def center(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.z + self.dims[2] / 2)

    @property
    def size(self) -> str:
        return size_class(self.dims)

    def footprint(self, margin: float = 0.0) -> np.ndarray:
        """(4, 2) corners of the object's rotated ground rectangle, grown by ``margin``."""
        hx, hy = self.dims[0] / 2 + margin, self.dims[1] / 2 + margin
        pts = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        R = self.rotation()[:2, :2]
        return pts @ R.T + np.array([self.x, self.y])

    def faces(self, bank: TextureBank) -> list[Face]:
        rng = np.random.default_rng([self.seed, self.id])
        R, t = self.rotation(), np.array([self.x, self.y, self.z])
        out: list[Face] = []
        for p in self.parts:
            out += [f.transformed(R, t) for f in p.faces(bank, self.id, self.room, rng)]
        return out

    def placed(self, x: float, y: float, yaw: float, z: float | None = None, new_id: int | None = None,
               room: int | None = None) -> SceneObject:
        return replace(self, x=x, y=y, yaw=yaw, z=self.z if z is None else z,
                       id=self.id if new_id is None else new_id, room=self.room if room is None else room)


def footprints_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test for two convex (4, 2) ground polygons."""
    for poly in (a, b):
        for i in range(len(poly)):
            edge = poly[(i + 1) % len(poly)] - poly[i]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


# ----------------------------------------------------------------------------------------------- furniture
# Makers return (category, parts, dims, textured, support). ``m`` is a dict of the site's materials.


def _table(rng, m):
    w, d, h = rng.uniform(1.0, 1.6), rng.uniform(0.6, 0.8), rng.uniform(0.7, 0.76)
    leg, top = 0.04, 0.03
    parts = [Box((0, 0, h - top / 2), (d, w, top), m["table"])]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(Box((sx * (d / 2 - leg), sy * (w / 2 - leg), (h - top) / 2), (leg, leg, h - top), "metal"))
    return "table", parts, (d, w, h), False, h


def _cabinet(rng, m):
    w, d, h = rng.uniform(0.4, 0.9), rng.uniform(0.4, 0.55), rng.choice([0.75, 1.1, 1.4, 1.9])
    front = rng.choice([m["cabinet"], f"label_{rng.integers(100)}", f"panel_{rng.integers(100)}"])
    parts = [Box((0, 0, h / 2), (d, w, h), m["cabinet"], front=str(front))]
    return "cabinet", parts, (d, w, h), True, h if h < 1.2 else None


def _shelf(rng, m):
    w, d, h = rng.uniform(0.8, 1.4), rng.uniform(0.3, 0.45), rng.uniform(1.5, 2.0)
    t = 0.025
    parts = [Box((0, sy * (w / 2 - t / 2), h / 2), (d, t, h), m["shelf"]) for sy in (-1, 1)]
    parts.append(Box((-d / 2 + 0.005, 0, h / 2), (0.01, w - 2 * t, h), m["shelf"]))
    n = int(rng.integers(3, 6))
    for i in range(n + 1):
        z = 0.08 + i * (h - 0.1) / n
        parts.append(Box((0, 0, z), (d, w - 2 * t, t), m["shelf"]))
        if i < n and rng.random() < 0.85:  # a row of books / boxes, printed spines facing out
            bh = rng.uniform(0.15, 0.8 * (h - 0.1) / n)
            bw = rng.uniform(0.4, 1.0) * (w - 2 * t)
            parts.append(Box((0.0, rng.uniform(-1, 1) * (w - 2 * t - bw) / 2, z + t / 2 + bh / 2),
                             (d * 0.8, bw, bh), m["cabinet"], front=f"label_{rng.integers(1000)}"))
    return "shelf", parts, (d, w, h), True, None


def _sofa(rng, m):
    w, d = rng.uniform(1.4, 2.0), rng.uniform(0.8, 0.9)
    fab = m["fabric"]
    parts = [Box((0.05, 0, 0.22), (d - 0.1, w, 0.44), fab), Box((-d / 2 + 0.1, 0, 0.45), (0.2, w, 0.9), fab)]
    parts += [Box((0.0, sy * (w / 2 - 0.09), 0.3), (d, 0.18, 0.6), fab) for sy in (-1, 1)]
    return "sofa", parts, (d, w, 0.9), False, None


def _crate(rng, m):
    s = rng.uniform(0.4, 1.1)
    dims = (s * rng.uniform(0.8, 1.2), s * rng.uniform(0.8, 1.4), s * rng.uniform(0.6, 1.0))
    front = f"label_{rng.integers(1000)}" if rng.random() < 0.5 else None
    parts = [Box((0, 0, dims[2] / 2), dims, m["crate"], front=front)]
    if rng.random() < 0.4:  # a second crate stacked on top
        d2 = tuple(v * rng.uniform(0.6, 0.9) for v in dims)
        parts.append(Box((0, 0, dims[2] + d2[2] / 2), d2, m["crate"]))
        dims = (dims[0], dims[1], dims[2] + d2[2])
    return "crate", parts, dims, True, dims[2] if dims[2] < 1.1 else None


def _barrel(rng, m):
    r, h = rng.uniform(0.25, 0.32), rng.uniform(0.8, 0.95)
    side = str(rng.choice(["flat_blue", "flat_red", "metal", "metal_yellow"]))
    return "barrel", [Cylinder((0, 0, h / 2), "z", r, h, side, "metal")], (2 * r, 2 * r, h), side.startswith("metal"), h


def _tank(rng, m):
    r, h = rng.uniform(0.45, 0.8), rng.uniform(1.8, 2.6)
    parts = [Cylinder((0, 0, h / 2), "z", r, h, "metal", sides=16),
             Cylinder((r + 0.05, 0, h * 0.6), "x", 0.06, 0.2, "metal_yellow", sides=8),
             Quad((r * 0.98 + 0.005, 0, h * 0.75), r * 0.6, r * 0.4, f"label_{rng.integers(1000)}")]
    return "tank", parts, (2 * r, 2 * r, h), True, None


def _rack(rng, m):
    w, d, h = rng.uniform(1.8, 2.6), rng.uniform(0.8, 1.0), rng.uniform(2.2, 3.2)
    up = 0.08
    parts = [Box((sx * (d / 2 - up / 2), sy * (w / 2 - up / 2), h / 2), (up, up, h), "metal_yellow")
             for sx in (-1, 1) for sy in (-1, 1)]
    levels = int(rng.integers(2, 4))
    for i in range(levels):
        z = 0.15 + i * (h - 0.3) / levels
        parts.append(Box((d / 2 - up / 2, 0, z), (up, w - 2 * up, 0.1), "flat_blue"))
        parts.append(Box((0, 0, z - 0.06), (d - 2 * up, w - 2 * up, 0.02), m["crate"]))
        y = -w / 2 + up
        while y < w / 2 - up - 0.4:
            bw = rng.uniform(0.35, 0.7)
            bh = rng.uniform(0.25, 0.8 * (h - 0.3) / levels)
            if y + bw > w / 2 - up:
                break
            tex = str(rng.choice([m["crate"], f"label_{rng.integers(1000)}", "corrugated"]))
            parts.append(Box((0, y + bw / 2, z + bh / 2 - 0.05), (d * 0.8, bw * 0.95, bh), m["crate"], front=tex))
            y += bw + rng.uniform(0.02, 0.2)
    return "rack", parts, (d, w, h), True, None


def _control_cabinet(rng, m):
    w, d, h = rng.uniform(0.6, 1.2), rng.uniform(0.35, 0.6), rng.uniform(1.4, 2.0)
    parts = [Box((0, 0, h / 2), (d, w, h), "metal", front=f"panel_{rng.integers(1000)}")]
    return "control_cabinet", parts, (d, w, h), True, None


def _tv_wall(rng, m):
    w = rng.uniform(1.0, 1.5)
    h = w * 9 / 16
    parts = [Box((0.03, 0, 1.0 + h / 2), (0.05, w, h), "flat_gray", front="screen")]
    return "tv", parts, (0.06, w, 1.0 + h), False, None


def _poster(rng, m):
    name = str(rng.choice(PHOTOS))
    w = rng.uniform(0.5, 1.1)
    h = w * rng.uniform(0.65, 1.3)
    zc = rng.uniform(1.1, 1.9) if h < 1.0 else 1.6
    return "poster", [Quad((0.004, 0, zc), w, h, f"photo:{name}")], (0.008, w, zc + h / 2), True, None


def _sign(rng, m):
    w, h = rng.uniform(0.3, 0.6), rng.uniform(0.2, 0.4)
    zc = rng.uniform(1.3, 1.9)
    return "sign", [Quad((0.004, 0, zc), w, h, f"label_{rng.integers(1000)}")], (0.008, w, zc + h / 2), True, None


def _pipes(rng, m, length: float, height: float):
    """Horizontal pipes running along a wall (plant rooms)."""
    parts = []
    z = rng.uniform(2.25, max(2.3, height - 0.35))  # above door height: pipes may cross doorways
    for _ in range(int(rng.integers(1, 4))):
        r = rng.uniform(0.04, 0.12)
        parts.append(Cylinder((r + 0.05, 0, z), "y", r, length, str(rng.choice(["metal", "metal_yellow",
                                                                                 "flat_red", "flat_gray"])),
                              sides=10))
        z -= 2 * r + rng.uniform(0.05, 0.3)
        if z < 2.2:
            break
    return "pipes", parts, (0.35, length, height), True, None


FURNITURE = {
    "table": _table, "cabinet": _cabinet, "shelf": _shelf, "sofa": _sofa, "crate": _crate, "barrel": _barrel,
    "tank": _tank, "rack": _rack, "control_cabinet": _control_cabinet,
}
WALL_ITEMS = {"poster": _poster, "sign": _sign, "tv": _tv_wall}


# ----------------------------------------------------------------------------------------------- sites


@dataclass(frozen=True)
class SiteSpec:
    """What makes one named site: layout, materials, what stands along the walls, lighting."""

    grid: tuple[int, int]  # rooms along x, along y (a loop: nx ≥ 2, ny == 2)
    room: tuple[float, float]  # room size x, y in metres
    height: float
    walls: tuple[str, ...]
    floors: tuple[str, ...]
    ceiling: str
    materials: dict = field(default_factory=dict)
    furniture: dict = field(default_factory=dict)  # maker name -> weight
    wall_items: dict = field(default_factory=dict)
    pipes: float = 0.0  # probability a wall carries pipes
    light: float = 1.0  # light intensity scale (dim variants)
    ambient: float = 0.45


_OFFICE = SiteSpec(
    grid=(3, 2), room=(5.0, 4.5), height=2.7,
    walls=("plaster", "plaster_warm", "paint_blue", "paint_green", "brick"),
    floors=("carpet", "carpet_blue", "tiles", "wood"), ceiling="ceiling_tiles",
    materials={"table": "laminate", "cabinet": "wood_dark", "shelf": "wood", "fabric": "fabric", "crate": "wood"},
    furniture={"table": 3, "cabinet": 3, "shelf": 2, "sofa": 1},
    wall_items={"poster": 3, "sign": 1, "tv": 1},
)
SITES: dict[str, SiteSpec] = {
    "office": _OFFICE,
    "office-dim": replace(_OFFICE, light=0.55, ambient=0.3),
    "demo": replace(_OFFICE, grid=(2, 2)),
    "warehouse": SiteSpec(
        grid=(2, 2), room=(8.0, 7.0), height=4.5,
        walls=("corrugated", "concrete", "brick", "paint_green"),
        floors=("concrete", "concrete_dark"), ceiling="metal",
        materials={"table": "wood", "cabinet": "metal", "shelf": "metal", "fabric": "fabric_gray",
                   "crate": "wood"},
        furniture={"rack": 3, "crate": 4, "barrel": 2, "table": 1, "cabinet": 1},
        wall_items={"sign": 2, "poster": 1},
    ),
    "plant": SiteSpec(
        grid=(3, 2), room=(6.0, 5.0), height=3.5,
        walls=("concrete", "paint_blue", "brick", "corrugated"),
        floors=("concrete", "gravel", "concrete_dark"), ceiling="concrete",
        materials={"table": "metal", "cabinet": "metal", "shelf": "metal", "fabric": "fabric_gray",
                   "crate": "wood"},
        furniture={"tank": 2, "control_cabinet": 3, "barrel": 2, "cabinet": 1, "crate": 1},
        wall_items={"sign": 2, "poster": 1, "tv": 0.5},
        pipes=0.6,
    ),
}


@dataclass(frozen=True)
class Room:
    index: int
    x0: float
    y0: float
    x1: float
    y1: float
    height: float

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return self.x0 + margin <= x <= self.x1 - margin and self.y0 + margin <= y <= self.y1 - margin


@dataclass(frozen=True)
class Light:
    position: tuple[float, float, float]
    intensity: float
    room: int


DOOR_WIDTH, DOOR_HEIGHT = 1.3, 2.1
OBJECT_PATH_CLEARANCE = 0.75  # metres kept free around the patrol path (path deviation + camera offset)


def loop_order(nx: int, ny: int) -> list[tuple[int, int]]:
    """The rooms of an nx×2 grid in patrol order around a loop (bottom row →, top row ←)."""
    if ny != 2 or nx < 2:
        raise ValueError(f"a site is a loop of rooms: its grid must be nx × 2 with nx ≥ 2, got {nx} × {ny}")
    return [(i, 0) for i in range(nx)] + [(i, 1) for i in reversed(range(nx))]


def chaikin(points: np.ndarray, closed: bool, iterations: int = 4) -> np.ndarray:
    """Corner-cutting smoothing: a polyline becomes a smooth path through (near) its waypoints."""
    p = np.asarray(points, np.float64)
    for _ in range(iterations):
        q = np.roll(p, -1, axis=0) if closed else p[1:]
        a = p if closed else p[:-1]
        new = np.empty((2 * len(a), 2))
        new[0::2] = 0.75 * a + 0.25 * q
        new[1::2] = 0.25 * a + 0.75 * q
        p = new if closed else np.vstack([points[:1], new, points[-1:]])
    return p


class Path:
    """A smooth 2-D patrol path sampled by arc length; closed paths wrap around."""

    def __init__(self, points: np.ndarray, closed: bool) -> None:
        pts = np.asarray(points, np.float64)
        if len(pts) < 2:
            raise ValueError("a path needs at least two waypoints")
        if closed:
            pts = np.vstack([pts, pts[:1]])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-9])
        pts = pts[keep]
        self.points = pts
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        self.closed = closed
        self.length = float(self.s[-1])

    def _wrap(self, s):
        s = np.asarray(s, np.float64)
        return np.mod(s, self.length) if self.closed else np.clip(s, 0.0, self.length)

    def position(self, s) -> np.ndarray:
        s = self._wrap(s)
        return np.stack([np.interp(s, self.s, self.points[:, 0]), np.interp(s, self.s, self.points[:, 1])], -1)

    def heading(self, s, ds: float = 0.15) -> np.ndarray:
        """Tangent angle (radians) by central differences over ±``ds`` metres (smooth at joints)."""
        s = np.asarray(s, np.float64)
        a, b = self.position(s - ds), self.position(s + ds)
        d = b - a
        return np.arctan2(d[..., 1], d[..., 0])

    def distance_to(self, xy) -> np.ndarray:
        """Shortest distance from points (…, 2) to the path polyline."""
        xy = np.atleast_2d(np.asarray(xy, np.float64))
        a, b = self.points[:-1], self.points[1:]
        ab = b - a
        t = np.clip(((xy[:, None, :] - a[None]) * ab[None]).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
        proj = a[None] + t[..., None] * ab[None]
        return np.linalg.norm(xy[:, None, :] - proj, axis=-1).min(1)


class Site:
    """A deterministic simulated site; ``run(...)`` gives reference and query runs through it."""

    def __init__(self, name: str, seed: int) -> None:
        if name not in SITES:
            raise ValueError(f"unknown site {name!r} (valid: {', '.join(sorted(SITES))})")
        self.name = name
        self.seed = int(seed)
        self.spec = SITES[name]
        self.bank = TextureBank(self.seed)
        self.rooms: list[Room] = []
        self.structure: list[Face] = []
        self.objects: list[SceneObject] = []
        self.lights: list[Light] = []
        self._faces_cache: dict[tuple, list[Face]] = {}
        rng = np.random.default_rng([self.seed, 1])
        self._build_rooms(rng)
        self.paths: dict[str, Path] = {}
        self._build_paths(rng)
        self._furnish(rng)

    # -- layout
    def _build_rooms(self, rng: np.random.Generator) -> None:
        sp = self.spec
        nx, ny = sp.grid
        order = loop_order(nx, ny)
        W, D = sp.room
        idx = {}
        for k, (i, j) in enumerate(order):
            idx[(i, j)] = k
            self.rooms.append(Room(k, i * W, j * D, (i + 1) * W, (j + 1) * D, sp.height))
        # doors between consecutive rooms of the loop: (room, side) -> centre coordinate along the wall
        self.doors: dict[tuple[int, str], float] = {}
        pairs = list(zip(order, order[1:] + order[:1], strict=True))  # the loop closes
        for a, b in pairs:
            ra, rb = self.rooms[idx[a]], self.rooms[idx[b]]
            if a[0] != b[0]:  # neighbours along x: door in the shared x wall, centred in y
                c = (ra.y0 + ra.y1) / 2
                sa, sb = ("E", "W") if b[0] > a[0] else ("W", "E")
            else:
                c = (ra.x0 + ra.x1) / 2
                sa, sb = ("N", "S") if b[1] > a[1] else ("S", "N")
            self.doors[(ra.index, sa)] = c
            self.doors[(rb.index, sb)] = c
        for room in self.rooms:
            self._room_faces(room, rng)
            for fx in (0.3, 0.7) if W > 6 else (0.5,):
                for fy in (0.3, 0.7) if D > 6 else (0.5,):
                    pos = (room.x0 + fx * W, room.y0 + fy * D, sp.height - 0.05)
                    self.lights.append(Light(pos, sp.light * rng.uniform(0.85, 1.15), room.index))

    def wall_segments(self, room: Room):
        """The four inner walls: (side, start corner, direction along the wall, length, inward normal)."""
        return [
            ("S", np.array([room.x0, room.y0]), np.array([1.0, 0.0]), room.x1 - room.x0, np.array([0.0, 1.0])),
            ("E", np.array([room.x1, room.y0]), np.array([0.0, 1.0]), room.y1 - room.y0, np.array([-1.0, 0.0])),
            ("N", np.array([room.x1, room.y1]), np.array([-1.0, 0.0]), room.x1 - room.x0, np.array([0.0, -1.0])),
            ("W", np.array([room.x0, room.y1]), np.array([0.0, -1.0]), room.y1 - room.y0, np.array([1.0, 0.0])),
        ]

    def door_interval(self, room: Room, side: str, start: np.ndarray, direction: np.ndarray):
        if (room.index, side) not in self.doors:
            return None
        c = self.doors[(room.index, side)]
        along = c - (start[0] if direction[0] != 0 else start[1])
        along *= direction[0] if direction[0] != 0 else direction[1]
        return along - DOOR_WIDTH / 2, along + DOOR_WIDTH / 2

    def _room_faces(self, room: Room, rng: np.random.Generator) -> None:
        sp = self.spec
        H = room.height
        obj = 1 + room.index  # structure ids: 1..n_rooms
        Z = np.array([0.0, 0.0, 1.0])
        for side, start, dirn, length, normal in self.wall_segments(room):
            tex = str(rng.choice(sp.walls))
            off = tuple(rng.uniform(0, 512, 2))
            n3 = np.array([normal[0], normal[1], 0.0])
            right = np.cross(n3, -Z)  # seen from inside, "right" runs along the wall
            d3 = np.array([dirn[0], dirn[1], 0.0])
            s3 = np.array([start[0], start[1], 0.0])
            # texture origin shared by all pieces of this wall so it runs on without seams
            if right @ d3 < 0:  # walk the wall from the viewer's left to right
                s3, d3 = s3 + d3 * length, -d3
                flip = True
            else:
                flip = False
            door = self.door_interval(room, side, np.array(start), np.array(dirn))
            if door is not None and flip:
                door = (length - door[1], length - door[0])
            pieces = [(0.0, length, 0.0, H)]
            if door is not None:
                pieces = [(0.0, door[0], 0.0, H), (door[1], length, 0.0, H), (door[0], door[1], DOOR_HEIGHT, H)]
            tex_t = self.bank[tex]
            u, v = right * tex_t.m_per_texel, -Z * tex_t.m_per_texel
            origin = s3 + Z * H - off[0] * u - off[1] * v
            for a0, a1, z0, z1 in pieces:
                if a1 - a0 < 1e-6:
                    continue
                for tl, w, h in self._tiles(s3 + d3 * a0 + Z * z1, d3, a1 - a0, z1 - z0):
                    verts = [tl, tl + w * d3, tl + w * d3 - h * Z, tl - h * Z]
                    self.structure.append(Face(verts, origin, u, v, tex, obj, room.index))
        floor = str(rng.choice(sp.floors))
        for tex, z, down in ((floor, 0.0, np.array([0.0, -1.0, 0.0])), (sp.ceiling, H, np.array([0.0, 1.0, 0.0]))):
            tx = self.bank[tex]
            n = np.array([0.0, 0.0, 1.0]) if z == 0.0 else np.array([0.0, 0.0, -1.0])
            right = np.cross(n, down)
            tl = np.array([room.x0 if right[0] > 0 else room.x1, room.y1 if down[1] < 0 else room.y0, z])
            off = tuple(rng.uniform(0, 512, 2))
            u, v = right * tx.m_per_texel, down * tx.m_per_texel
            origin = tl - off[0] * u - off[1] * v
            W, D = room.x1 - room.x0, room.y1 - room.y0
            for t0, w, h in self._tiles(tl, right, W, D, vertical=down):
                verts = [t0, t0 + w * right, t0 + w * right + h * down, t0 + h * down]
                self.structure.append(Face(verts, origin, u, v, tex, obj, room.index))

    @staticmethod
    def _tiles(tl, along, width, height, vertical=None, tile: float = 1.6):
        """Split a rectangle into ≤ ``tile`` m pieces (so texture level-of-detail suits each piece)."""
        vert = np.array([0.0, 0.0, -1.0]) if vertical is None else vertical
        nx, ny = max(1, math.ceil(width / tile)), max(1, math.ceil(height / tile))
        w, h = width / nx, height / ny
        for i in range(nx):
            for j in range(ny):
                yield tl + along * (i * w) + vert * (j * h), w, h

    def _build_paths(self, rng: np.random.Generator) -> None:
        """The main patrol loop: door to room centre to door, smoothed; "second" starts half-way round."""
        nx, ny = self.spec.grid
        order = loop_order(nx, ny)
        pts = []
        for k, room in enumerate(self.rooms):
            cx, cy = (room.x0 + room.x1) / 2, (room.y0 + room.y1) / 2
            wig = rng.uniform(-0.35, 0.35)
            i, j = order[k]
            nxt = order[(k + 1) % len(order)]
            pts.append((cx + (wig if nxt[0] == i else 0.0), cy + (wig if nxt[1] == j else 0.0)))
            b = self.rooms[(k + 1) % len(self.rooms)]
            pts.append(((cx + (b.x0 + b.x1) / 2) / 2, (cy + (b.y0 + b.y1) / 2) / 2))  # the door
        main = Path(chaikin(np.array(pts), closed=True), closed=True)
        self.paths["main"] = main
        half = main.length / 2
        ss = np.linspace(half, half + main.length, 2000, endpoint=False)
        self.paths["second"] = Path(main.position(ss), closed=True)

    # -- furniture
    def _next_id(self) -> int:
        return 1000 + len(self.objects)

    def free_spot(self, obj: SceneObject, others: list[SceneObject], path: Path | None = None) -> bool:
        """True if ``obj`` stands inside its room, clear of other objects and of the patrol paths."""
        room = self.rooms[obj.room]
        fp = obj.footprint()
        if not all(room.contains(x, y, -0.01) for x, y in fp):
            return False
        for p in [path] if path is not None else self.paths.values():
            if p.distance_to(np.vstack([fp, [[obj.x, obj.y]]])).min() < OBJECT_PATH_CLEARANCE:
                return False
        # keep door openings free
        for (ri, side), c in self.doors.items():
            if ri != obj.room:
                continue
            r = self.rooms[ri]
            if side in ("E", "W"):
                x = r.x1 if side == "E" else r.x0
                door_fp = np.array([[x - 1.0, c - DOOR_WIDTH / 2], [x + 1.0, c - DOOR_WIDTH / 2],
                                    [x + 1.0, c + DOOR_WIDTH / 2], [x - 1.0, c + DOOR_WIDTH / 2]])
            else:
                y = r.y1 if side == "N" else r.y0
                door_fp = np.array([[c - DOOR_WIDTH / 2, y - 1.0], [c + DOOR_WIDTH / 2, y - 1.0],
                                    [c + DOOR_WIDTH / 2, y + 1.0], [c - DOOR_WIDTH / 2, y + 1.0]])
            if footprints_overlap(fp, door_fp):
                return False
        return not any(o.z < obj.z + obj.dims[2] and obj.z < o.z + o.dims[2]
                       and footprints_overlap(fp, o.footprint(0.05))
                       for o in others if o.room == obj.room and o.category != "pipes")  # pipes run overhead

    def _furnish(self, rng: np.random.Generator) -> None:
        sp = self.spec
        names, weights = list(sp.furniture), list(sp.furniture.values())
        weights = np.asarray(weights, float) / sum(weights)
        wnames, wweights = list(sp.wall_items), list(sp.wall_items.values())
        wweights = np.asarray(wweights, float) / sum(wweights)
        mats = sp.materials
        for room in self.rooms:
            for side, start, dirn, length, normal in self.wall_segments(room):
                door = self.door_interval(room, side, start, dirn)
                yaw = math.atan2(normal[1], normal[0])
                # pipes along the whole wall (plant)
                if sp.pipes and rng.random() < sp.pipes:
                    cat, parts, dims, tex, sup = _pipes(rng, mats, length - 0.1, room.height)
                    mid = start + dirn * length / 2 + normal * dims[0] / 2
                    self.objects.append(SceneObject(self._next_id(), cat, tuple(parts), dims, float(mid[0]),
                                                    float(mid[1]), 0.0, yaw, room.index, tex, False, sup,
                                                    self.seed))
                a = rng.uniform(0.1, 0.6)
                while a < length - 0.4:
                    if door is not None and door[0] - 0.15 < a + 0.4 and a < door[1] + 0.15:
                        a = door[1] + 0.2
                        continue
                    on_wall = rng.random() < 0.35
                    maker = WALL_ITEMS[str(rng.choice(wnames, p=wweights))] if on_wall else \
                        FURNITURE[str(rng.choice(names, p=weights))]
                    cat, parts, dims, tex, sup = maker(rng, mats)
                    w = dims[1]
                    if a + w > length - 0.05 or (door is not None and a < door[1] and a + w > door[0]):
                        a += 0.3
                        continue
                    c = start + dirn * (a + w / 2) + normal * (dims[0] / 2 + (0.0 if on_wall else 0.03))
                    o = SceneObject(self._next_id(), cat, tuple(parts), dims, float(c[0]), float(c[1]), 0.0, yaw,
                                    room.index, tex, not on_wall, sup, self.seed)
                    if self.free_spot(o, self.objects):
                        self.objects.append(o)
                        self._maybe_add_items(o, rng)
                        a += w + rng.uniform(0.05, 0.5)
                    else:
                        a += 0.25
            self._furnish_interior(room, rng, names, weights)

    def _furnish_interior(self, room: Room, rng: np.random.Generator, names, weights) -> None:
        """Free-standing furniture away from the walls (clutter the robot sees from several sides)."""
        placed, wanted = 0, int(rng.integers(2, 5))
        for _ in range(25):
            if placed >= wanted:
                break
            cat, parts, dims, tex, sup = FURNITURE[str(rng.choice(names, p=weights))](rng, self.spec.materials)
            if cat in ("shelf", "rack", "sofa"):
                continue
            x = rng.uniform(room.x0 + 0.5, room.x1 - 0.5)
            y = rng.uniform(room.y0 + 0.5, room.y1 - 0.5)
            o = SceneObject(self._next_id(), cat, tuple(parts), dims, float(x), float(y), 0.0,
                            float(rng.uniform(0, 2 * math.pi)), room.index, tex, True, sup, self.seed)
            if self.free_spot(o, self.objects):
                self.objects.append(o)
                self._maybe_add_items(o, rng)
                placed += 1

    def _maybe_add_items(self, host: SceneObject, rng: np.random.Generator) -> None:
        """Small things on table tops and low cabinets (monitors, books, mugs) — separate, removable."""
        if host.support is None or rng.random() < 0.3:
            return
        for _ in range(int(rng.integers(1, 3))):
            cat, parts, dims, tex = small_item(rng)
            R = host.rotation()[:2, :2]
            lx = rng.uniform(-1, 1) * max(host.dims[0] / 2 - dims[0] / 2 - 0.03, 0)
            ly = rng.uniform(-1, 1) * max(host.dims[1] / 2 - dims[1] / 2 - 0.03, 0)
            x, y = R @ np.array([lx, ly]) + np.array([host.x, host.y])
            o = SceneObject(self._next_id(), cat, tuple(parts), dims, float(x), float(y), host.z + host.support,
                            host.yaw + rng.uniform(-0.4, 0.4), host.room, tex, True, None, self.seed)
            if all(not footprints_overlap(o.footprint(), p.footprint()) for p in self.objects
                   if p.z > 0 and p.room == o.room):
                self.objects.append(o)

    def object_faces(self, obj: SceneObject) -> list[Face]:
        key = (obj.id, obj.x, obj.y, obj.z, obj.yaw)
        faces = self._faces_cache.get(key)
        if faces is None:
            faces = self._faces_cache[key] = obj.faces(self.bank)
        return faces

    def room_at(self, x: float, y: float) -> int | None:
        for r in self.rooms:
            if r.contains(x, y):
                return r.index
        return None

    def run(self, kind: str = "reference", **kw):
        """A reference or query run through this site — see ``agents.sim.runs.make_run``."""
        from agents.sim.runs import make_run

        return make_run(self, kind, **kw)


def small_item(rng: np.random.Generator, textured: bool | None = None):
    """A small object (book, mug, box, can, monitor): (category, parts, dims, textured)."""
    kinds = 4 if textured is None else 3  # the monitor (kind 3) is mostly a textureless screen
    textured = bool(rng.random() < 0.75) if textured is None else textured
    kind = int(rng.integers(0, kinds))
    if not textured:
        col = str(rng.choice(["flat_red", "flat_blue", "flat_white", "flat_yellow", "flat_gray"]))
        if kind % 2 == 0:
            s = rng.uniform(0.12, 0.3, 3)
            return "box", [Box((0, 0, s[2] / 2), tuple(s), col)], tuple(s), False
        r, h = rng.uniform(0.04, 0.1), rng.uniform(0.1, 0.3)
        return "can", [Cylinder((0, 0, h / 2), "z", r, h, col, sides=10)], (2 * r, 2 * r, h), False
    if kind == 0:
        r, h = rng.uniform(0.04, 0.08), rng.uniform(0.1, 0.25)
        photo = str(rng.choice(["coffee", "chelsea", "cat", "rocket", "astronaut"]))
        return "can", [Cylinder((0, 0, h / 2), "z", r, h, f"photo:{photo}", "metal", sides=12)], (2 * r, 2 * r, h), True
    if kind == 1:
        s = (rng.uniform(0.15, 0.25), rng.uniform(0.04, 0.08), rng.uniform(0.2, 0.3))
        return "book", [Box((0, 0, s[2] / 2), s, f"label_{rng.integers(1000)}")], s, True
    if kind == 2:
        s = tuple(rng.uniform(0.12, 0.3, 3))
        photo = str(rng.choice(PHOTOS))
        return "box", [Box((0, 0, s[2] / 2), s, "corrugated", top=f"photo:{photo}", front=f"photo:{photo}")], s, True
    w = rng.uniform(0.3, 0.34)
    parts = [Box((0, 0, 0.05), (0.12, 0.1, 0.1), "flat_gray"), Box((0.0, 0, 0.1 + w * 0.3), (0.03, w, w * 0.6),
                                                                    "flat_gray", front="screen")]
    return "monitor", parts, (0.12, w, 0.1 + w * 0.6), False


def make_site(name: str, seed: int) -> Site:
    """The site ``name`` (one of ``SITES``) built deterministically from ``seed``."""
    return Site(name, seed)
