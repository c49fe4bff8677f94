"""Z-buffered renderer of textured planar faces: image, per-pixel object id and depth.

For a plane, the map from texture texels to image pixels is a homography, so each visible face is drawn
by one ``cv2.warpPerspective`` into the bounding box of its projection (exact perspective-correct
texturing), and composited where its depth — linear in 1/z over the image for a plane — is nearer than
what the z-buffer holds. Light comes from per-face light maps (irradiance sampled every ~0.1 m at scene
preparation, warped the same way), so lighting, shadows and bright patches stay fixed to the world as
the camera moves.

Cost per face is a few vectorised operations over its bounding box; faces are culled (back-facing,
outside the frustum, fully hidden behind what was already drawn) before any pixel work.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from agents.sim.site import Face, Light
from agents.sim.textures import TextureBank
from fleet.geometry import CameraModel, Pose

NEAR = 0.05  # metres: the near clipping plane
LIGHTMAP_SPACING_M = 0.1


@dataclass(frozen=True)
class LightRegion:
    """A soft local change of light in the world: ``gain`` < 1 a shadow, > 1 a bright patch."""

    center: tuple[float, float, float]
    radius: float
    gain: float


@dataclass(frozen=True)
class Lighting:
    """Ceiling point lights (each lights its own room), ambient light, global gain, local regions."""

    lights: tuple[Light, ...]
    ambient: float = 0.45
    gain: float = 1.0
    regions: tuple[LightRegion, ...] = ()
    falloff: float = 3.0  # metres: distance at which a light's contribution halves

    def irradiance(self, points: np.ndarray, normal: np.ndarray, room: int) -> np.ndarray:
        """Light reaching ``points`` (N, 3) on a surface with ``normal`` in ``room``."""
        e = np.full(len(points), self.ambient, np.float64)
        for light in self.lights:
            if light.room != room:
                continue
            d = np.asarray(light.position) - points
            dist = np.linalg.norm(d, axis=1) + 1e-9
            lam = np.clip((d @ normal) / dist, 0.0, 1.0)
            e += light.intensity * (0.25 + 0.75 * lam) * 0.75 / (1.0 + (dist / self.falloff) ** 2)
        for r in self.regions:
            q = np.linalg.norm(points - np.asarray(r.center), axis=1) / r.radius
            e *= 1.0 + (r.gain - 1.0) * np.exp(-(q**4))  # flat centre, soft edge
        return e * self.gain


class PreparedScene:
    """Faces with their culling arrays; light maps baked on first sight (deterministic, cached)."""

    def __init__(self, faces: list[Face], bank: TextureBank, lighting: Lighting) -> None:
        self.faces = faces
        self.bank = bank
        self.lighting = lighting
        n = len(faces)
        self.normals = np.array([f.normal for f in faces]).reshape(n, 3)
        self.offsets = np.einsum("ij,ij->i", self.normals, np.array([f.verts[0] for f in faces]).reshape(n, 3))
        self.centers = np.array([f.verts.mean(0) for f in faces]).reshape(n, 3)
        self.radii = np.array([np.linalg.norm(f.verts - f.verts.mean(0), axis=1).max() for f in faces])
        self.obj_ids = np.array([f.obj for f in faces], np.int32)
        self._lightmaps: dict[int, tuple[np.ndarray | float, np.ndarray]] = {}

    def lightmap(self, i: int) -> tuple[np.ndarray | float, np.ndarray]:
        """(light map or constant, affine light-map pixel → texel) of face ``i``."""
        lm = self._lightmaps.get(i)
        if lm is not None:
            return lm
        f = self.faces[i]
        uu, vv = f.u @ f.u, f.v @ f.v
        rel = f.verts - f.origin
        s, t = rel @ f.u / uu, rel @ f.v / vv
        s0, s1, t0, t1 = s.min(), s.max(), t.min(), t.max()
        nx = int(np.clip(math.ceil((s1 - s0) * math.sqrt(uu) / LIGHTMAP_SPACING_M) + 1, 2, 64))
        ny = int(np.clip(math.ceil((t1 - t0) * math.sqrt(vv) / LIGHTMAP_SPACING_M) + 1, 2, 64))
        ds, dt = (s1 - s0) / (nx - 1), (t1 - t0) / (ny - 1)
        jj, ii = np.meshgrid(np.arange(nx), np.arange(ny))
        ss, tt = s0 + jj.ravel() * ds, t0 + ii.ravel() * dt
        pts = f.origin + ss[:, None] * f.u + tt[:, None] * f.v
        e = self.lighting.irradiance(pts, f.normal, f.room).reshape(ny, nx).astype(np.float32)
        A = np.array([[ds, 0.0, s0], [0.0, dt, t0], [0.0, 0.0, 1.0]])
        value: np.ndarray | float = float(e.mean()) if float(e.max() - e.min()) < 0.01 else e
        self._lightmaps[i] = (value, A)
        return value, A


@dataclass
class RenderResult:
    """``image``: H×W×3 float32 BGR radiance (None if not asked); ``ids``: H×W int32 object id (0 = none);
    ``inv_depth``: H×W float32 1/z in 1/metres (0 = nothing)."""

    image: np.ndarray | None
    ids: np.ndarray
    inv_depth: np.ndarray

    @property
    def depth(self) -> np.ndarray:
        """z-depth in metres along the optical axis (inf where nothing was drawn)."""
        with np.errstate(divide="ignore"):
            return np.where(self.inv_depth > 0, 1.0 / np.maximum(self.inv_depth, 1e-12), np.inf).astype(np.float32)


def _clip_near(pts: np.ndarray, near: float) -> np.ndarray:
    """Sutherland–Hodgman clip of a convex polygon (N, 3) in camera coordinates against z ≥ near."""
    inside = pts[:, 2] >= near
    if inside.all():
        return pts
    out = []
    n = len(pts)
    for k in range(n):
        a, b = pts[k], pts[(k + 1) % n]
        ia, ib = a[2] >= near, b[2] >= near
        if ia:
            out.append(a)
        if ia != ib:
            s = (near - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out).reshape(-1, 3)


def render(scene: PreparedScene, camera: CameraModel, camera_pose: Pose, with_image: bool = True) -> RenderResult:
    """Render ``scene`` seen by ``camera`` at ``camera_pose`` (camera → map, OpenCV optical frame)."""
    W, H = int(camera.width), int(camera.height)
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    K = camera.K()
    Rm = camera_pose.rotation.as_matrix()  # camera → map
    C = camera_pose.t
    zbuf = np.zeros((H, W), np.float32)
    color = np.zeros((H, W, 4), np.uint8) if with_image else None  # BGRA: one uint32 per pixel
    light = np.zeros((H, W), np.float32) if with_image else None
    if not scene.faces:
        return RenderResult(color[..., :3].astype(np.float32) if with_image else None, np.zeros((H, W), np.int32),
                            zbuf)

    # -- cull: back faces, behind the camera, outside the four side planes of the frustum
    vis = scene.normals @ C - scene.offsets > 1e-9
    cc = (scene.centers - C) @ Rm  # centres in camera coordinates
    r = scene.radii
    vis &= cc[:, 2] + r > NEAR
    for nx_, nz_ in ((fx, cx), (fx, -(W - cx))):  # x planes: fx·x ≥ -cx·z  and  fx·x ≤ (W-cx)·z
        n = np.array([nx_ if nz_ > 0 else -nx_, 0.0, abs(nz_)])
        vis &= cc @ (n / np.linalg.norm(n)) > -r
    for ny_, nz_ in ((fy, cy), (fy, -(H - cy))):
        n = np.array([0.0, ny_ if nz_ > 0 else -ny_, abs(nz_)])
        vis &= cc @ (n / np.linalg.norm(n)) > -r
    order = np.flatnonzero(vis)
    order = order[np.argsort(cc[order, 2] - r[order])]  # front to back: hidden faces are skipped early

    xs_all = np.arange(W, dtype=np.float32)
    ys_all = np.arange(H, dtype=np.float32)
    fidx = np.full((H, W), -1, np.int32)  # which face owns each pixel
    clipped: dict[int, np.ndarray] = {}
    # -- pass 1: geometry only (depth test, face ownership), front to back
    for i in order:
        f = scene.faces[i]
        pc = _clip_near((f.verts - C) @ Rm, NEAR)
        if len(pc) < 3:
            continue
        u = fx * pc[:, 0] / pc[:, 2] + cx
        v = fy * pc[:, 1] / pc[:, 2] + cy
        x0, x1 = max(int(math.floor(u.min())), 0), min(int(math.ceil(u.max())) + 1, W)
        y0, y1 = max(int(math.floor(v.min())), 0), min(int(math.ceil(v.max())) + 1, H)
        if x1 <= x0 or y1 <= y0:
            continue
        zb = zbuf[y0:y1, x0:x1]
        if zb.min() > 1.0 / pc[:, 2].min():  # everything in the box is already nearer: fully hidden
            continue
        nc = f.normal @ Rm
        dc = float(f.normal @ f.verts[0] - f.normal @ C)
        A, B = nc[0] / (fx * dc), nc[1] / (fy * dc)
        E = (nc[2] - nc[0] * cx / fx - nc[1] * cy / fy) / dc
        inv = (A * xs_all[x0:x1])[None, :] + (B * ys_all[y0:y1])[:, None] + np.float32(E)
        poly = np.zeros((y1 - y0, x1 - x0), np.uint8)
        pts = np.round(np.stack([u - x0, v - y0], 1) * 16).astype(np.int32)
        cv2.fillPoly(poly, [pts], 1, lineType=cv2.LINE_8, shift=4)
        mask = poly.view(bool)
        mask &= inv > zb
        np.copyto(zb, inv, where=mask)
        np.copyto(fidx[y0:y1, x0:x1], np.int32(i), where=mask)
        clipped[int(i)] = pc
    obj_of = np.append(scene.obj_ids, 0).astype(np.int32)
    ids = obj_of[fidx]  # -1 indexes the appended 0: nothing
    if not with_image:
        return RenderResult(None, ids, zbuf)
    # -- pass 2: texture and light, once per visible pixel, per face over the box of its visible pixels
    color32 = color.view(np.uint32)[..., 0]
    boxes = ndimage.find_objects(fidx + 1)
    for i, sl in enumerate(boxes):
        if sl is None:
            continue
        f = scene.faces[i]
        ys, xs = sl
        y0, y1, x0, x1 = ys.start, ys.stop, xs.start, xs.stop
        mask = fidx[sl] == i
        Hm = K @ np.column_stack([f.u @ Rm, f.v @ Rm, (f.origin - C) @ Rm])
        Hm = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]]) @ Hm
        tex = scene.bank[f.texture]
        centroid = clipped[i].mean(0)
        nc = f.normal @ Rm
        dist = float(np.linalg.norm(centroid))
        cos = max(abs(float(nc @ centroid)) / dist, 0.2)
        ratio = dist / (fx * math.sqrt(f.u @ f.u)) / math.sqrt(cos)  # texels per pixel
        level = min(max(int(round(math.log2(ratio))) if ratio > 1 else 0, 0), len(tex.levels) - 1)
        scale = float(2**level)
        Hl = Hm @ np.diag([scale, scale, 1.0])
        border = cv2.BORDER_WRAP if tex.tiled else cv2.BORDER_REPLICATE
        warped = cv2.warpPerspective(tex.levels[level], Hl, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                     borderMode=border)
        np.copyto(color32[sl], warped.view(np.uint32)[..., 0], where=mask)
        lm, Alm = scene.lightmap(i)
        if isinstance(lm, float):
            np.copyto(light[sl], np.float32(lm), where=mask)
        else:
            wl = cv2.warpPerspective(lm, Hm @ Alm, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE)
            np.copyto(light[sl], wl, where=mask)
    image = color[..., :3].astype(np.float32)
    image *= light[..., None]
    return RenderResult(image, ids, zbuf)
