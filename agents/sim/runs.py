"""Runs through a simulated site: a robot path, a camera and a pose stream, changes and nuisances.

A *reference* run is the clean patrol. A *query* run patrols the same site later with injected changes
(objects added, removed, moved — the anomalies) and nuisances (path deviation, localisation noise,
lighting, sensor noise, blur, exposure — not anomalies). Ground truth per query frame is exact: it comes
from the renderer's object-id and depth buffers.

Timing: the camera runs at ``cam_rate_hz`` (stamps with ~1 ms jitter), the pose stream (lidar odometry:
the robot *base* in the map frame) at ``pose_rate_hz`` with its own phase, starting 0.5 s before the
first frame and ending 0.5 s after the last, so every frame stamp can be interpolated. The camera pose of a
frame is ``base(t) ∘ extrinsics``; ``SimFrame.true_camera_pose`` is the exact one, ``SimRun.poses`` the
reported (noisy) base poses.

Ground truth rules (``GtObject``):
- ``added``: the pixels where the object-id buffer of the query render shows the object.
- ``removed``: the pixels where the object *would* be seen from the query pose if it were still there —
  its own render from that pose, where it is nearer than everything in the query scene.
- ``moved``: one ``moved`` entry where the object is now (a new id) and one ``removed`` entry where it was
  (its old id), each listed only if visible.
- Objects with fewer than ``MIN_VISIBLE_PX`` (150) visible pixels are not listed (slivers at the image
  border or behind other objects are not fair targets).
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from agents.sim.render import Lighting, LightRegion, PreparedScene, RenderResult, render
from agents.sim.site import Box, Path, SceneObject, Site, footprints_overlap, small_item
from fleet.conf import ConfigError, merge_conf
from fleet.geometry import OPTICAL_FROM_BASE_FORWARD, CameraModel, Pose, StampedPose

logger = logging.getLogger(__name__)

MIN_VISIBLE_PX = 150
REFERENCE_EPOCH = 1_765_584_000.0  # 2025-12-13 00:00 UTC: reference runs start here
DEFAULT_CAMERA = CameraModel(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0)
# base → camera as in fleet.toml: 0.2 m ahead, 1.2 m up, looking along base +x
DEFAULT_EXTRINSICS = Pose((0.2, 0.0, 1.2), tuple(float(q) for q in OPTICAL_FROM_BASE_FORWARD.as_quat()))

DEFAULT_CHANGES: dict[str, Any] = {
    "added": 3,  # foreign objects added
    "removed": 1,  # site objects taken away
    "moved": 1,  # site objects displaced on the floor
    "sizes": ["small", "medium", "large"],  # size classes added objects are drawn from
    "textureless": 0.3,  # share of added objects without texture (flat paint, a dark screen)
    "on_furniture": 0.5,  # share of small added objects put on a table or cabinet top
    "move_m": [0.5, 1.2],  # displacement of moved objects, metres
    "view_m": [1.8, 4.0],  # distance ahead of the robot at which changes are placed
    "clear_fraction": 0.3,  # the last part of the run is kept free of changes (change-free frames)
}
NO_CHANGES = {"added": 0, "removed": 0, "moved": 0}

DEFAULT_NUISANCES: dict[str, Any] = {
    "path_offset_m": 0.0,  # lateral deviation from the nominal path (smooth, ≤ this amplitude)
    "heading_deg": 0.0,  # heading deviation amplitude
    "speed": 1.0,  # speed factor (frames fall at other places than in the reference)
    "pose_noise_m": 0.0,  # localisation error of the reported poses: smooth bias + jitter, metres
    "pose_noise_deg": 0.0,  # same for yaw, degrees
    "light_gain": 1.0,  # global light level
    "light_regions": 0,  # local shadows / bright patches fixed in the world
    "region_gain": [0.45, 1.7],  # their gain range (< 1 shadow, > 1 bright)
    "exposure": 1.0,  # camera exposure factor
    "exposure_jitter": 0.0,  # per-frame relative std (auto exposure hunting)
    "noise": 2.0,  # sensor noise std in grey levels (signal-dependent part added on top)
    "blur_px": 0.6,  # optical blur sigma, pixels
    "motion_blur_px": 0.0,  # motion blur length, pixels
    "vignetting": 0.15,  # relative darkening in the corners
}
NUISANCE_PRESETS: dict[str, dict[str, Any]] = {
    "none": {},
    "mild": {"path_offset_m": 0.15, "heading_deg": 5.0, "speed": 0.95, "pose_noise_m": 0.03, "pose_noise_deg": 1.0,
             "light_gain": 0.9, "light_regions": 1, "exposure_jitter": 0.03, "noise": 3.0, "blur_px": 0.8},
    "hard": {"path_offset_m": 0.3, "heading_deg": 10.0, "speed": 0.9, "pose_noise_m": 0.08,
             "pose_noise_deg": 2.5, "light_gain": 0.75, "light_regions": 3, "exposure": 1.15,
             "exposure_jitter": 0.08, "noise": 5.0, "blur_px": 1.2, "motion_blur_px": 4.0, "vignetting": 0.3},
}


@dataclass
class GtObject:
    """One changed object visible in a query frame. ``bbox`` = (x0, y0, x1, y1), x1/y1 exclusive."""

    id: int
    kind: str  # added | removed | moved
    bbox: tuple[int, int, int, int]
    mask: np.ndarray  # bool H×W
    world: tuple[float, float, float]  # object centre in the map frame, metres
    size: str  # small | medium | large (largest dimension < 0.35 m / < 0.8 m / larger)
    textured: bool
    category: str = ""


@dataclass
class SimFrame:
    stamp: float
    image: np.ndarray  # H×W×3 BGR uint8
    gt: list[GtObject]
    true_camera_pose: Pose  # camera → map, exact
    index: int


@dataclass(frozen=True)
class Change:
    kind: str  # added | removed | moved
    obj: SceneObject  # the object as it is in the query scene (removed: as it was)
    old: SceneObject | None = None  # moved: where it was


def _resolve(spec: Mapping[str, Any] | str | None, default: dict, presets: dict | None, where: str) -> dict:
    if isinstance(spec, str):
        if presets is None or spec not in presets:
            valid = ", ".join(sorted(presets or {}))
            raise ConfigError(f"{where}: unknown preset {spec!r} (valid: {valid})")
        spec = presets[spec]
    return merge_conf(default, spec, where)


def _smooth_wave(rng: np.random.Generator, x: np.ndarray, wavelengths: tuple[float, float]) -> np.ndarray:
    """A smooth random function of ``x`` with |f| ≤ 1: three sinusoids of random wavelength and phase."""
    lam = rng.uniform(*wavelengths, 3)
    amp = rng.uniform(0.5, 1.0, 3)
    ph = rng.uniform(0, 2 * np.pi, 3)
    f = sum(a * np.sin(2 * np.pi * x / la + p) for a, la, p in zip(amp, lam, ph, strict=True))
    return f / amp.sum()


class SimRun:
    """One run: camera, extrinsics, reported poses; frames rendered on demand (``frames()``, ``frame(i)``).

    Frame ``i`` depends only on (site, run settings, ``i``): iteration order does not matter.
    """

    def __init__(self, site: Site, kind: str, seed: int, camera: CameraModel, extrinsics: Pose, path: Path,
                 path_name: str, start_m: float, speed_mps: float, n_frames: int, cam_rate_hz: float,
                 pose_rate_hz: float, t0: float, changes: list[Change], nuisances: dict[str, Any]) -> None:
        self.site, self.kind, self.seed = site, kind, seed
        self.camera, self.extrinsics = camera, extrinsics
        self.path, self.path_name, self.start_m = path, path_name, start_m
        self.speed = speed_mps * nuisances["speed"]
        self.cam_rate_hz, self.pose_rate_hz, self.t0 = cam_rate_hz, pose_rate_hz, t0
        self.changes = changes
        self.nuisances = nuisances
        rng = np.random.default_rng([site.seed, seed, 11 if kind == "query" else 10])
        self._dev = [rng.bit_generator.random_raw() for _ in range(4)]  # seeds of the smooth deviations
        phase = rng.uniform(0, 1.0 / pose_rate_hz)  # drawn first: the pose stream does not depend on the camera
        jitter = np.random.default_rng([site.seed, seed, 17, int(cam_rate_hz * 1000)]).uniform(-1e-3, 1e-3, n_frames)
        self.stamps = t0 + 0.5 + np.arange(n_frames) / cam_rate_hz + jitter
        n_poses = int(math.ceil((self.stamps[-1] + 0.5 - t0) * pose_rate_hz)) + 1 if n_frames else 0
        pose_stamps = t0 + phase + np.arange(n_poses) / pose_rate_hz
        self.poses: list[StampedPose] = self._reported(pose_stamps, rng)
        self._noise = NoiseBank([site.seed, seed, 15 if kind == "query" else 16])
        self._scene: PreparedScene | None = None
        self._removed_scene: PreparedScene | None = None

    def __len__(self) -> int:
        return len(self.stamps)

    # -- trajectory
    def _deviation(self, k: int, x: np.ndarray, wavelengths: tuple[float, float]) -> np.ndarray:
        return _smooth_wave(np.random.default_rng(self._dev[k]), x, wavelengths)

    def arc(self, t) -> np.ndarray:
        """Arc length along the nominal path at time ``t``."""
        return self.start_m + self.speed * (np.asarray(t, np.float64) - self.t0)

    def true_base(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Exact base (x, y) and yaw at times ``t`` (arrays)."""
        s = self.arc(t)
        xy = self.path.position(s)
        yaw = self.path.heading(s)
        n = np.stack([-np.sin(yaw), np.cos(yaw)], -1)
        off = self.nuisances["path_offset_m"] * self._deviation(0, s, (4.0, 14.0))
        dyaw = np.radians(self.nuisances["heading_deg"]) * self._deviation(1, s, (3.0, 9.0))
        return xy + off[..., None] * n, yaw + dyaw

    def true_base_pose(self, t: float) -> Pose:
        xy, yaw = self.true_base(np.array([t]))
        return Pose((float(xy[0, 0]), float(xy[0, 1]), 0.0), tuple(Rotation.from_euler("z", float(yaw[0])).as_quat()))

    def true_camera_pose(self, i: int) -> Pose:
        return self.true_base_pose(float(self.stamps[i])).compose(self.extrinsics)

    def _reported(self, stamps: np.ndarray, rng: np.random.Generator) -> list[StampedPose]:
        if not len(stamps):
            return []
        xy, yaw = self.true_base(stamps)
        sm, sd = self.nuisances["pose_noise_m"], np.radians(self.nuisances["pose_noise_deg"])
        if sm or sd:
            tt = stamps - self.t0
            bias = np.stack([self._deviation(2, tt, (6.0, 25.0)), self._deviation(3, tt + 100.0, (6.0, 25.0))], -1)
            xy = xy + sm * (0.8 * bias + 0.2 * rng.normal(0, 1, xy.shape))
            yaw = yaw + sd * (0.8 * self._deviation(2, tt + 50.0, (6.0, 25.0)) + 0.2 * rng.normal(0, 1, yaw.shape))
        quats = Rotation.from_euler("z", yaw[:, None]).as_quat()
        return [StampedPose(float(t), Pose((float(p[0]), float(p[1]), 0.0), tuple(float(v) for v in q)))
                for t, p, q in zip(stamps, xy, quats, strict=True)]

    # -- scene
    @property
    def scene(self) -> PreparedScene:
        if self._scene is None:
            objects = scene_objects(self.site, self.changes)
            faces = list(self.site.structure)
            for o in objects:
                faces += self.site.object_faces(o)
            self._scene = PreparedScene(faces, self.site.bank, self._lighting())
        return self._scene

    def _lighting(self) -> Lighting:
        nz = self.nuisances
        rng = np.random.default_rng([self.site.seed, self.seed, 12])
        regions = []
        for _ in range(int(nz["light_regions"])):
            t = rng.uniform(self.stamps[0], self.stamps[-1]) if len(self) else self.t0
            xy, yaw = self.true_base(np.array([t]))
            d = rng.uniform(1.5, 4.0)
            a = float(yaw[0]) + rng.uniform(-0.5, 0.5)
            c = (float(xy[0, 0] + d * math.cos(a)), float(xy[0, 1] + d * math.sin(a)), float(rng.uniform(0.0, 2.0)))
            regions.append(LightRegion(c, float(rng.uniform(0.6, 1.5)), float(rng.uniform(*nz["region_gain"]))))
        return Lighting(tuple(self.site.lights), self.site.spec.ambient, float(nz["light_gain"]), tuple(regions))

    def _removed(self) -> PreparedScene:
        """The objects gone from their reference place (removed, and moved ones where they were)."""
        if self._removed_scene is None:
            faces = []
            for c in self.changes:
                if c.kind in ("removed", "moved"):
                    faces += self.site.object_faces(c.old if c.kind == "moved" else c.obj)
            self._removed_scene = PreparedScene(faces, self.site.bank, self.scene.lighting)
        return self._removed_scene

    # -- frames
    def render(self, i: int, with_image: bool = True) -> RenderResult:
        """The noise-free render of frame ``i`` (radiance, ids, depth) — for tests and ground truth."""
        return render(self.scene, self.camera, self.true_camera_pose(i), with_image=with_image)

    def frame(self, i: int) -> SimFrame:
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} out of range (run has {len(self)} frames)")
        pose = self.true_camera_pose(i)
        rr = render(self.scene, self.camera, pose)
        rng = np.random.default_rng([self.site.seed, self.seed, 13, i])
        image = camera_effects(rr.image, self.nuisances, rng, self._noise)
        gt = self.ground_truth(rr, pose) if self.changes else []
        return SimFrame(float(self.stamps[i]), image, gt, pose, i)

    def frames(self) -> Iterator[SimFrame]:
        for i in range(len(self)):
            yield self.frame(i)

    def ground_truth(self, rr: RenderResult, pose: Pose) -> list[GtObject]:
        out: list[GtObject] = []
        for c in self.changes:
            if c.kind in ("added", "moved"):
                out += _gt_entry(c.obj, c.kind, rr.ids == c.obj.id)
        if any(c.kind in ("removed", "moved") for c in self.changes):
            gone = render(self._removed(), self.camera, pose, with_image=False)
            ahead = gone.inv_depth > rr.inv_depth * (1.0 + 1e-4)
            for c in self.changes:
                if c.kind in ("removed", "moved"):
                    o = c.old if c.kind == "moved" else c.obj
                    out += _gt_entry(o, "removed", (gone.ids == o.id) & ahead)
        return out


