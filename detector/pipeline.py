"""Compare a query frame with its reference: the recipe of steps, one module per stage.

Three methods (``conf["method"]``, chosen by the presets):

- ``parallax`` (preset ``default``), built for real revisits (furniture at several depths, real lighting):
  1. match keypoints (``detector.features`` backends), Δ self-calibrated (``detector.calibrate``) decides
     which matches are reliable enough to fit the geometry;
  2. **register** (``detector.registration``): MAGSAC homography, the static matches at any depth (epipolar
     or homography consistent: the paper's "matched" points), and a per-cell parallax correction chosen among
     the nearby matches' residuals by the backend's dense descriptors;
  3. **change evidence** (``detector.evidence``): the lighting-robust photometric change map of the query
     against the reference resampled by that registration; the dense-descriptor evidence of each cell;
  4. **regions** (``detector.regions``): watershed proposals on the change map, each verified by the
     paper's unmatched-vs-matched keypoint rule, the mean change, a two-way "is it anywhere nearby in
     the other image" NCC test (which also decides added vs missing) and the descriptor evidence; one
     region per object.
  Δ still decides what "matched" means for fitting the geometry; the region rule counts static matches
  of any confidence (a strict Δ would otherwise turn true matches into unmatched evidence).
- ``homography`` (preset ``homography``): the first default, kept to measure against — one homography,
  guided matches, a thresholded photometric change map split into components, a symmetric pass for
  removed objects and a nested-object pass (``_change_regions`` and the helpers after it).
- ``paper`` (preset ``paper``): the paper's method — bbox overlap, the instance rule on segments, DBSCAN of
  the leftover unmatched points; no geometric or photometric check.

What was measured for each choice, and the history of the numbers, is in BENCHMARKS.md (scripts:
``benchmarks/real_benchmark.py`` for real revisits and change-free real pairs with parallax,
``benchmarks/sim_benchmark.py`` for the simulator).

Resolution: a reference of another size (another camera) is rescaled to the query's size before
extraction (its cached features are rescaled likewise), and a log line says so. Aspect ratios that
differ by more than 10 % cannot be compared.

``Pipeline.compare`` never returns a silent "no anomaly" when it could not look: too few keypoints,
matches or inliers, a too small overlap, unreadable or empty images → ``cannot_compare`` with the reason.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from detector.evidence import change_map, colour_corrected
from detector.features import Backend, FeatureError, Features, Matches, get_backend
from detector.regions import DEFAULT_CONF as REGIONS_CONF
from fleet.conf import ConfigError, merge_conf
from fleet.features import DenseFeatures
from fleet.geometry import box_iou
from fleet.report import Region, RegionKind, Report, cannot_compare

log = logging.getLogger(__name__)

DEFAULT_CONF: dict[str, Any] = {
    "backend": "xfeat-lighterglue",  # keypoint backend name (detector.features.BACKENDS)
    "backend_conf": None,  # backend settings (None = the backend's defaults)
    "delta": None,  # match threshold Δ; None = the backend's default (a calibration file sets it)
    "method": "parallax",  # parallax (registration + verified regions) | homography (the first default) | paper
    "overlap": "geometric",  # bbox (paper) | geometric (RANSAC model; inliers replace the matches)
    "model": "homography",  # geometric overlap's model: homography | fundamental
    "ransac_px": 3.0,  # RANSAC (MAGSAC) inlier threshold, px
    "guided": True,  # with H: every mutual candidate (any Δ) consistent with H counts as matched
    "segmenter": None,  # None | regions | maskrcnn (detector.segment.SEGMENTERS)
    "segmenter_conf": None,  # segmenter settings (None = its defaults)
    "margin": 1,  # instance rule: n_unmatched − n_matched ≥ margin → anomalous instance
    "min_pts": 5,  # DBSCAN minPts (paper: 5)
    "eps": None,  # DBSCAN eps in px (the camera's calibration); None = k-distance knee of the reference frame
    "eps_max": 0.05,  # cap on eps as a share of the image diagonal; None = no cap (paper)
    "missing": True,  # the symmetric pass: removed objects from unmatched reference points
    "min_keypoints": 16,  # fewer keypoints in either image → cannot_compare (blank / textureless)
    "min_matches": 12,  # fewer matches above Δ → cannot_compare
    "min_inliers": 10,  # geometric overlap: fewer inliers → cannot_compare
    "min_overlap": 0.05,  # overlap below this share of the query → cannot_compare
    "max_region_frac": 0.35,  # a region larger than this share of the overlap is split or dropped
    # parallax method (registration.py): the k nearest static matches' residuals (within radius px) as each
    # cell's counterpart hypotheses; the chosen offsets median-filtered over smooth × smooth cells (1, 3 or 5)
    "registration": {"k": 8, "radius": 96.0, "smooth": 5},
    # parallax method: when at least this share of the static matches follows the homography, the scene is
    # planar for the comparison and the homography method runs instead (1.01 = never)
    "planar_share": 0.85,
    "regions": dict(REGIONS_CONF),  # parallax method: proposals and their verification (regions.py)
    "photometric": {
        "enabled": True,  # dense comparison with the warped reference (needs a homography)
        "scale": 0.5,  # working scale of the change map (0.5: 320×240 for a 640×480 frame)
        "window": 7,  # NCC window at the working scale, px (odd)
        "noise": 6.0,  # grey-level noise floor c in the NCC: flat vs flat is "no change"
        "search": 1,  # forgive misregistration of ±search px (working scale)
        "chroma": 0.2,  # chromaticity difference that counts as full change (0 = colour cue off)
        "min_brightness": 120,  # b + g + r below this: too dark for colour to mean anything
        "verify_search": 3,  # candidates must stay changed when the reference may shift ±this px
        "threshold": 0.35,  # change above this is "changed" (sim office: F1 .51 at .45 and .55, .56 at .35)
        "min_area": 120,  # smallest component, full-resolution px
        "close": 7,  # morphological closing of the change mask, working-scale px
        "min_points": 3,  # a component needs this many unmatched keypoints (NOTES: ≥ 3)
        "verify": 0.3,  # a segment / cluster is kept when its mean change exceeds this
        "max_sliver": 5,  # drop full-height regions this many times taller than wide (0 = keep them)
        "nested": True,  # look for a second object inside a changed component (see the module docstring)
        "nested_ratio": 3.0,  # a colour this many times likelier inside than in the ring is foreign
        "nested_min_frac": 0.04,  # a nested blob's box is at least this share of its component's box
        "nested_min_points": 6,  # unmatched keypoints of its side a nested blob needs
        "nested_ring": 25,  # width of the background ring around a component, working-scale px
        "nested_outside": 0.3,  # share of a nested removed blob outside the new object's pixels
        "nested_same": False,  # also split the component's own side (False: only the other side)
        "nested_iou": 0.8,  # a nested blob whose box overlaps a reported one more than this is the same
    },
}

PRESETS: dict[str, dict[str, Any]] = {
    # The paper: bbox overlap, instance rule with margin 1, DBSCAN minPts 5 with the camera's calibrated
    # eps, no missing pass, no geometric or photometric check. Its components run when their weights are
    # named: backend ``superpoint-superglue`` (``backend_conf={"weights_dir": ...}``) and segmenter
    # ``maskrcnn`` (``segmenter_conf={"weights": ...}``; needs torchvision). Without them, stand-ins chosen
    # by measurement (BENCHMARKS.md): ALIKED + LightGlue for the matcher (a learned detector-descriptor and
    # SuperGlue's successor, the most precise backend under known warps, .990; on ObChange LivingArea with
    # this preset F1 .037 and 1.3 false regions per frame, against .000 and 6.3 with XFeat + LighterGlue),
    # and *no* segmenter (DBSCAN clusters only, the paper's step after the instances): superpixels in place
    # of instances make the instance rule fire 12-15x as often (false regions per frame, ALIKED: 7.8 vs
    # 0.66 simulated, 19.4 vs 1.3 ObChange), though they also find more (F1 .157 vs .045, .135 vs .037);
    # ``segmenter="regions"`` runs them. ``Pipeline.components`` names what ran.
    "paper": {
        "method": "paper",
        "backend": "aliked-lightglue",
        "overlap": "bbox",
        "segmenter": None,
        "margin": 1,
        "min_pts": 5,
        "eps": None,
        "eps_max": None,
        "missing": False,
        "guided": False,
        "photometric": {"enabled": False},
    },
    # The default: parallax-tolerant registration, photometric + descriptor + keypoint evidence, verified
    # object-level regions (detector.registration / evidence / regions); chosen on real revisits.
    "default": {
        "method": "parallax",
        "overlap": "geometric",
        "segmenter": None,
        "missing": True,
        "photometric": {"enabled": True},
    },
    # The first landing's default (one homography, thresholded change map), kept to measure against.
    "homography": {
        "method": "homography",
        "overlap": "geometric",
        "segmenter": None,
        "missing": True,
        "photometric": {"enabled": True},
    },
}


@dataclass
class Trace:
    """Everything ``compare`` saw, for the panel and for debugging (query pixels unless said otherwise)."""

    query_kp: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    query_matched: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    ref_kp_in_query: np.ndarray | None = None  # reference keypoints mapped by H
    ref_matched: np.ndarray | None = None
    overlap_mask: np.ndarray | None = None
    homography: np.ndarray | None = None
    instances: list[np.ndarray] = field(default_factory=list)  # candidate segment masks (bool)
    labels: np.ndarray | None = None  # or, for label-image segmenters, the label image (0 = outside overlap)
    selected: list[np.ndarray] = field(default_factory=list)  # anomalous segment masks
    change: np.ndarray | None = None  # change map in [0, 1] at full resolution
    eps: float | None = None


def _check_conf(c: dict[str, Any]) -> None:
    def need(ok: bool, key: str, what: str) -> None:
        if not ok:
            raise ConfigError(f"pipeline: {key} must be {what}, got {c[key]!r}")

    def num(v: Any) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    need(c["method"] in ("parallax", "homography", "paper"), "method", "'parallax', 'homography' or 'paper'")
    need(c["overlap"] in ("bbox", "geometric"), "overlap", "'bbox' or 'geometric'")
    need(c["method"] != "parallax" or c["overlap"] == "geometric", "overlap", "'geometric' for method 'parallax'")
    need(num(c["planar_share"]) and 0 < c["planar_share"], "planar_share", "a number > 0 (> 1: never planar)")
    rg = c["registration"]
    if not (isinstance(rg["k"], int) and rg["k"] >= 0 and num(rg["radius"]) and rg["radius"] > 0
            and rg["smooth"] in (1, 3, 5)):
        raise ConfigError(f"pipeline: registration needs k an integer ≥ 0, radius > 0 and smooth 1, 3 or 5; "
                          f"got {rg!r}")
    for k, v in c["regions"].items():
        if not num(v) or v < 0 or not np.isfinite(v):
            raise ConfigError(f"pipeline: regions.{k} must be a finite number ≥ 0, got {v!r}")
    need(c["model"] in ("homography", "fundamental"), "model", "'homography' or 'fundamental'")
    need(c["delta"] is None or (num(c["delta"]) and 0 <= c["delta"] < 1), "delta", "None or a number in [0, 1)")
    need(isinstance(c["margin"], int) and not isinstance(c["margin"], bool), "margin", "an integer")
    for k in ("min_pts", "min_keypoints", "min_matches", "min_inliers"):
        need(isinstance(c[k], int) and not isinstance(c[k], bool) and c[k] >= 1, k, "an integer ≥ 1")
    need(c["eps"] is None or (num(c["eps"]) and c["eps"] > 0), "eps", "None or a number > 0 (px)")
    need(c["eps_max"] is None or (num(c["eps_max"]) and 0 < c["eps_max"] <= 1), "eps_max", "None or in (0, 1]")
    need(num(c["ransac_px"]) and c["ransac_px"] > 0, "ransac_px", "a number > 0")
    need(num(c["min_overlap"]) and 0 <= c["min_overlap"] < 1, "min_overlap", "a number in [0, 1)")
    need(num(c["max_region_frac"]) and 0 < c["max_region_frac"] <= 1, "max_region_frac", "a number in (0, 1]")
    need(isinstance(c["missing"], bool), "missing", "true or false")
    need(isinstance(c["guided"], bool), "guided", "true or false")
    p = c["photometric"]
    if not (num(p["scale"]) and 0 < p["scale"] <= 1):
        raise ConfigError(f"pipeline: photometric.scale must be in (0, 1], got {p['scale']!r}")
    if not (isinstance(p["window"], int) and p["window"] >= 3 and p["window"] % 2 == 1):
        raise ConfigError(f"pipeline: photometric.window must be an odd integer ≥ 3, got {p['window']!r}")
    for k in ("threshold", "verify"):
        if not (num(p[k]) and 0 <= p[k] <= 1):
            raise ConfigError(f"pipeline: photometric.{k} must be in [0, 1], got {p[k]!r}")
    for k in ("noise", "min_area", "min_points", "search", "chroma", "min_brightness", "verify_search", "close",
              "nested_ratio", "nested_min_frac", "nested_iou", "nested_min_points",
              "max_sliver", "nested_ring"):
        if not (num(p[k]) and p[k] >= 0):
            raise ConfigError(f"pipeline: photometric.{k} must be a number ≥ 0, got {p[k]!r}")
    for k in ("nested", "nested_same"):
        if not isinstance(p[k], bool):
            raise ConfigError(f"pipeline: photometric.{k} must be true or false, got {p[k]!r}")


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as BGR uint8; unreadable, truncated or empty files raise ``FeatureError``."""
    p = Path(path)
    if not p.is_file():
        raise FeatureError(f"{p}: no such image file")
    data = np.fromfile(str(p), np.uint8)
    if data.size == 0:
        raise FeatureError(f"{p}: empty file")
    img = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise FeatureError(f"{p}: not a readable image (corrupt, truncated or unsupported format)")
    return img


