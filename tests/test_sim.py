"""The simulated site: determinism, exact ground truth, occlusion, pose stream, nuisances, export."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import tomllib

from agents.sim import DEFAULT_EXTRINSICS, MIN_VISIBLE_PX, make_site
from agents.sim.render import render
from agents.sim.runs import Change, added_object
from agents.sim.site import DOOR_WIDTH
from fleet.conf import ConfigError
from fleet.geometry import CameraModel, interpolate, read_tum

SMALL = CameraModel(width=160, height=120, fx=125.0, fy=125.0, cx=80.0, cy=60.0)
NO_NUISANCE = "none"


@pytest.fixture(scope="module")
def site():
    return make_site("demo", 3)


@pytest.fixture(scope="module")
def query(site):
    return site.run("query", seed=5, n_frames=40, camera=SMALL, nuisances=NO_NUISANCE,
                    changes={"added": 3, "removed": 1, "moved": 1})


@pytest.fixture(scope="module")
def reference(site):
    return site.run("reference", n_frames=40, camera=SMALL)


@pytest.fixture(scope="module")
def query_frames(query):
    return list(query.frames())


def test_same_seed_same_run_different_seed_different_run(site):
    a = make_site("demo", 3).run("query", seed=5, n_frames=8, camera=SMALL)
    b = site.run("query", seed=5, n_frames=8, camera=SMALL)
    assert [p.pose for p in a.poses] == [p.pose for p in b.poses]
    assert [p.stamp for p in a.poses] == [p.stamp for p in b.poses]
    # rendering order does not matter: frame 6 first, then 2, equals the sequential frames
    late, early = a.frame(6), a.frame(2)
    seq = list(b.frames())
    for fa, fb in ((late, seq[6]), (early, seq[2])):
        assert np.array_equal(fa.image, fb.image)
        assert fa.stamp == fb.stamp and fa.true_camera_pose == fb.true_camera_pose
        assert [(g.id, g.kind, g.bbox) for g in fa.gt] == [(g.id, g.kind, g.bbox) for g in fb.gt]
        assert all(np.array_equal(x.mask, y.mask) for x, y in zip(fa.gt, fb.gt, strict=True))
    other_site = make_site("demo", 4).run("query", seed=5, n_frames=8, camera=SMALL)
    assert not np.array_equal(other_site.frame(2).image, early.image)
    other_query = site.run("query", seed=6, n_frames=8, camera=SMALL)
    assert [p.pose for p in other_query.poses] != [p.pose for p in a.poses]


def test_added_mask_is_the_id_buffer_and_differs_from_reference(site, query, query_frames, reference):
    frames = [f for f in query_frames if f.gt]
    assert frames, "the query run shows none of its changes"
    kinds = {g.kind for f in frames for g in f.gt}
    assert {"added", "removed", "moved"} <= kinds
    for f in frames:
        rr = query.render(f.index)
        ref = render(reference.scene, SMALL, f.true_camera_pose)  # the clean site from the query pose
        union = np.zeros_like(rr.ids, dtype=bool)
        for g in f.gt:
            assert g.mask.sum() >= MIN_VISIBLE_PX
            ys, xs = np.nonzero(g.mask)
            assert g.bbox == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
            if g.kind in ("added", "moved"):
                assert np.array_equal(g.mask, rr.ids == g.id)
            else:  # removed: where the reference shows it, unless something new stands in front
                assert not (g.mask & (ref.ids != g.id)).any()
                assert g.mask.sum() >= 0.5 * (ref.ids == g.id).sum()
            changed = np.abs(rr.image - ref.image).max(-1) > 1e-3
            assert changed[g.mask].mean() > 0.9, f"{g.kind} object {g.id} not visible as a change"
            union |= g.mask
        # without nuisances, nothing outside the listed changes differs (bar unlisted slivers)
        changed = np.abs(rr.image - ref.image).max(-1) > 1e-3
        assert (changed & ~union).sum() < MIN_VISIBLE_PX * len(query.changes)


def test_moved_object_is_listed_where_it_is_and_where_it_was(query, query_frames):
    moved = [c for c in query.changes if c.kind == "moved"]
    assert moved
    m = moved[0]
    assert m.obj.id != m.old.id and math.dist((m.obj.x, m.obj.y), (m.old.x, m.old.y)) >= 0.5
    seen = {(g.id, g.kind) for f in query_frames for g in f.gt}
    assert (m.obj.id, "moved") in seen and (m.old.id, "removed") in seen


def _wall_ahead(site, run, i):
    """Distance along the camera's forward ray to the wall of the room it stands in, and the hit point."""
    pose = run.true_camera_pose(i)
    c, f = pose.t[:2], pose.forward_axis()[:2]
    f = f / np.linalg.norm(f)
    room = site.rooms[site.room_at(*c)]
    ts = []
    for lo, hi, k in ((room.x0, room.x1, 0), (room.y0, room.y1, 1)):
        if abs(f[k]) > 1e-9:
            ts.append(((hi if f[k] > 0 else lo) - c[k]) / f[k])
    t = min(ts)
    return t, c + t * f, f