def _gt_entry(obj: SceneObject, kind: str, mask: np.ndarray) -> list[GtObject]:
    n = int(mask.sum())
    if n < MIN_VISIBLE_PX:
        return []
    ys, xs = np.nonzero(mask)
    bbox = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)
    return [GtObject(obj.id, kind, bbox, mask, tuple(float(v) for v in obj.center), obj.size, obj.textured,
                     obj.category)]


@functools.lru_cache(maxsize=8)
def _vignette(h: int, w: int, strength: float) -> np.ndarray:
    y, x = np.ogrid[0:h, 0:w]
    r2 = ((x - w / 2) / (w / 2)) ** 2 + ((y - h / 2) / (h / 2)) ** 2
    return (1.0 - strength * 0.5 * r2).astype(np.float32)[..., None]


class NoiseBank:
    """Unit Gaussian noise for a run's frames: one 2H×2W×3 block drawn once, a random crop per frame.

    Drawing 0.9 M normals per 640×480 frame costs ~10 ms; a crop at a random offset (with random flips)
    costs ~1 ms and is just as white within a frame. Frames of one run share the block, which no
    comparison between runs can notice.
    """

    def __init__(self, seed: Sequence[int]) -> None:
        self.seed = list(seed)
        self._bank: np.ndarray | None = None

    def sample(self, shape: tuple[int, int, int], rng: np.random.Generator) -> np.ndarray:
        h, w, c = shape
        if self._bank is None or self._bank.shape[0] < 2 * h or self._bank.shape[1] < 2 * w:
            self._bank = np.random.default_rng(self.seed).standard_normal((2 * h, 2 * w, c), dtype=np.float32)
        y, x = int(rng.integers(0, self._bank.shape[0] - h + 1)), int(rng.integers(0, self._bank.shape[1] - w + 1))
        block = self._bank[y:y + h, x:x + w, :c]
        sy, sx = (1 if rng.random() < 0.5 else -1), (1 if rng.random() < 0.5 else -1)
        return block[::sy, ::sx]


