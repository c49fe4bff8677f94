"""The default method's stages on their own: static matches at any depth, region proposals at two levels,
one region per object, the two-way "is it anywhere nearby" test and the configuration checks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from detector.features import Features, Matches
from detector.pipeline import Pipeline
from detector.regions import (
    DEFAULT_CONF,
    Proposal,
    best_ncc,
    body,
    context_share,
    grow,
    h_maxima,
    parallax_ratio,
    propose,
    split_at_necks,
    suppress,
    unseen,
    verify,
    verify_and_grow,
)
from detector.registration import DenseMap, register, static_matches
from fleet.conf import ConfigError


def _feats(pts: np.ndarray, size=(640, 480)) -> Features:
    n = len(pts)
    return Features(pts.astype(np.float32), np.ones(n, np.float32), np.zeros((n, 4), np.float32), size, "sift")


def _two_planes(n=120, seed=0):
    """A camera moved sideways in front of a wall (depth 4 m) and a table (depth 1.5 m): the wall's
    points shift by 50 px, the table's by 133 px — one homography cannot hold both."""
    rng = np.random.default_rng(seed)
    f, b = 500.0, 0.4
    wall = np.c_[rng.uniform(0, 640, n), rng.uniform(0, 240, n)]
    table = np.c_[rng.uniform(150, 640, n // 2), rng.uniform(300, 480, n // 2)]
    ref = np.r_[wall, table]
    query = np.r_[wall - [f * b / 4.0, 0], table - [f * b / 1.5, 0]]
    return ref, query, n


def test_points_at_another_depth_are_static_matches_and_outliers_are_not():
    ref, query, n = _two_planes()
    rng = np.random.default_rng(1)
    bad_q = rng.uniform(0, 640, (20, 2)) * [1, 0.75]
    rf, qf = _feats(np.r_[ref, ref[:20]]), _feats(np.r_[query, bad_q])
    m = len(ref) + 20
    all_m = Matches(np.arange(m), np.arange(m), np.ones(m, np.float32))
    hmat, _ = cv2.findHomography(ref[:n], query[:n])  # the wall's plane
    static, fmat, on_plane = static_matches(rf, qf, all_m, all_m.subset(np.arange(m) < len(ref)), hmat, 3.0)
    kept = set(static.query.tolist())
    assert fmat is not None
    assert all(i in kept for i in range(len(ref))), "a point on the table is evidence of nothing"
    assert sum(i in kept for i in range(len(ref), m)) <= 2, "random matches are not the static scene"
    on_wall = static.query[on_plane]
    assert set(range(n)) <= set(on_wall.tolist()) and not set(range(n, len(ref))) & set(on_wall.tolist())


def test_register_without_a_dense_map_keeps_the_homography():
    ref, query, n = _two_planes()
    rf, qf = _feats(ref), _feats(query)
    all_m = Matches(np.arange(len(ref)), np.arange(len(ref)), np.ones(len(ref), np.float32))
    hmat, _ = cv2.findHomography(ref[:n], query[:n])
    reg = register(rf, qf, all_m, hmat, None, None)
    assert reg.cell_evidence is None and not reg.cell_offsets.any()
    m = reg.mapping(0.5, (640, 480))
    assert m.shape == (240, 320, 2)
    # the mapping is H⁻¹ at working scale: the query pixel (100, 100) comes from the wall 50 px to its left
    x, y = m[50, 50]
    assert abs((x + 0.5) * 2 - 0.5 - (100.5 + 50 - 0.5)) < 1.5 and abs((y + 0.5) * 2 - 0.5 - 100.5 + 0.5) < 1.5


def test_descriptor_evidence_is_high_only_where_the_reference_differs_and_computed_only_where_read():
    """The learned cue per cell: 0 where the reference's descriptor at the registered position is the
    query's, high on a block of foreign cells, 0 outside the reference; each cell computed when first read,
    and its value the same whichever cells were read before (the verdicts must not depend on it)."""
    rng = np.random.default_rng(3)
    q = rng.standard_normal((16, 60, 80)).astype(np.float32)
    q /= np.linalg.norm(q, axis=0, keepdims=True)
    r = q.copy()
    r[:, 20:26, 30:38] = np.roll(q[:, 20:26, 30:38], 3, axis=0)  # a new object: other descriptors there
    pts = np.array([[100.0, 100.0], [500, 100], [100, 400], [500, 400]])
    hmat = np.array([[1, 0, -64.0], [0, 1, 0], [0, 0, 1]])  # the query sees 64 px (8 cells) left of the reference
    # the reference's map, moved so that cell (j, i) of the query registers onto cell (j, i + 8) of it
    r = np.concatenate([r[:, :, :8] * 0, r[:, :, :-8]], axis=2)
    rf, qf = _feats(pts + [64, 0]), _feats(pts)
    none = Matches(np.zeros(0, int), np.zeros(0, int), np.zeros(0, np.float32))
    args = (rf, qf, none, hmat, DenseMap(q, (640, 480)), DenseMap(r, (640, 480)))
    lazy, full = register(*args), np.asarray(register(*args).cell_evidence)
    block = lazy.cell_evidence[18:28, 70:80]
    assert np.array_equal(block, full[18:28, 70:80])
    assert np.array_equal(np.asarray(lazy.cell_evidence), full)
    foreign = np.zeros(full.shape, bool)
    foreign[20:26, 30:38] = True  # the foreign block (query cells)
    assert full[foreign].min() > 0.3
    assert np.abs(full[~foreign & register(*args).cell_valid]).max() < 1e-5
    outside = ~lazy.cell_valid
    assert outside.any() and not full[outside].any()


def _blob(shape, cx, cy, r, v):
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    return v * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r * r))