def _validate_image(image: Any, role: str) -> np.ndarray:
    if isinstance(image, (str, Path)):
        image = read_image(image)
    if not isinstance(image, np.ndarray):
        raise FeatureError(f"{role} image must be a numpy array or a path, got {type(image).__name__}")
    if image.size == 0 or image.ndim not in (2, 3) or min(image.shape[:2]) < 8:
        raise FeatureError(f"{role} image has unusable shape {image.shape} (need H×W or H×W×3, H, W ≥ 8)")
    if image.dtype != np.uint8:
        raise FeatureError(f"{role} image dtype must be uint8, got {image.dtype}")
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    elif image.shape[2] == 1:
        image = cv2.cvtColor(image[:, :, 0], cv2.COLOR_GRAY2BGR)
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    elif image.shape[2] != 3:
        raise FeatureError(f"{role} image must have 1, 3 or 4 channels, got {image.shape[2]}")
    return image


def _rescaled(f: Features, size: tuple[int, int]) -> Features:
    sx, sy = size[0] / f.image_size[0], size[1] / f.image_size[1]
    kp = (f.keypoints * np.array([sx, sy], np.float32)).astype(np.float32)
    return Features(kp, f.scores, f.descriptors, (int(size[0]), int(size[1])), f.backend)


def _digest(image: np.ndarray) -> bytes:
    """Content key of an image (the dense-map cache's)."""
    import hashlib

    return hashlib.blake2b(np.ascontiguousarray(image).data, digest_size=16).digest() + bytes(str(image.shape),
                                                                                            "ascii")