def camera_effects(radiance: np.ndarray, nz: Mapping[str, Any], rng: np.random.Generator,
                   noise: NoiseBank | None = None) -> np.ndarray:
    """Radiance → a camera image: exposure, vignetting, optical and motion blur, sensor noise, 8 bits."""
    img = radiance * np.float32(nz["exposure"] * (1.0 + nz["exposure_jitter"] * rng.normal()))
    h, w = img.shape[:2]
    if nz["vignetting"]:
        img *= _vignette(h, w, float(nz["vignetting"]))
    if nz["motion_blur_px"] > 0:
        n = max(int(round(nz["motion_blur_px"])), 1)
        k = np.zeros((2 * n + 1, 2 * n + 1), np.float32)
        k[n, :] = 1.0
        ang = float(rng.uniform(-20, 20))
        k = cv2.warpAffine(k, cv2.getRotationMatrix2D((n, n), ang, 1.0), (2 * n + 1, 2 * n + 1))
        img = cv2.filter2D(img, -1, k / max(k.sum(), 1e-6), borderType=cv2.BORDER_REFLECT)
    if nz["blur_px"] > 0:
        img = cv2.GaussianBlur(img, (0, 0), float(nz["blur_px"]))
    if nz["noise"] > 0:  # read noise + shot noise: sigma² = noise² + 0.02·signal
        sigma = np.maximum(img, 0.0)
        sigma *= np.float32(0.02)
        sigma += np.float32(nz["noise"] ** 2)
        np.sqrt(sigma, out=sigma)
        sigma *= noise.sample(img.shape, rng) if noise is not None else rng.standard_normal(img.shape,
                                                                                           dtype=np.float32)
        img += sigma
    img += np.float32(0.5)
    return np.clip(img, 0, 255, out=img).astype(np.uint8)


