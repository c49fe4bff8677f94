"""The detection pipeline on generated pairs: objects found, change-free pairs quiet, removed objects
reported missing, and every unusable input answered with ``cannot_compare`` and its reason."""

from __future__ import annotations

import cv2
import msgspec
import numpy as np
import pytest

from detector.features import get_backend
from detector.pipeline import Pipeline
from detector.presets import PRESETS
from detector.synth import make_pair
from fleet.conf import ConfigError
from fleet.geometry import iou as box_iou
from fleet.report import Report

SIZE = (320, 240)



@pytest.fixture(scope="module")
def sift_pipe() -> Pipeline:
    return Pipeline("default", backend=get_backend("sift", {"max_keypoints": 1000}))


@pytest.fixture(scope="module")
def learned_pipe() -> Pipeline:
    import torch

    torch.set_num_threads(1)
    return Pipeline("default", conf={"backend_conf": {"max_keypoints": 512, "threads": 1}})


def _best(report: Report, box) -> tuple[float, str | None]:
    scored = [(box_iou(r.bbox, box), r.kind) for r in report.regions]
    return max(scored, default=(0.0, None))


@pytest.mark.parametrize("scene,seed,source", [("astronaut", 0, "coffee"), ("chelsea", 1, None),
                                               ("procedural", 2, "chelsea")])
def test_added_object_found_sift(sift_pipe, scene, seed, source):
    p = make_pair("added", scene=scene, seed=seed, size=SIZE, object_source=source)
    r = sift_pipe.compare(p.ref, p.query)
    assert r.status == "ok", r.reason
    iou, kind = _best(r, p.boxes()[0])
    assert iou >= 0.5 and kind == "added", r.regions
    assert len(r.regions) == 1, r.regions
    assert r.n_inliers > 30 and r.overlap and r.backend == "sift"
    for stage in ("extract", "match", "overlap", "photometric", "regions", "compare", "total"):
        assert r.timings_ms[stage] >= 0
    msgspec.json.decode(r.to_json(), type=Report)  # serialisable as-is


def test_added_object_found_default_backend(learned_pipe):
    assert learned_pipe.backend.name == "xfeat-lighterglue"
    p = make_pair("added", scene="astronaut", seed=0, size=SIZE)
    r = learned_pipe.compare(p.ref, p.query)
    assert r.status == "ok", r.reason
    iou, kind = _best(r, p.boxes()[0])
    assert iou >= 0.5 and kind == "added", r.regions
    free = make_pair("none", scene="astronaut", seed=4, size=SIZE)
    r = learned_pipe.compare(free.ref, free.query)
    assert r.status == "ok" and r.regions == [], r.regions


@pytest.mark.parametrize("scene,seed", [("astronaut", 5), ("coffee", 6), ("procedural", 7)])
def test_change_free_pair_yields_no_region(sift_pipe, scene, seed):
    """Camera motion, a lighting change (gain, offset, gradient) and noise are not anomalies."""
    p = make_pair("none", scene=scene, seed=seed, size=SIZE, lighting=1.5, noise=4.0)
    r = sift_pipe.compare(p.ref, p.query)
    assert r.status == "ok", r.reason
    assert r.regions == [] and not r.anomalous


@pytest.mark.parametrize("scene,seed", [("astronaut", 0), ("chelsea", 3)])
def test_removed_object_reported_missing(sift_pipe, scene, seed):
    p = make_pair("removed", scene=scene, seed=seed, size=SIZE)
    r = sift_pipe.compare(p.ref, p.query)
    assert r.status == "ok", r.reason
    iou, kind = _best(r, p.boxes()[0])
    assert iou >= 0.5 and kind == "missing", r.regions


def _paired(report: Report, boxes) -> int:
    """How many of ``boxes`` pair one-to-one with a region at IoU ≥ 0.3 (the evaluation's rule)."""
    from scipy.optimize import linear_sum_assignment

    if not report.regions:
        return 0
    m = np.array([[box_iou(r.bbox, b) for r in report.regions] for b in boxes])
    rows, cols = linear_sum_assignment(-m)
    return int((m[rows, cols] >= 0.3).sum())