def test_two_objects_joined_by_background_change_are_two_proposals():
    shape = (240, 320)
    yy, xx = np.mgrid[0:240, 0:320]
    change = np.maximum(_blob(shape, 100, 120, 12, 0.95), _blob(shape, 160, 120, 12, 0.95))
    change = np.maximum(change, np.where((np.abs(yy - 120) < 4) & (xx > 100) & (xx < 160), 0.5, 0))  # a ridge
    props = propose(change.astype(np.float32), np.ones(shape, bool), dict(DEFAULT_CONF), 0.5)
    assert len(props) == 2
    centres = sorted((p.box[0] + p.box[2]) / 2 for p in props)
    assert abs(centres[0] - 100) < 15 and abs(centres[1] - 160) < 15


def test_split_at_necks_separates_compact_parts_only():
    def disc(m: np.ndarray, c: tuple[int, int], r: int) -> np.ndarray:
        cv2.circle(m, c, r, 1, -1)
        return m

    pair = disc(disc(np.zeros((80, 140), np.uint8), (40, 40), 24), (96, 40), 24)
    pair[37:44, 60:80] = 1  # a bridge 7 px wide between two discs of radius 24
    parts = split_at_necks(pair > 0, 0.6, solid=0.85)
    assert len(parts) == 2 and sorted(int(q[40, 40]) + 2 * int(q[40, 96]) for q in parts) == [1, 2]
    assert sum(int(q.sum()) for q in parts) == int(pair.sum())  # every pixel in exactly one part
    assert len(split_at_necks(pair > 0, 0.0)) == 1  # off
    assert len(split_at_necks(pair > 0, 0.1)) == 1  # the neck (half-width ~3.5) is wider than 0.1 × 24
    one = disc(np.zeros((80, 140), np.uint8), (60, 40), 30)
    box = np.zeros((80, 140), np.uint8)
    box[10:70, 10:130] = 1
    ell = np.zeros((80, 140), np.uint8)
    ell[5:75, 5:30] = 1
    ell[50:75, 5:130] = 1
    for m in (one, box, ell):
        assert len(split_at_necks(m > 0, 0.6, solid=0.85)) == 1
    ragged = disc(np.zeros((80, 140), np.uint8), (40, 40), 24)
    ragged[37:44, 60:80] = 1
    ragged[32:49, 72:121] = 1  # the other part a plus sign, not a compact object: no split
    ragged[16:65, 88:105] = 1
    assert len(split_at_necks(ragged > 0, 0.6)) == 2 and len(split_at_necks(ragged > 0, 0.6, solid=0.85)) == 1