# ----------------------------------------------------------------------------------------------- changes


def scene_objects(site: Site, changes: Sequence[Change]) -> list[SceneObject]:
    """The site's objects with ``changes`` applied."""
    gone = {c.obj.id if c.kind == "removed" else c.old.id for c in changes if c.kind in ("removed", "moved")}
    objs = [o for o in site.objects if o.id not in gone]
    return objs + [c.obj for c in changes if c.kind in ("added", "moved")]


def _supports(site: Site, o: SceneObject, objects: Sequence[SceneObject]) -> bool:
    """True if something stands on ``o`` (removing it would leave that floating)."""
    if o.support is None:
        return False
    fp = o.footprint()
    return any(p.z > 0 and p.room == o.room and footprints_overlap(fp, p.footprint()) for p in objects if p is not o)


def _in_view(xy0: np.ndarray, yaw: float, pt: np.ndarray, dist: tuple[float, float], half_angle: float) -> bool:
    d = pt - xy0
    r = float(np.hypot(*d))
    a = math.atan2(d[1], d[0]) - yaw
    a = (a + math.pi) % (2 * math.pi) - math.pi
    return dist[0] <= r <= dist[1] and abs(a) <= half_angle


def added_object(rng: np.random.Generator, size: str, textured: bool, oid: int, seed: int) -> SceneObject:
    """A foreign object of a size class (small/medium/large), textured or not, at the origin."""
    if size == "small":
        cat, parts, dims, tex = small_item(rng, textured)
    elif size == "medium":
        s = rng.uniform(0.4, 0.75)
        dims = (s * rng.uniform(0.7, 1.0), s, s * rng.uniform(0.6, 1.0))
        if textured:
            cat = "crate" if rng.random() < 0.5 else "toolbox"
            side = "wood" if cat == "crate" else "metal_yellow"
            parts = [Box((0, 0, dims[2] / 2), dims, side, front=f"label_{rng.integers(1000)}")]
        else:
            cat = "box"
            parts = [Box((0, 0, dims[2] / 2), dims, str(rng.choice(["flat_white", "flat_gray", "flat_blue"])))]
        tex = textured
    elif size == "large":
        if textured:
            s = rng.uniform(0.85, 1.3)
            dims = (s * rng.uniform(0.6, 0.9), s, s * rng.uniform(0.6, 0.9))
            cat = "crate"
            parts = [Box((0, 0, dims[2] / 2), dims, "wood", front=f"label_{rng.integers(1000)}",
                         top=f"photo:{rng.choice(['astronaut', 'rocket', 'coffee', 'chelsea'])}")]
        else:  # the textureless hard case: a flat, dark, TV-like panel on a stand
            w = rng.uniform(1.0, 1.5)
            h = w * 9 / 16
            cat = "screen"
            parts = [Box((0, 0, 0.15), (0.35, 0.5, 0.3), "flat_gray"),
                     Box((0, 0, 0.3 + h / 2), (0.06, w, h), "flat_gray", front="screen")]
            dims = (0.35, w, 0.3 + h)
        tex = textured
    else:
        raise ConfigError(f"changes.sizes: unknown size class {size!r} (valid: small, medium, large)")
    return SceneObject(oid, cat, tuple(parts), tuple(float(v) for v in dims), 0.0, 0.0, 0.0, 0.0, 0, bool(tex),
                       True, None, seed)