@pytest.mark.parametrize("scene,seed", [("astronaut", 0), ("chelsea", 1), ("procedural", 2)])
def test_replaced_object_yields_two_regions(sift_pipe, scene, seed):
    """A new object standing half on the place of a removed one merges with it into one changed area;
    the nested pass still reports both, each with its own box (one region would pair with one only)."""
    p = make_pair("replaced", scene=scene, seed=seed)  # 640×480: the nested blobs need a few keypoints
    assert p.kinds == ["added", "removed"]
    r = sift_pipe.compare(p.ref, p.query)
    assert r.status == "ok", r.reason
    assert _paired(r, p.boxes()) == 2, (r.regions, p.boxes())
    flat = Pipeline("default", conf={"photometric": {"nested": False}}, backend=sift_pipe.backend)
    assert _paired(flat.compare(p.ref, p.query), p.boxes()) <= 1


def test_paper_preset_runs_the_papers_steps():
    pipe = Pipeline("paper", backend="sift")
    assert pipe.conf["overlap"] == "bbox" and pipe.conf["margin"] == 1 and pipe.conf["min_pts"] == 5
    assert pipe.conf["missing"] is False and pipe.conf["photometric"]["enabled"] is False
    # no Mask R-CNN weights named: no segmenter (clusters only), and the stand-ins are named
    assert pipe.conf["segmenter"] is None and pipe.segmenter is None
    assert pipe.components.startswith("sift standing in for SuperPoint + SuperGlue")
    assert "no segmenter, DBSCAN clusters only, standing in for Mask R-CNN" in pipe.components
    p = make_pair("added", scene="astronaut", seed=0, size=SIZE)
    r, trace = pipe.compare_traced(p.ref, p.query)
    assert r.status == "ok" and r.n_inliers == r.n_matches  # bbox overlap keeps every match
    assert {(x.kind, x.source) for x in r.regions} <= {("added", "cluster")} and trace.eps is not None
    # uncalibrated: eps is the reference frame's k-distance knee, not the query's unmatched points'
    from detector.calibrate import dbscan_eps

    assert trace.eps == pytest.approx(dbscan_eps(pipe.extract(p.ref).keypoints, k=5))
    # a calibrated eps is used as given, for every frame
    fixed = Pipeline("paper", backend=pipe.backend, conf={"eps": 4.5})
    assert fixed.compare_traced(p.ref, p.query)[1].eps == 4.5 and "eps 4.50 px" in fixed.components
    # the superpixel stand-in is still available by name, with the instance rule applied to its segments
    seg = Pipeline("paper", backend=pipe.backend, conf={"segmenter": "regions"})
    r, trace = seg.compare_traced(p.ref, p.query)
    assert trace.labels is not None and trace.selected
    assert {(x.kind, x.source) for x in r.regions} <= {("added", "segment"), ("added", "cluster")}
    assert max(box_iou(x.bbox, p.boxes()[0]) for x in r.regions) > 0.1
    assert "regions segments standing in for Mask R-CNN instances" in seg.components