def test_objects_side_by_side_whose_change_saturates_are_two_proposals():
    """Two objects touching: their change is one plateau at 1 (one h-maximum, one basin); split at the neck
    between them, each is its own proposal. ``neck`` 0 gives the one basin over both."""
    shape = (240, 320)
    change = np.zeros(shape, np.float32)
    cv2.circle(change, (100, 120), 24, 1.0, -1)
    cv2.circle(change, (144, 120), 24, 1.0, -1)  # overlapping by 4 px: a neck ~19 px wide
    props = propose(change, np.ones(shape, bool), dict(DEFAULT_CONF), 0.5)
    assert sorted(round((p.box[0] + p.box[2]) / 2) for p in props) == [pytest.approx(100, abs=6),
                                                                          pytest.approx(144, abs=6)]
    merged = propose(change, np.ones(shape, bool), {**DEFAULT_CONF, "neck": 0.0}, 0.5)
    assert len(merged) == 1 and merged[0].box[2] - merged[0].box[0] > 90


def test_a_regions_body_leaves_out_thin_spill_along_an_edge():
    """A proposal that floods an object and a 3-px strip of change running off along an edge: its body (the
    box it is reported with) is the object's; a compact region keeps its own box."""
    obj = np.zeros((120, 200), np.uint8)
    cv2.circle(obj, (60, 60), 20, 1, -1)
    spill = obj.copy()
    spill[58:61, 60:190] = 1  # the strip, 3 px wide, 110 px long
    ys, xs = np.nonzero(body(spill > 0, 0.3))
    assert np.allclose((xs.min(), xs.max(), ys.min(), ys.max()), (40, 80, 40, 80), atol=2)  # not to x = 189
    kept = body(obj > 0, 0.3)  # opening a disc by a smaller disc keeps it, up to a few outline pixels
    assert kept.sum() >= 0.99 * obj.sum() and not (kept & ~(obj > 0)).any()
    assert np.array_equal(body(spill > 0, 0.0), spill > 0)


def test_a_change_whose_surroundings_the_reference_does_not_see_is_not_reported():
    """Content the reference never saw (beyond its view, behind a foreground edge) looks like an added
    object to every other cue; the reference's own keypoints around it, unmatched, tell it apart."""
    rng = np.random.default_rng(3)
    r_kp = rng.uniform(0, 640, (600, 2)).astype(np.float32) * [1, 0.75]
    box = (300.0, 200.0, 360.0, 260.0)
    x, y = r_kp[:, 0], r_kp[:, 1]
    around = (x > 240) & (x < 420) & (y > 140) & (y < 320)
    seen = np.ones(len(r_kp), bool)
    unseen = ~around
    assert context_share(r_kp, seen, box) == 1.0 and context_share(r_kp, unseen, box) == 0.0
    assert context_share(r_kp[:0], seen[:0], box) == 0.0  # no reference keypoint there: nothing says it was seen

    scale = 0.5
    q = np.full((240, 320), 100, np.float32)
    q[100:130, 150:180] = rng.uniform(0, 255, (30, 30))  # a textured new object on a flat surface
    r = np.full((240, 320), 100, np.float32)
    q_kp = np.c_[rng.uniform(302, 358, 30), rng.uniform(202, 258, 30)].astype(np.float32)
    mask = np.zeros((240, 320), bool)
    mask[100:130, 150:180] = True

    def one(r_matched):
        p = Proposal(mask, (150, 100, 180, 130), 0.9)
        verify([p], dict(DEFAULT_CONF), scale, q, r, q_kp, np.zeros(30, bool), r_kp, r_matched, None, (1, 1))
        return p

    assert one(seen).why == ""
    assert "surroundings not seen" in one(unseen).why


def test_surroundings_without_repeatable_keypoints_are_seen_when_the_change_map_says_they_did_not_change():
    """A dark floor or a plain table top under another exposure: the reference's keypoints around a new
    object find no counterpart whatever the scene did. Where the registered images agree around the box
    (its ring is unchanged), the surroundings are seen; where the ring changed too, they are not."""
    rng = np.random.default_rng(4)
    scale = 0.5
    q = np.full((240, 320), 100, np.float32)
    q[100:130, 150:180] = rng.uniform(0, 255, (30, 30))  # a textured new object on a flat surface
    r = np.full((240, 320), 100, np.float32)
    q_kp = np.c_[rng.uniform(302, 358, 30), rng.uniform(202, 258, 30)].astype(np.float32)
    r_kp = rng.uniform(0, 640, (600, 2)).astype(np.float32) * [1, 0.75]
    unseen = np.zeros(len(r_kp), bool)  # none of the reference's keypoints is matched
    mask = np.zeros((240, 320), bool)
    mask[100:130, 150:180] = True
    quiet = np.where(mask, 0.9, 0.05).astype(np.float32)  # only the object changed
    noisy = np.where(mask, 0.9, 0.6).astype(np.float32)  # everything around it changed too
    valid = np.ones((240, 320), bool)

    def one(change, conf=DEFAULT_CONF):
        p = Proposal(mask, (150, 100, 180, 130), 0.9)
        verify([p], dict(conf), scale, q, r, q_kp, np.zeros(30, bool), r_kp, unseen, None, (1, 1), None,
               (change, valid))
        return p

    assert one(quiet).why == "" and one(quiet).ring_changed == 0.0
    assert "surroundings not seen" in one(noisy).why
    assert "surroundings not seen" in one(quiet, dict(DEFAULT_CONF, max_ring_change=0)).why  # keypoints only
    valid[:] = False  # outside the overlap: nothing says the surroundings were seen
    assert "surroundings not seen" in one(quiet).why