def _on_furniture(proto: SceneObject, present: list[SceneObject], taken: set[int], xy0: np.ndarray, yaw: float,
                  view: tuple[float, float], rng: np.random.Generator) -> SceneObject | None:
    """``proto`` put on a table / low cabinet top in view, clear of what already stands there."""
    hosts = [o for o in present if o.support is not None and o.z == 0.0 and o.id not in taken
             and _in_view(xy0, yaw, np.array([o.x, o.y]), (view[0], view[1] + 1.5), math.radians(28))]
    for _ in range(20 if hosts else 0):
        h = hosts[int(rng.integers(len(hosts)))]
        R = h.rotation()[:2, :2]
        lx = rng.uniform(-1, 1) * max(h.dims[0] / 2 - proto.dims[0] / 2 - 0.02, 0)
        ly = rng.uniform(-1, 1) * max(h.dims[1] / 2 - proto.dims[1] / 2 - 0.02, 0)
        x, y = R @ np.array([lx, ly]) + np.array([h.x, h.y])
        cand = proto.placed(float(x), float(y), yaw + math.pi + rng.uniform(-0.6, 0.6), z=h.support, room=h.room)
        if all(not footprints_overlap(cand.footprint(), p.footprint()) for p in present
               if p.z > 0 and p.room == cand.room):
            return cand
    return None