def test_different_resolution_is_rescaled(sift_pipe):
    p = make_pair("added", scene="astronaut", seed=0, size=(640, 480))
    query = cv2.resize(p.query, SIZE, interpolation=cv2.INTER_AREA)
    r = sift_pipe.compare(p.ref, query)  # reference from a 640×480 camera, query from a 320×240 one
    assert r.status == "ok" and r.image_size == SIZE
    gt = tuple(v // 2 for v in p.boxes()[0])
    assert _best(r, gt)[0] >= 0.5
    # reference features cached at the reference's own size are rescaled too
    r2 = sift_pipe.compare(p.ref, query, ref_feats=sift_pipe.extract(p.ref))
    assert r2.status == "ok" and _best(r2, gt)[0] >= 0.5
    wide = cv2.resize(p.ref, (640, 240))
    r3 = sift_pipe.compare(wide, query)
    assert r3.status == "cannot_compare" and "aspect ratio" in r3.reason


def test_shared_backend_and_cached_features(sift_pipe):
    other = Pipeline("paper", backend=sift_pipe.backend)
    assert other.backend is sift_pipe.backend
    p = make_pair("added", scene="coffee", seed=1, size=SIZE)
    fr, fq = sift_pipe.extract(p.ref), sift_pipe.extract(p.query)
    a = sift_pipe.compare(p.ref, p.query, ref_feats=fr, query_feats=fq)
    b = sift_pipe.compare(p.ref, p.query)
    assert [x.bbox for x in a.regions] == [x.bbox for x in b.regions]
    strict = sift_pipe.compare(p.ref, p.query, ref_feats=fr, query_feats=fq, delta=0.5)
    assert strict.delta == 0.5 and strict.n_matches < a.n_matches


# --- inputs the pipeline cannot compare ------------------------------------------------------------


def test_unreadable_and_truncated_files(sift_pipe, tmp_path):
    p = make_pair("none", seed=0, size=SIZE)
    good = tmp_path / "ref.png"
    cv2.imwrite(str(good), p.ref)
    truncated = tmp_path / "trunc.png"
    truncated.write_bytes(good.read_bytes()[:200])
    garbage = tmp_path / "garbage.jpg"
    garbage.write_bytes(b"\x00not an image" * 10)
    for bad, why in ((tmp_path / "missing.png", "no such image file"), (truncated, "not a readable image"),
                     (garbage, "not a readable image")):
        r = sift_pipe.compare(good, bad)
        assert r.status == "cannot_compare" and why in r.reason and bad.name in r.reason
    assert sift_pipe.compare(good, good).status == "ok"  # paths work


def test_zero_size_and_wrong_images(sift_pipe):
    p = make_pair("none", seed=0, size=SIZE)
    for bad in (np.zeros((0, 0, 3), np.uint8), np.zeros((240, 320, 3), np.float32), "not an image",
                np.zeros((4, 4), np.uint8), None):
        r = sift_pipe.compare(p.ref, bad)
        assert r.status == "cannot_compare" and r.reason.startswith("unusable image"), (bad, r.reason)


def test_blank_frame_cannot_compare(sift_pipe):
    p = make_pair("none", seed=0, size=SIZE)
    for blank in (np.zeros((240, 320, 3), np.uint8), np.full((240, 320, 3), 200, np.uint8)):
        r = sift_pipe.compare(p.ref, blank)
        assert r.status == "cannot_compare" and "too few keypoints in the query" in r.reason
        assert r.regions == [] and not r.anomalous


def test_too_few_matches_cannot_compare(sift_pipe):
    a = make_pair("none", scene="astronaut", seed=0, size=SIZE).ref
    b = make_pair("none", scene="procedural", seed=9, size=SIZE).ref  # a different place
    r = sift_pipe.compare(a, b)
    assert r.status == "cannot_compare"
    assert "too few matches" in r.reason or "too few geometrically consistent" in r.reason


def test_bad_config_values():
    with pytest.raises(ConfigError, match="unknown preset 'fast'.*valid: paper, default"):
        Pipeline("fast", backend="sift")
    with pytest.raises(ConfigError, match="unknown setting 'marginn'"):
        Pipeline(conf={"marginn": 2}, backend="sift")
    for conf, key in (({"overlap": "hull"}, "overlap"), ({"delta": 1.5}, "delta"), ({"min_pts": 0}, "min_pts"),
                      ({"photometric": {"window": 4}}, "window"), ({"eps": -3}, "eps"),
                      ({"photometric": {"neck": -1}}, "neck"), ({"photometric": {"neck_solid": 1.5}}, "neck_solid")):
        with pytest.raises(ConfigError, match=key):
            Pipeline(conf=conf, backend="sift")
    with pytest.raises(ConfigError, match="unknown backend"):
        Pipeline(backend="surf")
    with pytest.raises(ConfigError, match="unknown segmenter"):
        Pipeline(conf={"segmenter": "sam"}, backend="sift")
    assert set(PRESETS) == {"paper", "default", "homography"}


# --- the stages on their own ------------------------------------------------------------------------


def test_overlap_methods(sift_pipe):
    from detector.overlap import bbox_overlap, geometric_overlap

    p = make_pair("added", scene="astronaut", seed=0, size=SIZE)
    b = sift_pipe.backend
    fr, fq = b.extract(p.ref), b.extract(p.query)
    m = b.match(fr, fq).above(0.2)
    box = bbox_overlap(fq, m)
    assert len(box.matches) == len(m) and len(box.polygon) == 4 and box.homography is None
    m0 = b.match(fr, fq)  # every mutual candidate, wrong ones included
    geo = geometric_overlap(fr, fq, m0)
    assert 0.5 * len(m) < len(geo.matches) < len(m0), "RANSAC drops the matches that disagree with H"
    np.testing.assert_allclose(geo.homography / geo.homography[2, 2], p.homography, atol=0.05, rtol=0.05)
    # the overlap is the reference border warped into the query, clipped to the image
    corners = cv2.perspectiveTransform(np.array([[[0, 0]], [[320, 0]], [[320, 240]], [[0, 240]]], np.float64),
                                       p.homography).reshape(-1, 2)
    expected = np.zeros((240, 320), np.uint8)
    cv2.fillPoly(expected, [np.round(corners).astype(np.int32)], 1)
    inter = (geo.mask & expected.astype(bool)).sum() / (geo.mask | expected.astype(bool)).sum()
    assert inter > 0.97
    fund = geometric_overlap(fr, fq, m, model="fundamental")
    assert fund.homography is None and len(fund.polygon) >= 3 and fund.area > 0.3 * 320 * 240
    assert geometric_overlap(fr, fq, m.subset(np.arange(3))).area == 0  # too few to fit anything


def test_region_segmenter_inside_roi():
    from detector.segment import Instance, RegionSegmenter, Segmenter, get_segmenter

    seg = get_segmenter("regions")
    assert isinstance(seg, RegionSegmenter) and isinstance(seg, Segmenter)
    img = make_pair("none", scene="coffee", seed=0, size=SIZE).ref
    inst = seg.segment(img, (40, 30, 200, 150))
    assert inst and all(isinstance(i, Instance) and i.mask.shape == (240, 320) for i in inst)
    assert all(not i.mask[:30].any() and not i.mask[:, 200:].any() for i in inst)
    with pytest.raises(ConfigError, match="method"):
        RegionSegmenter({"method": "kmeans"})


def _two_discs(seed: int, gap: int, r: int = 44) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int, int, int]]]:
    """A change-free planar pair whose query gets two new round objects side by side, ``gap`` px apart."""
    from detector.synth import photo

    p = make_pair("none", scene="astronaut", seed=seed, size=(640, 480))
    query = p.query.copy()
    boxes = []
    for name, cx in (("coffee", 250), ("rocket", 250 + 2 * r + gap)):
        src = cv2.resize(photo(name), (2 * r, 2 * r), interpolation=cv2.INTER_AREA)
        disc = np.zeros((2 * r, 2 * r), np.uint8)
        cv2.circle(disc, (r, r), r - 1, 1, -1)
        y0, x0 = 240 - r, cx - r
        roi = query[y0:y0 + 2 * r, x0:x0 + 2 * r]
        roi[disc > 0] = src[disc > 0]
        boxes.append((x0, y0, x0 + 2 * r, y0 + 2 * r))
    return p.ref, query, boxes


@pytest.mark.parametrize("seed,gap", [(1, 4), (2, 10)])
def test_two_objects_side_by_side_are_two_regions(sift_pipe, seed, gap):
    """Two new objects a few px apart merge into one changed component (the change map's window and the
    closing bridge the gap); split at the neck between them, each gets its own box. Without the split
    (``neck`` 0) one box covers both and pairs with neither at IoU ≥ 0.5."""
    ref, query, boxes = _two_discs(seed, gap)
    r = sift_pipe.compare(ref, query)
    assert r.status == "ok", r.reason
    for b in boxes:
        assert max((box_iou(x.bbox, b) for x in r.regions if x.kind == "added"), default=0.0) >= 0.5, r.regions
    merged = Pipeline("default", conf={"photometric": {"neck": 0.0}}, backend=sift_pipe.backend).compare(ref, query)
    assert max((box_iou(x.bbox, b) for x in merged.regions for b in boxes), default=0.0) < 0.5, merged.regions

