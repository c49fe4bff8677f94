"""The default preset on real parallax: a table in front of a wall, rendered by the simulator's z-buffered
renderer from two camera positions 10–30 cm apart sideways (the table, the floor and the wall move by
different amounts; no homography registers all three)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from agents.sim.render import Lighting, PreparedScene, render
from agents.sim.site import Box, rect_faces
from agents.sim.textures import TextureBank
from detector.metrics import box_iou
from fleet.geometry import CameraModel, Pose

CAMERA = CameraModel(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0)
OBJECT_ID = 9


def _scene(with_object: bool, bank: TextureBank) -> PreparedScene:
    rng = np.random.default_rng(3)
    faces = rect_faces(bank, (3.2, 2.5, 2.6), (0, -1, 0), (0, 0, -1), 5.0, 2.6, "brick", 1, 0)  # the wall
    faces += rect_faces(bank, (0.3, -2.5, 0.0), (0, 1, 0), (1, 0, 0), 5.0, 2.9, "carpet", 2, 0)  # the floor
    faces += Box((1.7, 0.0, 0.36), (0.7, 0.9, 0.72), "wood", top="laminate").faces(bank, 3, 0, rng)  # the table
    if with_object:
        faces += Box((1.6, 0.1, 0.81), (0.14, 0.14, 0.18), "photo:coffee").faces(bank, OBJECT_ID, 0, rng)
    return PreparedScene(faces, bank, Lighting(lights=(), ambient=1.0))


def _view(scene: PreparedScene, sideways: float) -> tuple[np.ndarray, np.ndarray]:
    """Image (BGR uint8) and object ids from a camera at 1.1 m looking along +x, tilted 20° down,
    moved ``sideways`` metres to its right."""
    # camera → map: optical x right (−y map), y down (−z map), z forward (+x map), then pitched down
    base = Rotation.from_matrix(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))
    rot = base * Rotation.from_euler("x", -20, degrees=True)
    pose = Pose((0.0, -sideways, 1.1), tuple(rot.as_quat()))
    r = render(scene, CAMERA, pose)
    return np.clip(r.image, 0, 255).astype(np.uint8), r.ids


@pytest.fixture(scope="module")
def pipeline():
    pytest.importorskip("kornia")
    from detector.features import WeightsError
    from detector.pipeline import Pipeline

    try:
        return Pipeline("default")
    except (WeightsError, ImportError) as e:  # the default backend's weights come with `make test`
        pytest.skip(f"default backend unavailable: {e}")


@pytest.fixture(scope="module")
def bank() -> TextureBank:
    return TextureBank(5)


@pytest.mark.parametrize("sideways", [0.1, 0.3])
def test_change_free_pair_with_parallax_yields_no_region(pipeline, bank, sideways):
    scene = _scene(False, bank)
    ref, _ = _view(scene, 0.0)
    query, _ = _view(scene, sideways)
    report = pipeline.compare(ref, query)
    assert report.status == "ok", report.reason
    assert report.regions == [], [r.bbox for r in report.regions]


@pytest.mark.parametrize("sideways", [0.1, 0.2, 0.3])
def test_new_object_on_a_table_is_found_and_depth_edges_are_not(pipeline, bank, sideways):
    ref, _ = _view(_scene(False, bank), 0.0)
    query, ids = _view(_scene(True, bank), sideways)
    ys, xs = np.nonzero(ids == OBJECT_ID)
    truth = np.array([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]], float)
    report = pipeline.compare(ref, query)
    assert report.status == "ok", report.reason
    boxes = np.array([r.bbox for r in report.regions], float).reshape(-1, 4)
    iou = box_iou(boxes, truth)[:, 0]
    assert len(boxes) and iou.max() >= 0.5, (boxes.tolist(), truth.tolist())
    assert report.regions[int(iou.argmax())].kind != "missing"
    # nothing else: a region away from the object lies on a depth edge (table against wall or floor)
    assert (iou > 0).all(), (boxes.tolist(), truth.tolist())


def test_the_calibrated_method_override_runs_the_homography_method(pipeline, bank):
    """A camera whose clean run the homography method passes quietly (``detector.calibrate.check_method``)
    is compared by that method: the default pipeline with ``method="homography"`` reports what the
    ``homography`` preset reports; anything but a known method is refused by name."""
    from detector.pipeline import Pipeline
    from fleet.conf import ConfigError

    ref, _ = _view(_scene(False, bank), 0.0)
    query, _ = _view(_scene(True, bank), 0.3)
    hom = Pipeline("homography", backend=pipeline.backend)
    want = hom.compare(ref, query)
    got = pipeline.compare(ref, query, method="homography")
    assert got.status == want.status == "ok"
    assert [(r.bbox, r.kind) for r in got.regions] == [(r.bbox, r.kind) for r in want.regions]
    own = pipeline.compare(ref, query)  # at 30 cm the homography method also flags the depth edges
    assert own.status == "ok" and [r.bbox for r in own.regions] != [r.bbox for r in got.regions]
    assert pipeline.conf["method"] == "parallax"  # the override changed no setting
    with pytest.raises(ConfigError, match="method override"):
        pipeline.compare(ref, query, method="magic")


def test_a_second_comparison_stops_before_its_regions_when_they_cannot_change_the_verdict(pipeline, bank):
    """The multi-reference confirmation refutes a region only where the second reference sees it and holds
    its content; an added object's content is in no reference without it, so the second comparison's own
    regions cannot matter and it stops after matching — with the overlap and the matched flags of the full
    comparison, and the same confirmed report (the slow half is not run)."""
    import pickle

    from detector.compare import NeedsRegions, confirm

    ref, _ = _view(_scene(False, bank), 0.0)
    second, _ = _view(_scene(False, bank), 0.1)
    query, _ = _view(_scene(True, bank), 0.2)
    first, tr_first = pipeline.compare_traced(ref, query)
    assert first.status == "ok" and first.regions
    need = pickle.loads(pickle.dumps(NeedsRegions(first.regions, tr_first.query_kp)))  # it travels to workers
    for method in (None, "homography"):
        full, tr_full = pipeline.compare_traced(second, query, method=method)
        assert full.status == "ok" and full.regions  # the second view shows the new object too
        asked = []
        stop, tr_stop = pipeline.compare_traced(second, query, method=method,
                                                regions_needed=lambda o, m, asked=asked: asked.append((o, m)) or False)
        assert len(asked) == 1 and stop.status == "ok" and stop.regions == []
        assert stop.overlap == full.overlap and np.array_equal(tr_stop.query_matched, tr_full.query_matched)
        go, _ = pipeline.compare_traced(second, query, method=method, regions_needed=lambda o, m: True)
        assert [(r.bbox, r.kind, r.score) for r in go.regions] == [(r.bbox, r.kind, r.score) for r in full.regions]
        assert not need(full.overlap, tr_full.query_matched)  # the second view does not hold the new object

        def run(n, method=method, regions=True):
            rep, tr = pipeline.compare_traced(second, query, method=method, regions_needed=n if regions else None)
            return rep, tr.query_matched

        early = confirm(first, [("second", run)], 0.1, tr_first.query_kp)
        whole = confirm(first, [("second", lambda n: run(n, regions=False))], 0.1, tr_first.query_kp)
        assert early == whole and early[1] == "second" and early[0].regions == first.regions