def plan_changes(site: Site, conf: Mapping[str, Any], path: Path, s_range: tuple[float, float],
                 rng: np.random.Generator) -> list[Change]:
    """Place the configured changes where the run will see them (ahead of the robot on its path)."""
    s0, s1 = s_range
    s1 = s0 + (s1 - s0) * (1.0 - float(conf["clear_fraction"]))
    view = tuple(conf["view_m"])
    objects = list(site.objects)
    changes: list[Change] = []
    next_id = 5000

    def anchor(k: int, n: int, attempt: int) -> tuple[np.ndarray, float, float]:
        """A path position: first in the change's own slot (changes spread out), then anywhere."""
        u = (k + rng.uniform(0.1, 0.9)) / max(n, 1) if attempt == 0 else rng.uniform(0, 1)
        s = s0 + u * (s1 - s0)
        return path.position(s), float(path.heading(s)), s

    n_total = int(conf["added"]) + int(conf["removed"]) + int(conf["moved"])
    slots = list(rng.permutation(max(n_total, 1)))
    taken: set[int] = set()
    attempts = 12
    for kind in ("removed", "moved"):
        for _ in range(int(conf[kind])):
            k = int(slots.pop()) if slots else 0
            done = False
            for attempt in range(attempts):
                xy0, yaw, _ = anchor(k, n_total, attempt)
                cand = [o for o in objects if o.movable and o.id not in taken and not _supports(site, o, objects)
                        and (kind == "removed" or o.z == 0.0)
                        and _in_view(xy0, yaw, np.array([o.x, o.y]), (view[0], view[1] + 2.0), math.radians(30))]
                if not cand:
                    continue
                o = cand[int(rng.integers(len(cand)))]
                if kind == "removed":
                    changes.append(Change("removed", o))
                    taken.add(o.id)
                    done = True
                    break
                others = [p for p in objects if p is not o] + [c.obj for c in changes]
                for m in range(60):
                    d = rng.uniform(*conf["move_m"])
                    # along the wall it stands at, or out into the room; later any direction
                    a = o.yaw + (float(rng.choice([0.5 * math.pi, -0.5 * math.pi, 0.0])) if m < 30
                                 else rng.uniform(0, 2 * math.pi))
                    new = o.placed(o.x + d * math.cos(a), o.y + d * math.sin(a), o.yaw + rng.uniform(-0.5, 0.5),
                                   new_id=next_id)
                    if site.room_at(new.x, new.y) == o.room and site.free_spot(new, others):
                        changes.append(Change("moved", new, o))
                        taken.add(o.id)
                        next_id += 1
                        done = True
                        break
                if done:
                    break
            if not done:
                logger.warning("no object to %s in view of the run's path; change skipped",
                               "remove" if kind == "removed" else "move")
    sizes = list(conf["sizes"])
    for _ in range(int(conf["added"])):
        k = int(slots.pop()) if slots else 0
        size = str(sizes[int(rng.integers(len(sizes)))])
        textured = bool(rng.random() >= float(conf["textureless"]))
        proto = added_object(rng, size, textured, next_id, site.seed)
        present = [o for o in objects if o.id not in taken] + [c.obj for c in changes if c.kind != "removed"]
        placed = None
        on_furniture = size == "small" and rng.random() < float(conf["on_furniture"])
        for attempt in range(attempts):
            if placed is not None:
                break
            xy0, yaw, s_anchor = anchor(k, n_total, attempt)
            if on_furniture and attempt < attempts // 2:
                placed = _on_furniture(proto, present, taken, xy0, yaw, view, rng)
                continue
            for _ in range(40):
                # ahead along the path, beside it (clear of the robot), inside the camera's view cone
                r = rng.uniform(*view)
                lat = rng.choice([-1.0, 1.0]) * rng.uniform(0.8, max(0.81, min(2.5, r * math.tan(math.radians(28)))))
                ahead = s_anchor + r
                pa = path.position(ahead)
                ha = float(path.heading(ahead))
                x, y = pa[0] - lat * math.sin(ha), pa[1] + lat * math.cos(ha)
                a = math.atan2(y - xy0[1], x - xy0[0])
                room = site.room_at(x, y)
                if room is None:
                    continue
                cand = proto.placed(float(x), float(y), a + math.pi + rng.uniform(-0.5, 0.5), room=room)
                if site.free_spot(cand, present):
                    placed = cand
                    break
        if placed is None:
            logger.warning("no free spot for an added %s object in view of the run's path; change skipped", size)
            continue
        changes.append(Change("added", placed))
        next_id += 1
    return changes