def test_a_strip_that_parallax_could_reveal_is_not_reported_and_an_object_beside_it_is():
    """When the camera moves, background behind a nearer surface is revealed over a strip as wide as the
    difference in parallax between the two depths: new to the query by every other cue. A box no wider than
    the spread of parallax around it is such a strip; a new object larger than it is still reported."""
    rng = np.random.default_rng(7)
    scale = 0.5
    # static matches: a foreground post (x < 300) shifted 60 px against the wall behind it, which follows H
    pts = np.c_[rng.uniform(0, 640, 400), rng.uniform(0, 480, 400)].astype(np.float32)
    offsets = np.zeros_like(pts)
    offsets[pts[:, 0] < 300, 0] = 60.0
    flat = np.zeros_like(pts) + [3.0, 0.0]  # the same scene without a depth edge: one depth, H holds

    strip, obj = (300.0, 200.0, 340.0, 280.0), (300.0, 160.0, 480.0, 320.0)  # 40 px vs 180 px wide
    assert parallax_ratio(pts, offsets, strip) > 1.0 > parallax_ratio(pts, offsets, obj)
    assert parallax_ratio(pts, flat, strip) == 0.0
    assert parallax_ratio(pts[:3], offsets[:3], strip) == 0.0  # nothing says a depth edge is near

    q = np.full((240, 320), 100, np.float32)
    q[60:180, 140:260] = rng.uniform(0, 255, (120, 120))  # content the reference does not have
    r = np.full((240, 320), 100, np.float32)
    r_kp = rng.uniform(0, 640, (600, 2)).astype(np.float32) * [1, 0.75]

    def one(box, off, conf=DEFAULT_CONF):
        x0, y0, x1, y1 = box
        q_kp = np.c_[rng.uniform(x0 + 2, x1 - 2, 40), rng.uniform(y0 + 2, y1 - 2, 40)].astype(np.float32)
        mask = np.zeros((240, 320), bool)
        sb = tuple(int(v * scale) for v in box)
        mask[sb[1]:sb[3], sb[0]:sb[2]] = True
        p = Proposal(mask, sb, 0.9)
        verify([p], dict(conf), scale, q, r, q_kp, np.zeros(40, bool), r_kp, np.ones(len(r_kp), bool),
               None, (1, 1), (pts, off))
        return p

    revealed = one(strip, offsets)
    assert "revealed by parallax" in revealed.why and revealed.parallax > 1.0
    assert one(strip, flat).why == ""  # the same strip with no depth edge nearby is a change
    assert one(obj, offsets).why == ""  # an object wider than the parallax around it is a change
    assert one(strip, offsets, dict(DEFAULT_CONF, max_parallax=0)).why == ""  # 0: the test is off