def test_object_behind_a_wall_is_not_visible_nor_listed(site):
    base = site.run("query", seed=1, n_frames=60, camera=SMALL, nuisances=NO_NUISANCE, changes="none")
    for i in range(len(base)):  # a frame facing a wall (not a doorway) at least 2.5 m away
        t, hit, f = _wall_ahead(site, base, i)
        doors = [c for (r, _), c in site.doors.items() if r == site.room_at(*base.true_camera_pose(i).t[:2])]
        if t > 2.5 and all(min(abs(hit[0] - c), abs(hit[1] - c)) > DOOR_WIDTH / 2 + 0.8 for c in doors):
            break
    else:
        pytest.fail("no frame faces a plain wall")
    cam = base.true_camera_pose(i).t[:2]
    rng = np.random.default_rng(0)
    behind = added_object(rng, "medium", True, 9001, site.seed)
    front = added_object(rng, "medium", True, 9002, site.seed)
    pb, pf = cam + f * (t + 1.0), cam + f * (t - 1.2)
    behind = behind.placed(float(pb[0]), float(pb[1]), 0.0, room=site.room_at(*pb))
    front = front.placed(float(pf[0]), float(pf[1]), 0.0, room=site.room_at(*pf))
    q = site.run("query", seed=1, n_frames=60, camera=SMALL, nuisances=NO_NUISANCE,
                 changes=[Change("added", behind), Change("added", front)])
    fr = q.frame(i)
    assert np.array_equal(fr.true_camera_pose.t, base.true_camera_pose(i).t)
    # the hidden one projects into the image, yet no pixel shows it and GT does not list it
    pc = fr.true_camera_pose.inverse().matrix() @ np.array([*pb, 0.3, 1.0])
    u, v = SMALL.project(pc[None, :3])[0]
    assert pc[2] > 0 and 0 <= u < SMALL.width and 0 <= v < SMALL.height
    ids = q.render(i, with_image=False).ids
    assert not (ids == 9001).any()
    assert 9001 not in {g.id for g in fr.gt}
    assert 9002 in {g.id for g in fr.gt}


def test_pose_stream_has_its_own_rate_and_interpolates_to_the_camera_pose(site):
    run = site.run("reference", n_frames=15, camera=SMALL)
    stamps = np.array([p.stamp for p in run.poses])
    assert np.allclose(np.diff(stamps), 1 / 20, atol=1e-9)
    frames = np.array([run.frame(i).stamp for i in range(len(run))])
    assert np.allclose(np.diff(frames), 1 / 5, atol=3e-3)
    assert stamps[0] < frames[0] - 0.4 and stamps[-1] > frames[-1] + 0.4
    assert np.abs(frames[:, None] - stamps[None, :]).min() > 1e-6  # no frame shares a pose stamp
    for i in (0, 7, 14):
        p = interpolate(run.poses, float(frames[i])).compose(DEFAULT_EXTRINSICS)
        assert np.linalg.norm(p.t - run.true_camera_pose(i).t) < 0.01
    noisy = site.run("query", seed=2, n_frames=15, camera=SMALL, changes="none",
                     nuisances={"pose_noise_m": 0.05, "path_offset_m": 0.3, "heading_deg": 10.0})
    err = [np.linalg.norm(interpolate(noisy.poses, noisy.frame(i).stamp).compose(DEFAULT_EXTRINSICS).t
                          - noisy.true_camera_pose(i).t) for i in range(0, 15, 3)]
    assert 0.002 < max(err) < 0.25
    # path deviation stays within its amplitude of the nominal path, heading within ±10°
    xy, yaw = noisy.true_base(noisy.stamps)
    s = noisy.arc(noisy.stamps)
    lateral = np.linalg.norm(xy - noisy.path.position(s), axis=1)
    assert lateral.max() <= 0.3 + 1e-6 and lateral.max() > 0.01
    dyaw = np.degrees(np.angle(np.exp(1j * (yaw - noisy.path.heading(s)))))
    assert np.abs(dyaw).max() <= 10.0 + 1e-6


def test_nuisance_only_run_has_empty_ground_truth_but_other_images(site, reference):
    q = site.run("query", seed=9, n_frames=40, camera=SMALL, changes="none", nuisances="hard")
    assert q.changes == []
    diffs = []
    for i in range(0, 40, 8):
        f = q.frame(i)
        assert f.gt == []
        diffs.append(np.abs(f.image.astype(int) - reference.frame(i).image.astype(int)).mean())
    assert min(diffs) > 3.0


def test_query_has_change_free_frames(query, query_frames):
    n_labelled = sum(bool(f.gt) for f in query_frames)
    assert 0 < n_labelled < len(query)