# ----------------------------------------------------------------------------------------------- entry


def make_run(site: Site, kind: str = "reference", *, seed: int = 0,
             changes: Mapping[str, Any] | Sequence[Change] | str | None = None,
             nuisances: Mapping[str, Any] | str | None = None,
             camera: CameraModel | None = None, extrinsics: Pose | None = None, n_frames: int | None = None,
             cam_rate_hz: float = 5.0, pose_rate_hz: float = 20.0, path: str | Sequence = "main",
             start_m: float = 0.0, speed_mps: float = 0.5, t0: float | None = None) -> SimRun:
    """A reference or query run through ``site`` (see the module docstring and ``agents.sim``).

    ``changes`` may also be an explicit list of ``Change`` records (objects built with ``added_object``
    and ``SceneObject.placed``), used as given.
    """
    if kind not in ("reference", "query"):
        raise ValueError(f"run kind must be 'reference' or 'query', got {kind!r}")
    if cam_rate_hz <= 0 or pose_rate_hz <= 0 or speed_mps <= 0:
        raise ValueError("cam_rate_hz, pose_rate_hz and speed_mps must be positive")
    if isinstance(path, str):
        if path not in site.paths:
            raise ValueError(f"unknown path {path!r} (valid: {', '.join(sorted(site.paths))})")
        p, path_name = site.paths[path], path
    else:
        from agents.sim.site import chaikin

        pts = np.asarray(path, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError("path must be a site path name or a sequence of (x, y) waypoints")
        p, path_name = Path(chaikin(pts, closed=False), closed=False), "custom"
        near = [o.category for o in site.objects
                if p.distance_to(np.vstack([o.footprint(), [[o.x, o.y]]])).min() < 0.3 and o.z == 0.0]
        if near:
            logger.warning("custom path passes within 0.3 m of %d objects (%s): the camera may enter them",
                           len(near), ", ".join(sorted(set(near))))
    explicit: list[Change] | None = None
    if isinstance(changes, Sequence) and not isinstance(changes, str):
        explicit = list(changes)
        for c in explicit:
            if not isinstance(c, Change) or c.kind not in ("added", "removed", "moved"):
                raise ValueError(f"explicit changes must be Change(kind=added|removed|moved, ...), got {c!r}")
            if c.kind == "moved" and c.old is None:
                raise ValueError("a moved Change needs old= (the object where it was)")
        changes = None
    if kind == "reference":
        if explicit or (changes not in (None, "none")
                        and any(int(v) for k, v in dict(changes).items() if k in NO_CHANGES)):
            raise ValueError("a reference run has no changes; use kind='query'")
        ch_conf = None
        nz = _resolve(nuisances, DEFAULT_NUISANCES, NUISANCE_PRESETS, "nuisances")
    else:
        ch_conf = _resolve(NO_CHANGES if changes == "none" else changes, DEFAULT_CHANGES, None, "changes")
        nz = _resolve("mild" if nuisances is None else nuisances, DEFAULT_NUISANCES, NUISANCE_PRESETS, "nuisances")
    for key in ("path_offset_m", "heading_deg", "pose_noise_m", "pose_noise_deg", "noise", "blur_px",
                "motion_blur_px", "vignetting", "exposure_jitter", "light_regions"):
        if float(nz[key]) < 0:
            raise ConfigError(f"nuisances.{key} must be ≥ 0, got {nz[key]!r}")
    if float(nz["speed"]) <= 0 or float(nz["exposure"]) <= 0:
        raise ConfigError("nuisances.speed and nuisances.exposure must be positive")
    speed = speed_mps * float(nz["speed"])
    if n_frames is None:
        n_frames = int(p.length / speed * cam_rate_hz)
    if n_frames < 1:
        raise ValueError(f"n_frames must be ≥ 1, got {n_frames}")
    if t0 is None:
        t0 = REFERENCE_EPOCH if kind == "reference" else REFERENCE_EPOCH + 3600.0 * (1 + seed % 1000)
    camera = camera or DEFAULT_CAMERA
    extrinsics = extrinsics or DEFAULT_EXTRINSICS
    change_list: list[Change] = explicit or []
    if explicit is None and ch_conf is not None and (ch_conf["added"] or ch_conf["removed"] or ch_conf["moved"]):
        covered = (start_m + speed * 0.5, start_m + speed * (0.5 + n_frames / cam_rate_hz))
        rng = np.random.default_rng([site.seed, seed, 14])
        change_list = plan_changes(site, ch_conf, p, covered, rng)
    run = SimRun(site, kind, seed, camera, extrinsics, p, path_name, start_m, speed_mps, n_frames, cam_rate_hz,
                 pose_rate_hz, t0, change_list, nz)
    logger.info("%s run of site %s/%d: %d frames, %d poses, changes %s", kind, site.name, site.seed, len(run),
                len(run.poses), [(c.kind, c.obj.category, c.obj.size) for c in change_list])
    return run