def test_a_verified_basin_grows_over_its_objects_other_fragments():
    """A printed box changes unevenly: its change map has four peaks, so four basins, only one of them
    verified. It grows over the touching ones on which the keypoint rule holds (not over one where it fails,
    nor over a basin elsewhere), and the grown region replaces it; two verified basins stay two, fragments
    none of which passed make nothing, and basins joined only by a neck do not grow into one."""
    shape = (120, 200)
    c = dict(DEFAULT_CONF)

    def basin(mask: np.ndarray, why: str = "", unmatched: int = 20, matched: int = 0,
              change: float = 0.8) -> Proposal:
        ys, xs = np.nonzero(mask)
        return Proposal(mask, (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1), change,
                        n_unmatched=unmatched, n_matched=matched, why=why)

    def rect(x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        m = np.zeros(shape, bool)
        m[y0:y1, x0:x1] = True
        return m

    quads = [basin(rect(40, 30, 60, 50)), basin(rect(60, 30, 80, 50), "mean change 0.60", change=0.6),
             basin(rect(40, 50, 60, 70), "found nearby in the other image"),
             basin(rect(60, 50, 80, 70), "descriptor evidence 0.40")]
    beside = basin(rect(80, 30, 100, 50), "keypoints: 3 unmatched, 5 matched", unmatched=3, matched=5)
    far = basin(rect(150, 90, 170, 110), "mean change 0.60")
    grown = grow(quads + [beside, far], c)
    assert len(grown) == 1 and grown[0].box == (40, 30, 80, 70) and grown[0].members == 4
    assert grown[0].change == pytest.approx((3 * 0.8 + 0.6) / 4)  # the mean change over the grown mask
    assert [(k.box, k.members) for k in suppress(quads + grown, 0.3)] == [((40, 30, 80, 70), 4)]
    # verified as the pipeline does it, on the hard tests only (votes 0): its mean change, diluted below
    # min_change by a less-changed fragment, does not refuse it; all cues would
    rng = np.random.default_rng(2)
    q, r = rng.uniform(0, 255, shape).astype(np.float32), np.full(shape, 100, np.float32)
    q_kp = np.c_[rng.uniform(82, 158, 40), rng.uniform(62, 138, 40)].astype(np.float32)  # full px, in its box
    r_kp = np.c_[rng.uniform(0, 400, 600), rng.uniform(0, 240, 600)].astype(np.float32)
    r_kp = r_kp[~((r_kp[:, 0] > 80) & (r_kp[:, 0] < 160) & (r_kp[:, 1] > 60) & (r_kp[:, 1] < 140))]
    g = grown[0]
    g.change = 0.65
    keys = (0.5, q, r, q_kp, np.zeros(40, bool), r_kp, np.ones(len(r_kp), bool), None, (1, 1))
    assert verify([g], {**c, "votes": 0}, *keys)[0].why == ""
    assert verify([g], c, *keys)[0].why == "mean change 0.65"
    # the kind is the seed's: here the two-way NCC over the grown box says "added" (the query textured, the
    # reference flat), but a grown region keeps what its seed was found to be; a basin of its own does not
    assert g.kind == "added"
    removed = quads[0]
    removed.kind = "missing"
    g = grow(quads + [beside, far], c)[0]
    assert g.kind == "missing" and verify([g], {**c, "votes": 0}, *keys)[0].kind == "missing"
    alone = Proposal(g.mask, g.box, 0.8, kind="missing")
    assert verify([alone], c, *keys)[0].kind == "added"
    assert grow([basin(rect(40, 30, 60, 50)), basin(rect(60, 30, 80, 50))], c) == []  # two objects
    assert grow([basin(rect(40, 30, 60, 50), "a"), basin(rect(60, 30, 80, 50), "b")], c) == []
    left, right = np.zeros(shape, np.uint8), np.zeros(shape, np.uint8)
    cv2.circle(left, (50, 60), 24, 1, -1)
    cv2.circle(right, (106, 60), 24, 1, -1)
    bridge = rect(70, 57, 86, 64) & ~(left > 0) & ~(right > 0)  # a 7-px neck between two discs
    assert grow([basin(left > 0), basin(bridge, "mean change 0.60"), basin(right > 0, "descriptor 0.40")], c) == []


def test_a_printed_objects_fragments_are_verified_into_one_region_as_the_pipeline_does_it():
    """Four touching basins of one new object, all with unmatched keypoints and no counterpart in the
    reference; one changed strongly, three less (mean change below ``min_change``). ``verify_and_grow`` (the
    pipeline's call) verifies the one and grows it over the three; the grown region (mean change 0.65) passes
    on the hard tests and replaces it. With ``grow`` 0 only the strongly changed piece is reported."""
    shape = (120, 200)
    rng = np.random.default_rng(4)
    q, r = rng.uniform(0, 255, shape).astype(np.float32), np.full(shape, 100, np.float32)

    def pieces() -> list[Proposal]:
        out = []
        for (x0, y0), change in zip(((40, 30), (60, 30), (40, 50), (60, 50)), (0.8, 0.6, 0.6, 0.6), strict=True):
            m = np.zeros(shape, bool)
            m[y0:y0 + 20, x0:x0 + 20] = True
            out.append(Proposal(m, (x0, y0, x0 + 20, y0 + 20), change))
        return out

    # 15 unmatched query keypoints in each piece (full px = working px / 0.5); the reference's around it matched
    q_kp = np.concatenate([np.c_[rng.uniform(2 * x0 + 2, 2 * x0 + 38, 15), rng.uniform(2 * y0 + 2, 2 * y0 + 38, 15)]
                           for x0, y0 in ((40, 30), (60, 30), (40, 50), (60, 50))]).astype(np.float32)
    r_kp = np.c_[rng.uniform(0, 400, 600), rng.uniform(0, 240, 600)].astype(np.float32)
    r_kp = r_kp[~((r_kp[:, 0] > 80) & (r_kp[:, 0] < 160) & (r_kp[:, 1] > 60) & (r_kp[:, 1] < 140))]
    args = (0.5, q, r, q_kp, np.zeros(len(q_kp), bool), r_kp, np.ones(len(r_kp), bool), None, (1, 1))
    c = dict(DEFAULT_CONF)
    kept = suppress(verify_and_grow(pieces(), c, *args), 0.3)
    assert [(k.box, k.members, round(k.change, 2)) for k in kept] == [((40, 30, 80, 70), 4, 0.65)]
    kept = suppress(verify_and_grow(pieces(), {**c, "grow": 0}, *args), 0.3)
    assert [(k.box, k.members) for k in kept] == [((40, 30, 60, 50), 1)]


def _new_object_scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Working-scale (0.5) grey query with content the flat reference lacks, a proposal mask over
    [60:180, 60:200] (box (60, 60, 200, 180)), and 800 reference keypoints over the full-resolution frame."""
    q = rng.uniform(0, 255, (240, 320)).astype(np.float32)  # content with no counterpart in the reference
    r = np.full((240, 320), 100, np.float32)
    mask = np.zeros((240, 320), bool)
    mask[60:180, 60:200] = True
    r_kp = rng.uniform(0, 640, (800, 2)).astype(np.float32) * [1, 0.75]
    return q, r, mask, r_kp


def test_the_keypoint_rule_scales_with_the_box():
    """A new object hides what the reference saw behind it: few static matches in its box, whatever its
    size. A big box over parallax the registration missed holds many and passes any fixed margin; the
    ratio refuses it."""
    rng = np.random.default_rng(5)
    scale = 0.5
    q, r, mask, r_kp = _new_object_scene(rng)
    r_matched = np.ones(len(r_kp), bool)  # surroundings seen: only the keypoint rule decides

    def one(n_unmatched, n_matched):
        q_kp = np.c_[rng.uniform(122, 398, n_unmatched + n_matched),
                     rng.uniform(122, 358, n_unmatched + n_matched)].astype(np.float32)
        q_matched = np.arange(len(q_kp)) >= n_unmatched
        p = Proposal(mask, (60, 60, 200, 180), 0.9)
        verify([p], dict(DEFAULT_CONF), scale, q, r, q_kp, q_matched, r_kp, r_matched, None, (1, 1))
        return p

    assert one(60, 2).why == ""  # an object: its box's static matches are background at its outline
    large = one(117, 44)  # a TUM change-free pair's false region: margin 73, ratio 2.7
    assert large.n_unmatched - large.n_matched >= DEFAULT_CONF["margin"]
    assert large.why.startswith("keypoints: 117 unmatched, 44 matched")


def test_a_change_whose_surroundings_the_reference_did_not_see_is_kept_aside_as_unseen():
    """A proposal that holds every test but the context (the reference's keypoints around it found no
    counterpart) is not a region of this comparison, but ``unseen``: the confirmation asks the next reference.
    One that also fails another test is not, nor one that overlaps a kept region (``unseen``)."""
    rng = np.random.default_rng(6)
    scale = 0.5
    q, r, mask, r_kp = _new_object_scene(rng)
    in_box = (r_kp[:, 0] >= 120) & (r_kp[:, 0] < 400) & (r_kp[:, 1] >= 120) & (r_kp[:, 1] < 360)
    c = dict(DEFAULT_CONF)

    def one(n_unmatched: int = 60, change: float = 0.9, seen: bool = False) -> Proposal:
        q_kp = np.c_[rng.uniform(122, 398, n_unmatched), rng.uniform(122, 358, n_unmatched)].astype(np.float32)
        p = Proposal(mask, (60, 60, 200, 180), change)
        r_matched = in_box | seen  # around the box: the reference's keypoints find their counterparts or not
        verify([p], c, scale, q, r, q_kp, np.zeros(n_unmatched, bool), r_kp, r_matched, None, (1, 1))
        return p

    aside = one()
    assert aside.why.startswith("surroundings not seen by the reference") and aside.unseen
    assert one(seen=True).why == "" and not one(seen=True).unseen  # seen: a region of this comparison
    assert not one(n_unmatched=5).unseen  # the keypoint rule fails too
    faint = one(change=0.5)
    assert "mean change 0.50" in faint.why and not faint.unseen  # a soft cue fails too
    kept = Proposal(mask, (50, 50, 190, 170), 0.9)
    elsewhere = Proposal(mask, (250, 10, 300, 50), 0.8, unseen=True)
    assert unseen([aside, elsewhere, faint], [kept], 0.3) == [elsewhere]
    assert unseen([aside, elsewhere], [], 0.3) == [aside, elsewhere]


def test_h_maxima_is_skimages_bit_for_bit():
    """The proposals' seeds: the OpenCV reconstruction gives skimage's h-maxima exactly (plateaus, maxima at
    the border, nested peaks, a flat image, h above the range)."""
    from skimage.morphology import h_maxima as sk_h_maxima

    rng = np.random.default_rng(3)
    smooth = cv2.GaussianBlur(rng.random((120, 160)).astype(np.float32), (0, 0), 4)
    smooth = cv2.normalize(smooth, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    plateaus = np.zeros((60, 80), np.uint8)
    plateaus[5:15, 5:20], plateaus[0:10, 60:80], plateaus[30:50, 30:50], plateaus[38:42, 38:42] = 90, 200, 120, 160
    noisy = rng.integers(0, 256, (50, 70), dtype=np.uint8)
    for img in (smooth, plateaus, noisy, np.full((20, 20), 7, np.uint8)):
        for h in (1, 10, 26, 60, 255):
            assert np.array_equal(h_maxima(img, h), sk_h_maxima(img, h)), (img.shape, h)
    assert h_maxima(plateaus, 26).sum() > 0


def test_suppress_keeps_the_most_changed_of_overlapping_regions():
    shape = (100, 100)
    props = propose(_blob(shape, 50, 50, 8, 0.9).astype(np.float32), np.ones(shape, bool), dict(DEFAULT_CONF), 1.0)
    dup = [type(props[0])(props[0].mask, props[0].box, props[0].change - 0.1)]
    out = suppress(props + dup, 0.3)
    assert len(out) == 1 and out[0].change == props[0].change


def test_two_way_ncc_finds_moved_content_and_not_foreign_content():
    rng = np.random.default_rng(0)
    a = cv2.GaussianBlur(rng.uniform(0, 255, (120, 160)).astype(np.float32), (0, 0), 2)
    b = np.roll(a, 10, axis=1)  # the same texture, 10 px to the right
    box = (60, 40, 90, 70)
    assert best_ncc(a, b, box, 16) > 0.95
    c = b.copy()
    c[30:80, 50:100] = cv2.GaussianBlur(rng.uniform(0, 255, (50, 50)).astype(np.float32), (0, 0), 2)
    assert best_ncc(c, a, box, 16) < 0.6
    flat = np.full((120, 160), 128, np.float32)
    assert best_ncc(flat, flat + 1, box, 16) == 1.0


@pytest.mark.parametrize("conf,key", [({"registration": {"smooth": 4}}, "smooth"),
                                      ({"regions": {"max_ncc": -1}}, "max_ncc"),
                                      ({"regions": {"max_parallax": -1}}, "max_parallax"),
                                      ({"regions": {"max_ring_change": "x"}}, "max_ring_change"),
                                      ({"regions": {"nope": 1}}, "nope"),
                                      ({"regions": {"neck_solid": 2}}, "neck_solid"),
                                      ({"regions": {"trim": 1}}, "trim"),
                                      ({"regions": {"trim": -0.1}}, "trim"),
                                      ({"regions": {"grow": 2}}, "grow"),
                                      ({"method": "magic"}, "method")])
def test_bad_settings_are_refused_by_name(conf, key):
    with pytest.raises(ConfigError, match=key):
        Pipeline("default", conf, backend="sift")