def test_bad_input_names_the_problem(site):
    with pytest.raises(ValueError, match="unknown site"):
        make_site("moonbase", 1)
    with pytest.raises(ConfigError, match="unknown setting 'glare'"):
        site.run("query", nuisances={"glare": 1.0})
    with pytest.raises(ConfigError, match="unknown preset"):
        site.run("query", nuisances="storm")
    with pytest.raises(ValueError, match="reference run has no changes"):
        site.run("reference", changes={"added": 2})
    with pytest.raises(ValueError, match="unknown path"):
        site.run("reference", path="roof")
    with pytest.raises(IndexError):
        site.run("reference", n_frames=3, camera=SMALL).frame(3)


def test_export_writes_a_dataset_that_parses(tmp_path):
    from agents.sim.export import export_dataset
    from fleetwatch.cli import main

    out = export_dataset("demo", 3, tmp_path / "ds", queries=1, frames=6, mode="pairs", camera=SMALL)
    meta = tomllib.loads((out / "dataset.toml").read_text())
    assert meta == {"name": "sim-demo-seed3", "mode": "pairs", "reference": "reference", "queries": ["query_00"]}
    n_objects = 0
    for run in ("reference", "query_00"):
        cam = tomllib.loads((out / run / "camera.toml").read_text())
        assert cam["camera"]["width"] == 160 and len(cam["extrinsics"]["orientation"]) == 4
        lines = (out / run / "frames.txt").read_text().split("\n")[:-1]
        stamps = [float(line.split()[0]) for line in lines]
        assert len(lines) == 6 and stamps == sorted(stamps)
        assert all((out / run / line.split()[1]).is_file() for line in lines)
        poses = read_tum(out / run / "poses.txt")
        assert poses[0].stamp < stamps[0] and poses[-1].stamp > stamps[-1]
        assert len(poses) > 4 * len(stamps)
        if run == "reference":
            assert not (out / run / "gt").exists()
            continue
        import cv2

        for line in lines:
            stem = line.split()[1].split("/")[-1][:-4]
            gt = json.loads((out / run / "gt" / f"{stem}.json").read_text())
            assert gt["frame"] == line.split()[1]
            for o in gt["objects"]:
                n_objects += 1
                assert o["kind"] in ("added", "removed", "moved") and o["size"] in ("small", "medium", "large")
                mask = cv2.imread(str(out / run / o["mask"]), cv2.IMREAD_UNCHANGED)
                assert mask.shape == (120, 160) and mask.dtype == np.uint8
                ys, xs = np.nonzero(mask)
                assert o["bbox"] == [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
    assert n_objects > 0
    pairs = (out / "pairs.txt").read_text().split("\n")[:-1]
    assert pairs and all(len(p.split()) == 3 and all((out / x).is_file() for x in p.split()) for p in pairs)
    # the CLI refuses to overwrite, with a clear message and a non-zero exit
    assert main(["sim", "export", "--site", "demo", "--out", str(out), "--frames", "2"]) == 2
    assert main(["sim", "export", "--site", "moonbase", "--out", str(tmp_path / "x")]) == 2


def test_second_robot_path_finds_reference_frames(site):
    from fleet.index import KeyframeIndex

    ref = site.run("reference", camera=SMALL)  # one full loop
    r2 = site.run("query", seed=2, path="second", n_frames=30, camera=SMALL, changes="none", nuisances="mild")
    index = KeyframeIndex([ref.true_camera_pose(i) for i in range(len(ref))])
    # r2 starts half-way round the loop: far from the reference's start, yet on its path
    assert np.linalg.norm(r2.true_camera_pose(0).t - ref.true_camera_pose(0).t) > 2.0
    found = [bool(index.query(r2.true_camera_pose(i), 1.0, 30.0)) for i in range(len(r2))]
    assert all(found)


def test_other_camera_renders_at_its_resolution_with_matching_ground_truth(site):
    wide = CameraModel(width=200, height=100, fx=80.0, fy=80.0, cx=100.0, cy=50.0)  # 103° horizontal FOV
    q = site.run("query", seed=5, n_frames=40, camera=wide, changes={"added": 3, "removed": 1, "moved": 1})
    labelled = [f for f in q.frames() if f.gt]
    assert labelled and labelled[0].image.shape == (100, 200, 3)
    assert all(g.mask.shape == (100, 200) for f in labelled for g in f.gt)


def test_custom_waypoint_path_is_followed(site):
    room = site.rooms[0]
    a = ((room.x0 + room.x1) / 2 - 1.0, (room.y0 + room.y1) / 2)
    b = ((room.x0 + room.x1) / 2 + 1.0, (room.y0 + room.y1) / 2)
    run = site.run("reference", path=[a, b], n_frames=8, camera=SMALL)
    xy, yaw = run.true_base(run.stamps)
    assert np.allclose(xy[:, 1], a[1], atol=1e-6) and np.allclose(yaw, 0.0, atol=1e-6)
    assert np.all(np.diff(xy[:, 0]) > 0.05)  # 0.5 m/s at 5 Hz: 0.1 m per frame
    assert run.frame(3).image.shape == (120, 160, 3)
