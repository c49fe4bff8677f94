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
     paper's unmatched-vs-matched keypoint rule, surroundings that the reference sees (its keypoints
     there matched, or the change map quiet around the box), a size beyond what the parallax around it
     could reveal from behind a nearer surface, the mean change, a two-way "is it anywhere nearby in the
     other image" NCC test (which also decides added vs missing) and the descriptor evidence; one region
     per object (a verified basin grown over its object's other fragments, touching objects split apart).
     A change that failed only because the reference did not see its surroundings goes to the report's
     ``unseen``, for the next reference to tell (``detector.compare.confirm``).
  Δ still decides what "matched" means for fitting the geometry; the region rule counts static matches
  of any confidence (a strict Δ would otherwise turn true matches into unmatched evidence).
- ``homography`` (preset ``homography``): the first default, kept to measure against — one homography,
  guided matches, a thresholded photometric change map split into components, a symmetric pass for
  removed objects and a nested-object pass (``detector.homography``).
- ``paper`` (preset ``paper``): the paper's method — bbox overlap, the instance rule on segments, DBSCAN of
  the leftover unmatched points; no geometric or photometric check (``detector.homography`` too).

**Per camera, from the clean run.** The parallax method's cues were set on real revisits; where one plane
and the colours explain the scene (the simulator's sites) the homography method finds far more. Which case
a camera is in is measured on its own clean run at calibration time, beside Δ
(``detector.calibrate.check_method``): where the homography method reports at most 0.5 regions per pair of
clean frames a revisit's baseline apart (all false: nothing changed), that camera's frames are compared by it
(``compare(..., method="homography")``, passed by the store's reply and by ``fleetwatch eval``); elsewhere
by the preset's method. The ``paper`` preset is never switched.

Every setting, with the reason for its value, and the presets are in ``detector.presets``. What was measured
for each choice, and the history of the numbers, is in BENCHMARKS.md (scripts:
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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from detector.features import Backend, FeatureError, Features, Matches, get_backend
from detector.homography import mask_polygon, scaled_box
from detector.presets import DEFAULT_CONF, PRESETS, check_conf
from fleet.conf import ConfigError, merge_conf
from fleet.features import DenseFeatures
from fleet.report import Region, Report, cannot_compare

# (overlap polygon in query px or None, the query keypoints' matched flags) → are the regions needed?
RegionsNeeded = Callable[[Any, np.ndarray], bool]

log = logging.getLogger(__name__)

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
    proposals: list[Any] = field(default_factory=list)  # parallax method: every proposal with its cues and ``why``


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as BGR uint8; unreadable, truncated or empty files raise ``FeatureError``."""
    from fleet import images

    p = Path(path)
    if not p.is_file():
        raise FeatureError(f"{p}: no such image file")
    try:  # header checked first: a decompression bomb is refused before any pixel is allocated
        return images.read_file(p)
    except images.ImageError as e:
        raise FeatureError(str(e)) from e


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
    """Content key of an image (the dense-map cache's: the last few images of one process). CRC-32 and
    Adler-32 of the pixels with the shape: 64 bits tell four cached frames apart, at half of BLAKE2's cost
    (0.8 against 1.8 ms per 640×480 frame, ``benchmarks/bench_exact.py``; a comparison keys up to four images)."""
    import zlib

    data = np.ascontiguousarray(image).data
    return zlib.crc32(data).to_bytes(4, "little") + zlib.adler32(data).to_bytes(4, "little") + bytes(
        f"{image.shape}{image.dtype}", "ascii")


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
        check_conf(self.conf)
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
                    f"regions; the homography method where ≥ {c['planar_share']:.0%} of static matches follow H, "
                    "and for a camera whose clean run it passes quietly (detector.calibrate.check_method)")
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
                ref_dense: DenseFeatures | None = None, method: str | None = None,
                regions_needed: RegionsNeeded | None = None) -> Report:
        """Compare ``query_image`` with ``ref_image`` (BGR/grey arrays or paths); see the module docstring.

        ``delta`` / ``eps``: the camera's calibrated Δ and DBSCAN eps (the store's); None = the configured ones.
        ``ref_dense``: the reference's raw dense map from the store (``extract_with_dense``), used as the
        reference's map instead of running the network on it (the same map).
        ``method``: the camera's calibrated method (``detector.calibrate.check_method``): "homography" runs
        the homography method when this pipeline's method is ``parallax``; None / "" = the configured one.
        The ``paper`` method is never switched (it stays the paper's).
        ``regions_needed(overlap, query_matched)``: asked once the overlap polygon and the query's matched
        flags are known; False stops the comparison there with an ``ok`` report without regions (the
        multi-reference confirmation needs a second comparison's regions only for some boxes:
        ``detector.compare.NeedsRegions``)."""
        return self.compare_traced(ref_image, query_image, ref_feats, query_feats, delta, eps, ref_dense, method,
                                   regions_needed)[0]

    def compare_traced(self, ref_image: Any, query_image: Any, ref_feats: Features | None = None,
                       query_feats: Features | None = None, delta: float | None = None, eps: float | None = None,
                       ref_dense: DenseFeatures | None = None, method: str | None = None,
                       regions_needed: RegionsNeeded | None = None, matches: Matches | None = None
                       ) -> tuple[Report, Trace]:
        """``compare`` plus the intermediate results (for the panel).

        ``matches``: ``backend.match(ref_feats, query_feats)`` computed elsewhere — another worker process with
        the same model matched this pair while this one compared the first reference (``detector.compare``,
        matching ahead) — used instead of matching again (the same matches: same model, same inputs). Ignored
        when features are extracted here or the reference's are rescaled to the query's size (those would
        match otherwise)."""
        c = self.conf
        if method not in (None, "", "homography", "parallax"):
            raise ConfigError(f"pipeline: method override must be 'homography', 'parallax' or empty, got {method!r}")
        if method and c["method"] == "parallax" and method != c["method"]:
            c = {**c, "method": method}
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
                matches = None  # given matches are of given features
            elif tuple(ref_feats.image_size) != (qw, qh):
                ref_feats = _rescaled(ref_feats, (qw, qh))
                matches = None
            if query_feats is None:
                query_feats = self.backend.extract(query)
                matches = None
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
            all_matches = self.backend.match(ref_feats, query_feats) if matches is None else matches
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
                                       all_matches, eps, c, regions_needed)
        timings["compare"] = (time.perf_counter() - t_cmp) * 1e3
        timings["total"] = (time.perf_counter() - t_all) * 1e3
        report.timings_ms = timings
        return report, trace

    # -- the stages after matching --------------------------------------------------------------------

    def _compare_matched(self, ref: np.ndarray, query: np.ndarray, rf: Features, qf: Features,
                         matches: Matches, fields: dict[str, Any], timings: dict[str, float],
                         trace: Trace, all_matches: Matches | None = None, eps: float | None = None,
                         conf: dict[str, Any] | None = None, regions_needed: RegionsNeeded | None = None) -> Report:
        from detector.overlap import compute_overlap

        c = self.conf if conf is None else conf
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
                return self._compare_parallax(ref, query, rf, qf, static, ov, fields, timings, trace, regions_needed)
            # one homography explains the static scene (a plane, a pure rotation): no parallax to guard
            # against, and the homography method's recall-oriented regions apply
        from detector.homography import HomographyMethod

        return HomographyMethod(c, self.segmenter).compare(ref, query, rf, qf, ov, all_matches, fields, timings,
                                                           trace, eps, regions_needed)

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
                          ov: Any, fields: dict[str, Any], timings: dict[str, float], trace: Trace,
                          regions_needed: RegionsNeeded | None = None) -> Report:
        """The default recipe: register (H + per-cell parallax), measure change, propose, verify, suppress."""
        from detector.evidence import keypoint_status, photometric, warp_reference
        from detector.regions import body, propose, suppress, unseen, verify_and_grow
        from detector.registration import register

        c = self.conf
        qh, qw = query.shape[:2]
        if regions_needed is not None:
            q_matched = np.zeros(len(qf), bool)
            q_matched[static.query] = True  # what keypoint_status finds below ("matched" = a static match)
            if not regions_needed(fields.get("overlap"), q_matched):
                trace.query_matched = q_matched
                return Report(status="ok", regions=[], **fields)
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
        grey = [cv2.cvtColor(x, cv2.COLOR_BGR2GRAY).astype(np.float32) for x in (q_small, warped)]
        cell_scale = (reg.cell_valid.shape[1] / qw, reg.cell_valid.shape[0] / qh)
        sq = q_kp[reg.static.query]  # the static matches' parallax: query position − H(reference position)
        # verified, then a verified basin grown over its object's other fragments (regions.py, step 3)
        props = verify_and_grow(props, rc, scale, grey[0], grey[1], q_kp, q_m, r_kp, r_m, reg.cell_evidence,
                                cell_scale, (sq, sq - r_kp[reg.static.ref]), (change, valid))
        trace.proposals = props
        kept = suppress(props, float(rc["nms_overlap"]))
        aside = unseen(props, kept, float(rc["nms_overlap"]))  # for another reference to tell (compare.confirm)

        def as_regions(ps: list[Any]) -> tuple[list[Region], list[np.ndarray]]:
            bodies = [body(k.mask, float(rc["trim"])) for k in ps]  # the box fits the object, not edge spill
            return [Region(kind=k.kind, source="change", bbox=scaled_box(m, scale, scale, query.shape),
                           score=float(np.clip(k.change, 0, 1)), polygon=mask_polygon(m, scale),
                           n_matched=k.n_matched, n_unmatched=k.n_unmatched)
                    for k, m in zip(ps, bodies, strict=True)], bodies

        regions, bodies = as_regions(kept)
        trace.selected = [cv2.resize(m.astype(np.uint8), (qw, qh), interpolation=cv2.INTER_NEAREST) > 0
                          for m in bodies]
        timings["regions"] = (time.perf_counter() - t) * 1e3
        log.debug("%d proposals, %d kept, %d unseen; rejected: %s", len(props), len(kept), len(aside),
                  "; ".join(f"{pp.box} {pp.why}" for pp in props if pp.why)[:2000])
        return Report(status="ok", regions=regions, unseen=as_regions(aside)[0], **fields)