def _lookup(mask: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """``mask`` (any dtype, H×W) at float points [N×2] (x, y); points outside read as 0."""
    h, w = mask.shape[:2]
    if len(pts) == 0:
        return np.zeros(0, mask.dtype)
    xi = np.round(pts[:, 0]).astype(np.int64)
    yi = np.round(pts[:, 1]).astype(np.int64)
    ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    out = np.zeros(len(pts), mask.dtype)
    out[ok] = mask[yi[ok], xi[ok]]
    return out


def _box(mask: np.ndarray) -> tuple[int, int, int, int]:
    x, y, w, h = cv2.boundingRect(mask.astype(np.uint8))
    return int(x), int(y), int(x + w), int(y + h)


def _polygon(mask: np.ndarray, scale: float = 1.0) -> list[tuple[int, int]]:
    cs, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not cs:
        return []
    c = max(cs, key=cv2.contourArea)
    c = np.round(cv2.approxPolyDP(c, 1.5, True).reshape(-1, 2) / scale).astype(int)
    return [tuple(p) for p in c.tolist()]


def _dbscan(pts: np.ndarray, eps: float, min_pts: int) -> np.ndarray:
    from sklearn.cluster import DBSCAN

    if len(pts) < min_pts:
        return np.full(len(pts), -1)
    return DBSCAN(eps=eps, min_samples=min_pts).fit(pts).labels_


class Pipeline:
    """The detector: ``Pipeline(preset, conf, backend).compare(ref_image, query_image) -> Report``.

    ``backend`` may be a name or a ready ``Backend`` instance (to share one loaded model between
    pipelines); it overrides ``conf["backend"]``.
    """

    default_conf = DEFAULT_CONF

    def __init__(self, preset: str = "default", conf: dict[str, Any] | None = None,
                 backend: str | Backend | None = None) -> None:
        if preset not in PRESETS:
            raise ConfigError(f"unknown preset {preset!r} (valid: {', '.join(PRESETS)})")
        base = merge_conf(DEFAULT_CONF, PRESETS[preset], f"preset {preset!r}")
        self.preset = preset
        self.conf = merge_conf(base, conf, "pipeline")
        if isinstance(backend, Backend):
            self.backend = backend
            self.conf["backend"] = backend.name
        else:
            name = backend if backend is not None else self.conf["backend"]
            self.conf["backend"] = name
            try:
                self.backend = get_backend(name, self.conf["backend_conf"])
            except ImportError as e:
                raise ConfigError(f"backend {name!r} is not available here: {e}") from e
        _check_conf(self.conf)
        if not self.conf["photometric"]["enabled"] or self.conf["overlap"] == "bbox":
            # the paper's path clusters every frame: import the clustering stack now, so the first
            # compare's timings measure work, not imports (the default path needs it only to split)
            import kneed  # noqa: F401
            import sklearn.cluster  # noqa: F401
            import sklearn.neighbors  # noqa: F401

        self.segmenter = None
        self._dense_cache: OrderedDict[bytes, Any] = OrderedDict()  # image digest → dense map (``_dense``)
        self._dense_lock = threading.Lock()  # the store extracts in several threads at its first start
        if self.conf["segmenter"] is not None:
            from detector.segment import get_segmenter

            self.segmenter = get_segmenter(self.conf["segmenter"], self.conf["segmenter_conf"])
        log.info("pipeline preset %r (%s), conf %s", preset, self.components, self.conf)

    @property
    def components(self) -> str:
        """What this pipeline runs, in words; for ``paper``, which of the paper's components are stand-ins.

        Named in every output of ``fleetwatch eval`` / ``detect``, so a "paper" figure never hides that it
        ran without the paper's SuperPoint + SuperGlue or Mask R-CNN."""
        c, be, seg = self.conf, self.backend.name, self.conf["segmenter"]
        if c["method"] == "parallax":
            return (f"{be} keypoints; parallax-tolerant registration (H + per-cell match hypotheses, k "
                    f"{c['registration']['k']}); photometric + descriptor + keypoint evidence; verified watershed "
                    f"regions; the homography method where ≥ {c['planar_share']:.0%} of static matches follow H")
        if self.preset != "paper":
            return (f"{be} keypoints; {c['overlap']} overlap; segmenter {seg or 'none'}; photometric check "
                    f"{'on' if c['photometric']['enabled'] else 'off'}")
        matcher = ("SuperPoint + SuperGlue (the paper's)" if be == "superpoint-superglue" else
                   f"{be} standing in for SuperPoint + SuperGlue (no SuperPoint/SuperGlue weights named)")
        if seg == "maskrcnn":
            segs = "Mask R-CNN instances with the paper's rule (the paper's)"
        elif seg is None:
            segs = "no segmenter, DBSCAN clusters only, standing in for Mask R-CNN (no Mask R-CNN weights named)"
        else:
            segs = f"{seg} segments standing in for Mask R-CNN instances"
        eps = f"eps {float(c['eps']):.2f} px" if c["eps"] is not None else "eps from the reference frame's knee"
        return f"{matcher}; {segs}; {c['overlap']} overlap; DBSCAN minPts {c['min_pts']}, {eps}"

    @property
    def delta(self) -> float:
        """Δ used when ``compare`` gets none: the configured one, else the backend's default."""
        if self.conf["delta"] is not None:
            return float(self.conf["delta"])
        from detector.calibrate import default_delta

        return default_delta(self.backend)

    @property
    def wants_dense(self) -> bool:
        """Whether this pipeline uses the backend's dense maps (the parallax method, a backend that has them):
        then a reference's map from the store (``compare(..., ref_dense=)``) saves a network pass."""
        return self.conf["method"] == "parallax" and hasattr(self.backend, "dense_map")

    def extract(self, image: np.ndarray | str | Path) -> Features:
        """The backend's features of ``image``. A backend that computes its dense map in the same forward
        pass (``extract_dense``) leaves that map in the dense cache, so the comparisons of this image with
        its references (``_compare_parallax``) do not run the network again: the same result, one pass."""
        return self.extract_with_dense(image)[0]

    def extract_with_dense(self, image: np.ndarray | str | Path) -> tuple[Features, DenseFeatures | None]:
        """``extract`` plus the raw dense map of the same pass (None when this pipeline uses none): the store
        keeps a reference's map to send with it."""
        image = _validate_image(image, "input")
        if not self.wants_dense or not hasattr(self.backend, "extract_dense"):
            return self.backend.extract(image), None
        feats, blob = self.backend.extract_dense(image)
        self.remember_dense(image, self.backend.dense_map(blob))
        return feats, blob

    def compare(self, ref_image: Any, query_image: Any, ref_feats: Features | None = None,
                query_feats: Features | None = None, delta: float | None = None, eps: float | None = None,
                ref_dense: DenseFeatures | None = None) -> Report:
        """Compare ``query_image`` with ``ref_image`` (BGR/grey arrays or paths); see the module docstring.

        ``delta`` / ``eps``: the camera's calibrated Δ and DBSCAN eps (the store's); None = the configured ones.
        ``ref_dense``: the reference's raw dense map from the store (``extract_with_dense``), used as the
        reference's map instead of running the network on it (the same map)."""
        return self.compare_traced(ref_image, query_image, ref_feats, query_feats, delta, eps, ref_dense)[0]

    def compare_traced(self, ref_image: Any, query_image: Any, ref_feats: Features | None = None,
                       query_feats: Features | None = None, delta: float | None = None, eps: float | None = None,
                       ref_dense: DenseFeatures | None = None) -> tuple[Report, Trace]:
        """``compare`` plus the intermediate results (for the panel)."""
        c = self.conf
        trace = Trace()
        t_all = time.perf_counter()
        timings: dict[str, float] = {}
        d = self.delta if delta is None else float(delta)
        if not 0 <= d < 1:
            raise ConfigError(f"pipeline: delta must be in [0, 1), got {delta!r}")
        fields: dict[str, Any] = {"delta": d, "backend": self.backend.name}
        try:
            query = _validate_image(query_image, "query")
            ref = _validate_image(ref_image, "reference")
        except FeatureError as e:
            return cannot_compare(f"unusable image: {e}", **fields), trace
        qh, qw = query.shape[:2]
        fields["image_size"] = (qw, qh)
        rh, rw = ref.shape[:2]
        if ref_dense is not None and (rw, rh) == (qw, qh) and self.wants_dense and ref_dense.backend == \
                self.backend.name:
            try:
                self.remember_dense(ref, self.backend.dense_map(ref_dense))
            except FeatureError as e:  # a map that does not fit: the network computes the reference's own
                log.warning("reference dense map not used: %s", e)
        if (rw, rh) != (qw, qh):
            if abs(np.log((rw / rh) / (qw / qh))) > np.log(1.1):
                return cannot_compare(
                    f"reference {rw}×{rh} and query {qw}×{qh} have different aspect ratios", **fields), trace
            log.warning("reference %d×%d rescaled to the query's %d×%d before comparing", rw, rh, qw, qh)
            ref = cv2.resize(ref, (qw, qh), interpolation=cv2.INTER_AREA if rw > qw else cv2.INTER_LINEAR)
        try:
            t = time.perf_counter()
            if ref_feats is None:
                ref_feats = self.backend.extract(ref)
            elif tuple(ref_feats.image_size) != (qw, qh):
                ref_feats = _rescaled(ref_feats, (qw, qh))
            if query_feats is None:
                query_feats = self.backend.extract(query)
            elif tuple(query_feats.image_size) != (qw, qh):
                return cannot_compare(f"query features are for a {query_feats.image_size} image, the query is "
                                      f"{qw}×{qh}", **fields), trace
            timings["extract"] = (time.perf_counter() - t) * 1e3
        except FeatureError as e:
            return cannot_compare(f"feature extraction failed: {e}", **fields), trace
        fields.update(n_query_keypoints=len(query_feats), n_ref_keypoints=len(ref_feats))
        trace.query_kp = query_feats.keypoints
        trace.query_matched = np.zeros(len(query_feats), bool)
        for f, role in ((ref_feats, "reference"), (query_feats, "query")):
            if len(f) < c["min_keypoints"]:
                return cannot_compare(
                    f"too few keypoints in the {role} ({len(f)} < {c['min_keypoints']}): blank, dark, "
                    "blurred or textureless frame", timings_ms=timings, **fields), trace
        t = time.perf_counter()
        try:
            all_matches = self.backend.match(ref_feats, query_feats)
            matches = all_matches.above(d)
        except FeatureError as e:
            return cannot_compare(f"matching failed: {e}", timings_ms=timings, **fields), trace
        timings["match"] = (time.perf_counter() - t) * 1e3
        fields["n_matches"] = len(matches)
        if len(matches) < c["min_matches"]:
            return cannot_compare(
                f"too few matches above Δ={d:g} ({len(matches)} < {c['min_matches']}): the views do not "
                "overlap, or the scene or lighting changed beyond recognition", timings_ms=timings, **fields), trace

        t_cmp = time.perf_counter()
        report = self._compare_matched(ref, query, ref_feats, query_feats, matches, fields, timings, trace,
                                       all_matches, eps)
        timings["compare"] = (time.perf_counter() - t_cmp) * 1e3
        timings["total"] = (time.perf_counter() - t_all) * 1e3
        report.timings_ms = timings
        return report, trace

    # -- the stages after matching --------------------------------------------------------------------

    def _compare_matched(self, ref: np.ndarray, query: np.ndarray, rf: Features, qf: Features,
                         matches: Matches, fields: dict[str, Any], timings: dict[str, float],
                         trace: Trace, all_matches: Matches | None = None, eps: float | None = None) -> Report:
        from detector.overlap import compute_overlap

        c = self.conf
        qw, qh = qf.image_size
        t = time.perf_counter()
        kw = {"model": c["model"], "threshold": float(c["ransac_px"])} if c["overlap"] == "geometric" else {}
        ov = compute_overlap(c["overlap"], rf, qf, matches, **kw)
        timings["overlap"] = (time.perf_counter() - t) * 1e3
        fields["n_inliers"] = len(ov.matches)
        if c["overlap"] == "geometric" and len(ov.matches) < c["min_inliers"]:
            return cannot_compare(
                f"too few geometrically consistent matches ({len(ov.matches)} inliers of {len(matches)} < "
                f"{c['min_inliers']}): the views do not overlap or the scene is not rigid", **fields)
        if ov.area < c["min_overlap"] * qw * qh:
            return cannot_compare(
                f"the views overlap on {ov.area / (qw * qh):.1%} of the query (< {c['min_overlap']:.0%})", **fields)
        fields["overlap"] = ov.polygon
        trace.overlap_mask = ov.mask
        trace.homography = ov.homography
        if c["method"] == "parallax":
            if ov.homography is None:
                return cannot_compare("no usable homography between the views (degenerate or folded fit)",
                                      **fields)
            from detector.registration import static_matches

            static, _, on_plane = static_matches(rf, qf, all_matches if all_matches is not None else matches,
                                                 matches, ov.homography, float(c["ransac_px"]))
            if (float(on_plane.mean()) if len(static) else 0.0) < c["planar_share"]:
                return self._compare_parallax(ref, query, rf, qf, static, ov, fields, timings, trace)
            # one homography explains the static scene (a plane, a pure rotation): no parallax to guard
            # against, and the homography method's recall-oriented regions apply
        if c["guided"] and ov.homography is not None and all_matches is not None:
            ov.matches = self._guided(rf, qf, all_matches, ov.homography)

        q_matched = np.zeros(len(qf), bool)
        q_matched[ov.matches.query] = True
        trace.query_matched = q_matched
        q_in = _lookup(ov.mask, qf.keypoints).astype(bool)
        q_unm = q_in & ~q_matched  # unmatched query points in the overlap: the evidence of an added object

        r_unm_pts = np.zeros((0, 2), np.float32)
        if ov.homography is not None:
            r_matched = np.zeros(len(rf), bool)
            r_matched[ov.matches.ref] = True
            mapped = cv2.perspectiveTransform(rf.keypoints.reshape(-1, 1, 2).astype(np.float64),
                                              ov.homography).reshape(-1, 2).astype(np.float32)
            trace.ref_kp_in_query, trace.ref_matched = mapped, r_matched
            r_in = _lookup(ov.mask, mapped).astype(bool)
            r_unm_pts = mapped[r_in & ~r_matched]

        diag = float(np.hypot(qw, qh))
        eps_cap = None if c["eps_max"] is None else c["eps_max"] * diag
        regions: list[Region] = []

        # dense photometric change (needs H)
        ph = c["photometric"]
        change_full = None
        if ph["enabled"] and ov.homography is not None:
            t = time.perf_counter()
            change_full, small = self._change(ref, query, ov.homography, ov.mask)
            if all_matches is not None and len(all_matches):
                src = rf.keypoints[all_matches.ref].reshape(-1, 1, 2).astype(np.float64)
                small["cand_q"] = qf.keypoints[all_matches.query]
                small["cand_res"] = small["cand_q"] - cv2.perspectiveTransform(src, ov.homography).reshape(-1, 2)
            trace.change = change_full
            timings["photometric"] = (time.perf_counter() - t) * 1e3

        # segments: the instance rule (+ photometric verification where available)
        t = time.perf_counter()
        used = np.zeros(len(qf), bool)
        if self.segmenter is not None:
            for mask, label, score, inside in self._selected_instances(query, ov.mask, qf.keypoints, q_unm,
                                                                        q_matched, trace):
                if change_full is not None:
                    score = float(change_full[mask].mean())
                    if score < ph["verify"]:
                        continue
                trace.selected.append(mask)
                used |= inside & q_unm
                n_u, n_m = int((inside & q_unm).sum()), int((inside & q_matched).sum())
                regions.append(Region(kind="added", source="segment", bbox=_box(mask),
                                      score=float(np.clip(score, 0, 1)), polygon=_polygon(mask), label=label,
                                      n_matched=n_m, n_unmatched=n_u))
            timings["segment"] = (time.perf_counter() - t) * 1e3

        t = time.perf_counter()
        left = qf.keypoints[q_unm & ~used]
        if change_full is not None:
            regions += self._change_regions(small, change_full, left, qf.keypoints[q_matched], r_unm_pts,
                                            ov.mask, regions, eps_cap, query, ref, ov.homography)
        else:
            regions += self._cluster_regions(left, qf.keypoints[q_matched], "added", eps_cap, trace, (qw, qh),
                                             rf.keypoints, eps)
            if c["missing"] and len(r_unm_pts):
                regions += self._cluster_regions(r_unm_pts, None, "missing", eps_cap, trace, (qw, qh),
                                                 rf.keypoints, eps)
        timings["regions"] = (time.perf_counter() - t) * 1e3
        return Report(status="ok", regions=regions, **fields)

    def _dense(self, image: np.ndarray) -> Any:
        """The backend's dense map of ``image``, kept for the last few images: the detector service and
        ``fleetwatch eval`` compare one query with a second reference (confirmation), and consecutive frames
        with the same reference, so a map is computed once per image, not once per comparison."""
        key = _digest(image)
        with self._dense_lock:
            if key in self._dense_cache:
                self._dense_cache.move_to_end(key)
                return self._dense_cache[key]
        dense = self.backend.dense(image)
        self.remember_dense(image, dense, key)
        return dense

    def remember_dense(self, image: np.ndarray, dense: Any, key: bytes | None = None) -> None:
        """Keep ``dense`` as the dense map of ``image`` (the last few images), for ``_dense``."""
        key = key or _digest(image)
        with self._dense_lock:
            self._dense_cache[key] = dense
            self._dense_cache.move_to_end(key)
            while len(self._dense_cache) > 4:
                self._dense_cache.popitem(last=False)

    def _compare_parallax(self, ref: np.ndarray, query: np.ndarray, rf: Features, qf: Features, static: Matches,
                          ov: Any, fields: dict[str, Any], timings: dict[str, float], trace: Trace) -> Report:
        """The default recipe: register (H + per-cell parallax), measure change, propose, verify, suppress."""
        from detector.evidence import keypoint_status, photometric, warp_reference
        from detector.regions import propose, suppress, verify
        from detector.registration import register

        c = self.conf
        qh, qw = query.shape[:2]
        t = time.perf_counter()
        q_dense, r_dense = self._dense(query), self._dense(ref)
        timings["dense"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        reg = register(rf, qf, static, ov.homography, q_dense, r_dense, int(c["registration"]["k"]),
                       float(c["registration"]["radius"]), int(c["registration"]["smooth"]))
        timings["register"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        p = c["photometric"]
        scale = float(p["scale"])
        mapping = reg.mapping(scale, (qw, qh))
        hs, ws = mapping.shape[:2]
        q_small = cv2.resize(query, (ws, hs), interpolation=cv2.INTER_AREA)
        warped, inside = warp_reference(ref, mapping, scale)
        inside &= cv2.resize(ov.mask.astype(np.uint8), (ws, hs), interpolation=cv2.INTER_NEAREST) > 0
        change, valid = photometric(q_small, warped, inside, p)
        trace.change = cv2.resize(change, (qw, qh), interpolation=cv2.INTER_LINEAR)
        timings["photometric"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        q_kp, q_m, r_kp, r_m = keypoint_status(rf, qf, reg.static, ov.homography)
        trace.query_matched, trace.ref_kp_in_query, trace.ref_matched = q_m, r_kp, r_m
        fields["n_inliers"] = len(reg.static)
        rc = c["regions"]
        props = propose(change, valid, rc, scale)
        ev = None if reg.cell_evidence is None else np.where(reg.cell_valid, reg.cell_evidence, 0.0)
        grey = [cv2.cvtColor(x, cv2.COLOR_BGR2GRAY).astype(np.float32) for x in (q_small, warped)]
        cell_scale = (reg.cell_valid.shape[1] / qw, reg.cell_valid.shape[0] / qh)
        props = verify(props, rc, scale, grey[0], grey[1], q_kp, q_m, r_kp, r_m, ev, cell_scale)
        kept = suppress(props, float(rc["nms_overlap"]))
        regions = [Region(kind=k.kind, source="change", bbox=self._scaled_box(k.mask, scale, scale, query.shape),
                          score=float(np.clip(k.change, 0, 1)), polygon=_polygon(k.mask, scale),
                          n_matched=k.n_matched, n_unmatched=k.n_unmatched) for k in kept]
        trace.selected = [cv2.resize(k.mask.astype(np.uint8), (qw, qh), interpolation=cv2.INTER_NEAREST) > 0
                          for k in kept]
        timings["regions"] = (time.perf_counter() - t) * 1e3
        log.debug("%d proposals, %d kept; rejected: %s", len(props), len(kept),
                  "; ".join(f"{pp.box} {pp.why}" for pp in props if pp.why)[:2000])
        return Report(status="ok", regions=regions, **fields)

    def _guided(self, rf: Features, qf: Features, all_matches: Matches, hmat: np.ndarray) -> Matches:
        """Every mutual candidate (at Δ = 0) that agrees with H within the RANSAC threshold counts as matched.

        Δ picks reliable matches to fit the geometry; once H is known, a weaker match that lands where H
        says is evidence that the point is still there. Without this, a strict (self-calibrated) Δ turns
        true matches into "unmatched" evidence all over the frame.
        """
        if len(all_matches) == 0:
            return all_matches
        src = rf.keypoints[all_matches.ref].reshape(-1, 1, 2).astype(np.float64)
        proj = cv2.perspectiveTransform(src, hmat).reshape(-1, 2)
        err = np.linalg.norm(proj - qf.keypoints[all_matches.query], axis=1)
        return all_matches.subset(err < float(self.conf["ransac_px"]))

    def _selected_instances(self, query: np.ndarray, roi: np.ndarray, kp: np.ndarray, q_unm: np.ndarray,
                            q_matched: np.ndarray, trace: Trace):
        """(mask, label, score, keypoints-inside) of the instances passing the paper's rule
        ``n_unmatched − n_matched ≥ margin`` (and n_unmatched ≥ 1). Label-image segmenters are counted with
        one ``bincount`` and only the selected masks are built."""
        margin = self.conf["margin"]
        if hasattr(self.segmenter, "labels"):
            lab = self.segmenter.labels(query)
            sc = self.segmenter.conf
            lab = np.where(roi, lab + 1, 0)  # 0 = outside the overlap
            n = int(lab.max()) + 1
            area = np.bincount(lab.ravel(), minlength=n)
            kl = _lookup(lab, kp).astype(np.int64)
            nu = np.bincount(kl[q_unm], minlength=n)
            nm = np.bincount(kl[q_matched], minlength=n)
            roi_area = max(1, int(roi.sum()))
            ok = (area >= sc["min_area"]) & (area <= sc["max_area_frac"] * roi_area) & (nu >= 1) & (nu - nm >= margin)
            ok[0] = False
            trace.labels = lab
            for i in np.flatnonzero(ok):
                m = lab == i
                yield m, None, 1.0, kl == i
            return
        x0, y0, x1, y1 = _box(roi)
        for inst in self.segmenter.segment(query, (x0, y0, x1, y1)):
            m = inst.mask & roi
            if not m.any():
                continue
            trace.instances.append(m)
            inside = _lookup(m, kp).astype(bool)
            n_u, n_m = int((inside & q_unm).sum()), int((inside & q_matched).sum())
            if n_u >= 1 and n_u - n_m >= margin:
                yield m, inst.label, inst.score, inside

    def _cluster_regions(self, pts: np.ndarray, matched_pts: np.ndarray | None, kind: RegionKind,
                         eps_cap: float | None, trace: Trace, size: tuple[int, int],
                         ref_kp: np.ndarray, given_eps: float | None = None) -> list[Region]:
        """The paper's DBSCAN on leftover unmatched points; each cluster's box is its points' min/max.

        eps: the camera's calibrated one (``given_eps`` from the store, else ``conf["eps"]``), else the
        k-distance knee of the reference frame's keypoints (``EPS_FALLBACK_PX`` when it has none)."""
        from detector.calibrate import EPS_FALLBACK_PX, dbscan_eps

        c = self.conf
        if len(pts) < c["min_pts"]:
            return []
        if given_eps is not None:
            eps = float(given_eps)
        elif c["eps"] is not None:
            eps = float(c["eps"])
        else:
            eps = trace.eps if trace.eps is not None else dbscan_eps(ref_kp, k=c["min_pts"], fallback=EPS_FALLBACK_PX)
        if eps_cap is not None:
            eps = min(eps, eps_cap)
        trace.eps = eps
        labels = _dbscan(pts, eps, c["min_pts"])
        out = []
        w, h = size
        for k in sorted(set(labels) - {-1}):
            p = pts[labels == k]
            x0, y0 = np.floor(p.min(0)).astype(int)
            x1, y1 = np.ceil(p.max(0)).astype(int) + 1
            box = (max(0, int(x0)), max(0, int(y0)), min(w, int(x1)), min(h, int(y1)))
            n_m = 0
            if matched_pts is not None and len(matched_pts):
                n_m = _in_box(matched_pts, box)
            hull = cv2.convexHull(p.astype(np.float32)).reshape(-1, 2) if len(p) >= 3 else p
            score = float(len(p) / (len(p) + n_m))
            out.append(Region(kind=kind, source="cluster", bbox=box, score=score,
                              polygon=[(int(x), int(y)) for x, y in hull], n_matched=n_m, n_unmatched=len(p)))
        return out

    def _change(self, ref: np.ndarray, query: np.ndarray, hmat: np.ndarray, overlap: np.ndarray
                ) -> tuple[np.ndarray, dict[str, Any]]:
        """The change map at full resolution and the working-scale pieces the region step needs."""
        p = self.conf["photometric"]
        s = float(p["scale"])
        qh, qw = query.shape[:2]
        ws, hs = max(8, round(qw * s)), max(8, round(qh * s))
        sm = np.diag([ws / qw, hs / qh, 1.0])
        hs_mat = sm @ hmat @ np.linalg.inv(sm)
        q_small = cv2.resize(query, (ws, hs), interpolation=cv2.INTER_AREA)
        r_small = cv2.resize(ref, (ws, hs), interpolation=cv2.INTER_AREA)
        warped = cv2.warpPerspective(r_small, hs_mat, (ws, hs), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REFLECT)
        inside = cv2.warpPerspective(np.ones((hs, ws), np.uint8), hs_mat, (ws, hs), flags=cv2.INTER_NEAREST)
        ov_small = cv2.resize(overlap.astype(np.uint8), (ws, hs), interpolation=cv2.INTER_NEAREST)
        valid = cv2.erode(inside & ov_small, np.ones((p["window"], p["window"]), np.uint8)) > 0
        corrected = colour_corrected(warped, q_small, valid) if p["chroma"] > 0 else None
        ch = change_map(q_small, warped, valid, p, ref_corrected=corrected)
        full = cv2.resize(ch, (qw, qh), interpolation=cv2.INTER_LINEAR)
        lab_q, lab_r = (cv2.cvtColor(x, cv2.COLOR_BGR2LAB) for x in (q_small, warped))
        return full, {"change": ch, "valid": valid, "scale": (ws / qw, hs / qh), "q": q_small, "r": warped,
                      "r_corrected": corrected, "lab_q": lab_q, "lab_r": lab_r}

    def _verified(self, comp: np.ndarray, small: dict[str, Any]) -> float:
        """Mean change inside ``comp`` when the reference may shift by ±``verify_search`` px per pixel:
        edges displaced by parallax (furniture that one homography cannot register) or by repetitive
        texture find their match nearby and fade; a real object does not."""
        p = self.conf["photometric"]
        m = int(p["verify_search"]) + p["window"]
        x0, y0, x1, y1 = _box(comp)
        h, w = comp.shape
        ys, xs = slice(max(0, y0 - m), min(h, y1 + m)), slice(max(0, x0 - m), min(w, x1 + m))
        rc = small["r_corrected"]
        ch = change_map(small["q"][ys, xs], small["r"][ys, xs], small["valid"][ys, xs], p,
                        search=int(p["verify_search"]), ref_corrected=None if rc is None else rc[ys, xs])
        score = float(ch[comp[ys, xs]].mean())
        shift = self._local_shift((x0, y0, x1, y1), small)
        if shift is not None and score >= p["verify"]:
            # a nearby surface that moved consistently (parallax): compare against the reference moved so
            m = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
            r2 = cv2.warpAffine(small["r"], m, (w, h), borderMode=cv2.BORDER_REFLECT)
            rc2 = None if rc is None else cv2.warpAffine(rc, m, (w, h), borderMode=cv2.BORDER_REFLECT)
            ch2 = change_map(small["q"][ys, xs], r2[ys, xs], small["valid"][ys, xs], p,
                             search=int(p["verify_search"]), ref_corrected=None if rc2 is None else rc2[ys, xs])
            score = min(score, float(ch2[comp[ys, xs]].mean()))
        return score

    def _local_shift(self, box: tuple[int, int, int, int], small: dict[str, Any]) -> tuple[float, float] | None:
        """The consistent displacement (working-scale px) of the mutual matches around ``box`` that H does
        not explain — a surface nearer or farther than the plane H registered — or None."""
        pts, res = small.get("cand_q"), small.get("cand_res")
        if pts is None or len(pts) == 0:
            return None
        sx, sy = small["scale"]
        x0, y0, x1, y1 = box
        mx, my = 0.5 * (x1 - x0) + 4, 0.5 * (y1 - y0) + 4
        px, py = pts[:, 0] * sx, pts[:, 1] * sy
        near = (px >= x0 - mx) & (px < x1 + mx) & (py >= y0 - my) & (py < y1 + my)
        r = res[near]
        n = np.linalg.norm(r, axis=1)
        r = r[(n >= self.conf["ransac_px"]) & (n < 60)]
        if len(r) < 5:
            return None
        med = np.median(r, axis=0)
        agree = np.linalg.norm(r - med, axis=1) < self.conf["ransac_px"]
        if agree.sum() < 5 or agree.mean() < 0.5:
            return None
        return float(med[0] * sx), float(med[1] * sy)

    def _change_regions(self, small: dict[str, Any], change_full: np.ndarray, unm: np.ndarray,
                        matched: np.ndarray, r_unm: np.ndarray, overlap: np.ndarray, taken: list[Region],
                        eps_cap: float | None, query: np.ndarray, ref: np.ndarray, hmat: np.ndarray
                        ) -> list[Region]:
        """The homography method's regions (the first default): connected components of the change map.

        The change map is the query against the reference warped by one homography; a component needs
        ``min_points`` unmatched keypoints (so regions are object-sized), must stay changed when the
        reference may shift ±``verify_search`` px (parallax, repeated texture), is split into DBSCAN
        clusters of its points when larger than ``max_region_frac`` of the overlap, is ``missing`` when its
        reference side stands out from its surroundings (colour histograms) and the query side does not,
        and may hold a second, nested object (``_nested``). Full-height slivers (``max_sliver``) are
        dropped. What was measured for each rule is in BENCHMARKS.md ("The homography method")."""
        c = self.conf
        p = c["photometric"]
        ch = small["change"]
        sx, sy = small["scale"]
        binary = (ch > p["threshold"]).astype(np.uint8)
        binary = cv2.morphologyEx(binary, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        k = int(p["close"])
        if k > 1:  # bridge the gaps of one object's change (flat interiors change only along edges)
            binary = cv2.morphologyEx(binary, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        n, lab, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
        if n <= 1:
            return []
        # fill holes: a flat object on a flat background changes only along its outline
        filled = np.zeros_like(lab)
        for i in range(1, n):
            if stats[i, cv2.CC_STAT_AREA] * (1 / (sx * sy)) < p["min_area"]:
                continue
            x, y, w, h = stats[i, :4]
            sub = (lab[y:y + h, x:x + w] == i).astype(np.uint8)
            cs, _ = cv2.findContours(sub, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            solid = np.zeros_like(sub)
            cv2.drawContours(solid, cs, -1, 1, -1)
            region = filled[y:y + h, x:x + w]
            region[(solid > 0) & (region == 0)] = i
        scale_pts = np.array([sx, sy], np.float32)

        def count(pts: np.ndarray) -> np.ndarray:
            return np.bincount(_lookup(filled, pts * scale_pts).astype(np.int64), minlength=n)

        cu, cm, cr = count(unm), count(matched), count(r_unm)
        ov_area = max(1.0, float(overlap.sum()) * sx * sy)
        out: list[Region] = []
        taken_boxes = [r.bbox for r in taken]
        for i in range(1, n):
            comp = filled == i
            area = int(comp.sum())
            if area == 0:
                continue
            n_u, n_m, n_r = int(cu[i]), int(cm[i]), int(cr[i])
            if max(n_u, n_r) < p["min_points"] or max(n_u, n_r) - n_m < c["margin"]:
                continue
            if area > c["max_region_frac"] * ov_area:
                out += self._split(comp, ch, unm, r_unm, scale_pts, eps_cap, matched)
                continue
            box = self._scaled_box(comp, sx, sy, query.shape)
            if taken_boxes and box_iou([box], taken_boxes).max() > 0.5:
                continue  # already reported as a segment
            bh, bw = box[3] - box[1], box[2] - box[0]
            if p["max_sliver"] and bh >= 0.9 * query.shape[0] and bh >= p["max_sliver"] * bw:
                continue  # a full-height sliver: a wall corner or door frame seen with parallax
            if p["verify_search"] > p["search"] and self._verified(comp, small) < p["verify"]:
                continue  # parallax or repetitive texture, not an object
            kind = self._added_or_missing(comp, small, n_u, n_r)
            score = float(np.clip(ch[comp].mean(), 0, 1))  # mean change inside the region
            out.append(Region(kind=kind, source="change", bbox=box, score=score, polygon=_polygon(comp, sx),
                              n_matched=n_m, n_unmatched=n_u if kind == "added" else n_r))
            if p["nested"]:
                out += self._nested(comp, box, kind, small, unm, r_unm, scale_pts, query.shape)
        return out

    @staticmethod
    def _scaled_box(comp: np.ndarray, sx: float, sy: float, shape: tuple[int, ...]) -> tuple[int, int, int, int]:
        x0, y0, x1, y1 = _box(comp)
        h, w = shape[:2]
        return (max(0, int(np.floor(x0 / sx))), max(0, int(np.floor(y0 / sy))),
                min(w, int(np.ceil(x1 / sx))), min(h, int(np.ceil(y1 / sy))))

    def _added_or_missing(self, comp: np.ndarray, small: dict[str, Any], n_u: int, n_r: int) -> RegionKind:
        """``added`` or ``missing``: the foreign thing is the side that differs from its surroundings.

        The ring around the change is background in both images. Added: the query's region has colours its
        ring lacks (the reference's region looks like its ring); removed: the other way round. Colour
        histograms (Lab, Bhattacharyya distance) of region vs ring, query side against reference side.
        """
        if not self.conf["missing"]:
            return "added"
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (15, 15))
        ring = (cv2.dilate(comp.astype(np.uint8), k) > 0) & ~comp & small["valid"]
        if ring.sum() < 20:
            return "added" if n_u >= n_r else "missing"

        def dist(img: np.ndarray) -> float:
            hists = []
            for m in (comp, ring):
                h = cv2.calcHist([img], [0, 1, 2], m.astype(np.uint8), [6, 6, 6], [0, 256, 0, 256, 0, 256])
                hists.append(h / max(1.0, float(h.sum())))
            return float(cv2.compareHist(hists[0], hists[1], cv2.HISTCMP_BHATTACHARYYA))

        dq, dr = dist(small["lab_q"]), dist(small["lab_r"])
        return "missing" if dr > dq else "added"

    def _foreign(self, comp: np.ndarray, lab: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Pixels of ``comp`` whose colour (``lab``, one side's Lab image) is rare in the ring around it
        (the background, the same in both images) and frequent inside: that side's foreign object(s)."""
        p = self.conf["photometric"]
        r = int(p["nested_ring"])
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        ring = (cv2.dilate(comp.astype(np.uint8), k) > 0) & ~comp & valid
        if ring.sum() < 20:
            return np.zeros_like(comp)
        x0, y0, x1, y1 = _box(cv2.dilate(comp.astype(np.uint8), k))
        sub, cm, rm = lab[y0:y1, x0:x1], comp[y0:y1, x0:x1], ring[y0:y1, x0:x1]
        idx = sub.astype(np.int32) >> 5  # 8 bins per Lab channel
        flat = (idx[:, :, 0] * 64 + idx[:, :, 1] * 8 + idx[:, :, 2]).ravel()
        hr = np.bincount(flat[rm.ravel()], minlength=512).astype(np.float32)
        hc = np.bincount(flat[cm.ravel()], minlength=512).astype(np.float32)
        hr = cv2.GaussianBlur(hr.reshape(8, 64), (3, 3), 0).ravel() / max(1.0, float(hr.sum()))
        hc = hc / max(1.0, float(hc.sum()))
        bp = (hc / (hr + 1e-3))[flat].reshape(cm.shape)  # how much likelier inside than around
        fg = ((bp > p["nested_ratio"]) & cm).astype(np.uint8)
        fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
        out = np.zeros_like(comp)
        out[y0:y1, x0:x1] = fg > 0
        return out

    def _nested(self, comp: np.ndarray, box: tuple[int, int, int, int], primary: str, small: dict[str, Any],
                unm: np.ndarray, r_unm: np.ndarray, scale_pts: np.ndarray, shape: tuple[int, ...]) -> list[Region]:
        """Objects inside one changed component besides the one its box describes: things added where a
        removed one stood, a removed thing behind an added one, two neighbours of different colours.
        Each side's foreign pixels (``_foreign``) split into blobs; a blob supported by an unmatched
        keypoint of its side whose box differs from the component's becomes a region of its own."""
        p = self.conf["photometric"]
        sx, sy = small["scale"]
        out: list[Region] = []
        boxes = [box]
        for kind, lab, pts in (("added", small["lab_q"], unm), ("missing", small["lab_r"], r_unm)):
            if kind == primary and not p["nested_same"]:
                continue
            fg = self._foreign(comp, lab, small["valid"]).astype(np.uint8)
            if kind == "missing" and p["nested_outside"] > 0:
                # a removed thing behind the new one shows where the new one is not; the background
                # the new object merely hides lies inside it
                own = self._foreign(comp, small["lab_q"], small["valid"])
            n, lab_fg, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
            if n <= 1:
                continue
            nu = np.bincount(_lookup(lab_fg, pts * scale_pts).astype(np.int64), minlength=n)
            for i in range(1, n):
                area = stats[i, cv2.CC_STAT_AREA]
                if area / (sx * sy) < p["min_area"] or nu[i] < p["nested_min_points"]:
                    continue
                m = lab_fg == i
                if kind == "missing" and p["nested_outside"] > 0 and float((~own[m]).mean()) < p["nested_outside"]:
                    continue
                b = self._scaled_box(m, sx, sy, shape)
                if _area(b) < p["nested_min_frac"] * _area(box) or box_iou([b], boxes).max() > p["nested_iou"]:
                    continue
                boxes.append(b)
                out.append(Region(kind=kind, source="change", bbox=b,
                                  score=float(np.clip(small["change"][m].mean(), 0, 1)), polygon=_polygon(m, sx),
                                  n_matched=0, n_unmatched=int(nu[i])))
        return out

    def _split(self, comp: np.ndarray, ch: np.ndarray, unm: np.ndarray, r_unm: np.ndarray, scale_pts: np.ndarray,
               eps_cap: float | None, matched: np.ndarray) -> list[Region]:
        """An oversize changed component (failed registration): only its dense clusters of unmatched points."""
        c = self.conf
        p = c["photometric"]
        inside = _lookup(comp, unm * scale_pts).astype(bool)
        pts = unm[inside]
        if len(pts) < c["min_pts"]:
            return []
        eps = eps_cap if eps_cap is not None else 30.0
        labels = _dbscan(pts, eps, c["min_pts"])
        out = []
        h, w = ch.shape
        for k in sorted(set(labels) - {-1}):
            q = pts[labels == k]
            x0, y0 = np.floor(q.min(0) * scale_pts).astype(int)
            x1, y1 = np.ceil(q.max(0) * scale_pts).astype(int) + 1
            sub = ch[max(0, y0):min(h, y1), max(0, x0):min(w, x1)]
            if sub.size == 0 or float(sub.mean()) < p["verify"]:
                continue
            box = (int(q[:, 0].min()), int(q[:, 1].min()), int(np.ceil(q[:, 0].max())) + 1,
                   int(np.ceil(q[:, 1].max())) + 1)
            n_m = _in_box(matched, box)
            if len(q) - n_m < c["margin"]:
                continue
            hull = cv2.convexHull(q.astype(np.float32)).reshape(-1, 2)
            out.append(Region(kind="added", source="cluster", bbox=box, score=float(np.clip(sub.mean(), 0, 1)),
                              polygon=[(int(x), int(y)) for x, y in hull], n_matched=n_m, n_unmatched=len(q)))
        return out


def _area(b: tuple[int, int, int, int]) -> int:
    return max(0, b[2] - b[0]) * max(0, b[3] - b[1])


def _in_box(pts: np.ndarray, box: tuple[int, int, int, int]) -> int:
    """How many points (x, y) lie in the box x0, y0, x1, y1 (exclusive)."""
    if len(pts) == 0:
        return 0
    x, y = pts[:, 0], pts[:, 1]
    return int(((x >= box[0]) & (x < box[2]) & (y >= box[1]) & (y < box[3])).sum())
