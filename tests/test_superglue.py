"""SuperPoint + SuperGlue: weight-file layout, detector post-processing, Sinkhorn, the Matches contract.

All with randomly initialised weights (``save_random_weights``): these tests check structure and
behaviour, never matching accuracy, which random weights do not have.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from detector import superpoint as sp
from detector.features import FeatureError, Features, get_backend
from detector.superglue import (
    SUPERGLUE_FILES,
    SUPERPOINT_FILE,
    MultiHeadAttention,
    SuperGlueNet,
    SuperPointSuperGlue,
    WeightsError,
    WeightsNotFoundError,
    log_optimal_transport,
    mutual_matches,
    save_random_weights,
)
from fleet.conf import ConfigError

# ---------------------------------------------------------------- expected layout of the published files

SUPERPOINT_SHAPES: dict[str, tuple[int, ...]] = {}
for _name, _out, _in, _k in [
    ("conv1a", 64, 1, 3), ("conv1b", 64, 64, 3), ("conv2a", 64, 64, 3), ("conv2b", 64, 64, 3),
    ("conv3a", 128, 64, 3), ("conv3b", 128, 128, 3), ("conv4a", 128, 128, 3), ("conv4b", 128, 128, 3),
    ("convPa", 256, 128, 3), ("convPb", 65, 256, 1), ("convDa", 256, 128, 3), ("convDb", 256, 256, 1),
]:
    SUPERPOINT_SHAPES[f"{_name}.weight"] = (_out, _in, _k, _k)
    SUPERPOINT_SHAPES[f"{_name}.bias"] = (_out,)


def _bn(prefix: str, c: int) -> dict[str, tuple[int, ...]]:
    return {f"{prefix}.{k}": (c,) for k in ("weight", "bias", "running_mean", "running_var")} | {
        f"{prefix}.num_batches_tracked": ()
    }


def _conv1d(prefix: str, cout: int, cin: int) -> dict[str, tuple[int, ...]]:
    return {f"{prefix}.weight": (cout, cin, 1), f"{prefix}.bias": (cout,)}


SUPERGLUE_SHAPES: dict[str, tuple[int, ...]] = {
    **_conv1d("kenc.encoder.0", 32, 3), **_bn("kenc.encoder.1", 32),
    **_conv1d("kenc.encoder.3", 64, 32), **_bn("kenc.encoder.4", 64),
    **_conv1d("kenc.encoder.6", 128, 64), **_bn("kenc.encoder.7", 128),
    **_conv1d("kenc.encoder.9", 256, 128), **_bn("kenc.encoder.10", 256),
    **_conv1d("kenc.encoder.12", 256, 256),
    **_conv1d("final_proj", 256, 256),
    "bin_score": (),
}
for _i in range(18):
    _p = f"gnn.layers.{_i}"
    SUPERGLUE_SHAPES |= _conv1d(f"{_p}.attn.merge", 256, 256)
    for _j in range(3):
        SUPERGLUE_SHAPES |= _conv1d(f"{_p}.attn.proj.{_j}", 256, 256)
    SUPERGLUE_SHAPES |= _conv1d(f"{_p}.mlp.0", 512, 512) | _bn(f"{_p}.mlp.1", 512) | _conv1d(f"{_p}.mlp.3", 256, 512)


def _shapes(state: dict[str, torch.Tensor]) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape) for k, v in state.items()}


# ---------------------------------------------------------------- fixtures


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("weights")
    save_random_weights(d, seed=0)
    return d


FAST = {"max_keypoints": 128, "sinkhorn_iterations": 20}


@pytest.fixture(scope="module")
def backend(weights) -> SuperPointSuperGlue:
    return SuperPointSuperGlue({"weights_dir": str(weights), **FAST})


@pytest.fixture(scope="module")
def image() -> np.ndarray:
    """A real photo (scikit-image's astronaut), BGR, 160×120."""
    from skimage import data

    return cv2.resize(np.ascontiguousarray(data.astronaut()[:, :, ::-1]), (160, 120), interpolation=cv2.INTER_AREA)


def _chebyshev_min_distance(xy: np.ndarray) -> float:
    d = np.abs(xy[:, None, :] - xy[None, :, :]).max(axis=2)
    np.fill_diagonal(d, np.inf)
    return float(d.min())


# ---------------------------------------------------------------- weight files


def test_state_dict_layout_matches_published_files():
    assert _shapes(sp.SuperPointNet().state_dict()) == SUPERPOINT_SHAPES
    assert _shapes(SuperGlueNet().state_dict()) == SUPERGLUE_SHAPES


def test_random_weights_round_trip(weights):
    assert sorted(p.name for p in weights.iterdir()) == sorted([SUPERPOINT_FILE, *SUPERGLUE_FILES.values()])
    state = torch.load(weights / SUPERPOINT_FILE, weights_only=True)
    assert _shapes(state) == SUPERPOINT_SHAPES
    glue = torch.load(weights / "superglue_outdoor.pth", weights_only=True)
    assert _shapes(glue) == SUPERGLUE_SHAPES
    assert glue["bin_score"].item() == 1.0
    assert glue["gnn.layers.5.mlp.3.bias"].abs().max().item() == 0.0  # last layer of each MLP starts at 0
    b = SuperPointSuperGlue({"weights_dir": str(weights), "superglue": "outdoor"})
    for k, v in b.superglue.state_dict().items():
        assert torch.equal(v, glue[k]), k
    for k, v in b.superpoint.state_dict().items():
        assert torch.equal(v, state[k]), k


def test_legacy_format_file_loads(weights, tmp_path):
    """The published files predate torch's zip format; ``weights_only`` loading must still take them."""
    state = torch.load(weights / SUPERPOINT_FILE, weights_only=True)
    torch.save(state, tmp_path / SUPERPOINT_FILE, _use_new_zipfile_serialization=False)
    shutil.copy(weights / "superglue_indoor.pth", tmp_path / "superglue_indoor.pth")
    b = SuperPointSuperGlue({"weights_dir": str(tmp_path)})
    assert torch.equal(b.superpoint.convDb.weight, state["convDb.weight"])


def test_random_weights_depend_on_seed_only(weights, tmp_path):
    again = save_random_weights(tmp_path, seed=0)
    for name, path in again.items():
        a, b = torch.load(path, weights_only=True), torch.load(weights / name, weights_only=True)
        assert all(torch.equal(a[k], b[k]) for k in a), name
    indoor, outdoor = (torch.load(again[n], weights_only=True) for n in SUPERGLUE_FILES.values())
    assert not torch.equal(indoor["gnn.layers.0.attn.merge.weight"], outdoor["gnn.layers.0.attn.merge.weight"])


def test_missing_weights_dir_is_a_clear_error(tmp_path):
    with pytest.raises(WeightsNotFoundError, match="weights_dir.*SuperGluePretrainedNetwork"):
        SuperPointSuperGlue({})
    missing = tmp_path / "nowhere"
    with pytest.raises(FileNotFoundError, match=str(missing / SUPERPOINT_FILE)):
        SuperPointSuperGlue({"weights_dir": str(missing)})


def test_missing_file_names_it(weights, tmp_path):
    shutil.copy(weights / SUPERPOINT_FILE, tmp_path / SUPERPOINT_FILE)
    with pytest.raises(FileNotFoundError) as e:
        SuperPointSuperGlue({"weights_dir": str(tmp_path), "superglue": "indoor"})
    msg = str(e.value)
    assert str(tmp_path / "superglue_indoor.pth") in msg
    assert "SuperGluePretrainedNetwork" in msg and "--weights DIR" in msg and "[detector.backend_conf]" in msg


def test_wrong_shape_or_keys_is_a_clear_error(weights, tmp_path):
    shutil.copy(weights / "superglue_indoor.pth", tmp_path / "superglue_indoor.pth")
    state = torch.load(weights / SUPERPOINT_FILE, weights_only=True)
    state["convPb.weight"] = torch.zeros(64, 256, 1, 1)  # no dustbin channel
    del state["convDb.bias"]
    torch.save(state, tmp_path / SUPERPOINT_FILE)
    with pytest.raises(WeightsError, match=r"superpoint_v1\.pth.*missing convDb\.bias.*convPb\.weight: shape"):
        SuperPointSuperGlue({"weights_dir": str(tmp_path)})
    (tmp_path / SUPERPOINT_FILE).write_bytes(b"not a torch file")
    with pytest.raises(WeightsError, match=r"cannot read weights file .*superpoint_v1\.pth"):
        SuperPointSuperGlue({"weights_dir": str(tmp_path)})


def test_bad_settings_are_config_errors(weights):
    for conf in ({"superglue": "kitchen"}, {"max_keypoints": -1}, {"keypoint_threshold": 1.5},
                 {"sinkhorn_iterations": 0}, {"resize": 4}, {"max_keypointz": 10}, {"device": "nonsense"}):
        with pytest.raises(ConfigError):
            SuperPointSuperGlue({"weights_dir": str(weights), **conf})


# ---------------------------------------------------------------- SuperPoint


def test_extract_contract_and_determinism(backend, image):
    f = backend.extract(image)
    g = backend.extract(image.copy())
    assert 0 < len(f) <= FAST["max_keypoints"]
    assert f.keypoints.dtype == np.float32 and f.keypoints.shape == (len(f), 2)
    assert f.descriptors.dtype == np.float32 and f.descriptors.shape == (len(f), 256)
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, rtol=1e-5)
    assert f.image_size == (160, 120) and f.backend == "superpoint-superglue"
    assert np.all(np.diff(f.scores) <= 0)  # strongest first
    assert np.all(f.scores > backend.conf["keypoint_threshold"])
    for a, b in ((f.keypoints, g.keypoints), (f.scores, g.scores), (f.descriptors, g.descriptors)):
        assert np.array_equal(a, b)
    grey = backend.extract(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
    assert np.array_equal(grey.keypoints, f.keypoints)
    m1, m2 = backend.match(f, g), backend.match(f, g)
    assert np.array_equal(m1.ref, m2.ref) and np.array_equal(m1.confidence, m2.confidence)


def test_cell_channels_map_to_pixels_row_major():
    """Channel c of a cell's 65-way softmax is the pixel (row c // 8, col c % 8); channel 64 is the dustbin."""
    net = sp.SuperPointNet().eval()
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
        net.convPb.bias[8 * 1 + 2] = 5.0  # row 1, col 2 of every cell
        net.convPb.bias[64] = 3.0
        scores, dense = net(torch.rand(1, 1, 24, 32))
    assert scores.shape == (1, 24, 32) and dense.shape == (1, 256, 3, 4)
    top = scores[0].reshape(3, 8, 4, 8).permute(0, 2, 1, 3).reshape(12, 64).argmax(1)
    assert torch.equal(top, torch.full((12,), 8 * 1 + 2))
    e5, e3 = np.exp(5.0), np.exp(3.0)
    assert scores[0, 9, 10].item() == pytest.approx(e5 / (e5 + e3 + 63))


def test_nms_radius_separates_keypoints(weights, image):
    for radius in (2, 4):
        b = SuperPointSuperGlue({"weights_dir": str(weights), **FAST, "max_keypoints": 0, "nms_radius": radius})
        f = b.extract(image)
        assert len(f) > 10
        assert _chebyshev_min_distance(f.keypoints) > radius


def test_nms_breaks_ties_on_flat_images(weights):
    """A flat image repeats one score pattern every 8 px: equal maxima 8 px apart must not both survive."""
    b = SuperPointSuperGlue({"weights_dir": str(weights), **FAST, "max_keypoints": 0, "nms_radius": 8})
    f = b.extract(np.full((96, 128), 128, np.uint8))
    assert len(f) > 0
    assert _chebyshev_min_distance(f.keypoints) > 8


def test_nms_keeps_the_global_maximum_and_separates():
    torch.manual_seed(1)
    keys = sp._tie_break_keys(torch.rand(2, 40, 50))
    keep = sp.nms(keys, 3)
    for i in range(2):
        yx = torch.nonzero(keep[i]).numpy().astype(float)
        assert _chebyshev_min_distance(yx) > 3
        assert keep[i].flatten()[keys[i].argmax()]
    assert sp.nms(keys, 0).all()


def test_border_removal_and_keypoint_cap(weights, image):
    wide = SuperPointSuperGlue({"weights_dir": str(weights), **FAST, "max_keypoints": 0, "remove_borders": 20})
    f = wide.extract(image)
    assert len(f) > 0
    assert f.keypoints.min() >= 20
    assert f.keypoints[:, 0].max() < 160 - 20 and f.keypoints[:, 1].max() < 120 - 20
    capped = SuperPointSuperGlue({"weights_dir": str(weights), **FAST, "max_keypoints": 10, "remove_borders": 20})
    g = capped.extract(image)
    assert len(f) > 10 and len(g) == 10
    assert np.array_equal(g.keypoints, f.keypoints[:10])  # the 10 strongest of the uncapped set


def test_resize_returns_original_pixels(weights, image):
    big = cv2.resize(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), (320, 240), interpolation=cv2.INTER_LINEAR)
    b = SuperPointSuperGlue({"weights_dir": str(weights), **FAST, "resize": 160})
    f = b.extract(big)
    small = b.extract(cv2.resize(big, (160, 120), interpolation=cv2.INTER_AREA))
    assert f.image_size == (320, 240)
    np.testing.assert_allclose(f.keypoints, (small.keypoints + 0.5) * 2 - 0.5)
    assert np.array_equal(f.descriptors, small.descriptors)


def test_descriptor_sampling_offset_convention():
    """Pixel 3.5 is the first descriptor cell, the last pixel (8w − 1) the last cell: the published convention."""
    torch.manual_seed(0)
    dense = torch.nn.functional.normalize(torch.randn(256, 5, 7), dim=0)
    xy = torch.tensor([[3.5, 3.5], [8 * 7 - 1, 8 * 5 - 1], [8 * 7 - 1, 3.5]])
    d = sp.sample_descriptors(dense, xy)
    torch.testing.assert_close(d[0], dense[:, 0, 0])
    torch.testing.assert_close(d[1], dense[:, 4, 6])
    torch.testing.assert_close(d[2], dense[:, 0, 6])
    assert sp.sample_descriptors(dense, torch.zeros(0, 2)).shape == (0, 256)


# ---------------------------------------------------------------- SuperGlue


def test_attention_heads_are_dimension_major():
    """Head h owns channels h, h + 4, h + 8, …: the split the published weights were trained with."""
    torch.manual_seed(0)
    att = MultiHeadAttention().eval()
    x, src = torch.randn(1, 256, 9), torch.randn(1, 256, 11)
    q, k, v = (p(t).view(1, 64, 4, -1) for p, t in zip(att.proj, (x, src, src), strict=True))
    prob = torch.softmax(torch.einsum("bdhn,bdhm->bhnm", q, k) / 8.0, dim=-1)
    expected = att.merge(torch.einsum("bhnm,bdhm->bdhn", prob, v).reshape(1, 256, -1))
    with torch.inference_mode():
        torch.testing.assert_close(att(x, src), expected, rtol=1e-4, atol=1e-5)


def test_gnn_starts_with_self_then_cross():
    """Layer 0 attends within an image (the other image cannot change it), layer 1 across images."""
    from detector.superglue import AttentionalGNN

    torch.manual_seed(0)
    gnn = AttentionalGNN().eval()
    d0, d1, other = torch.randn(1, 256, 6), torch.randn(1, 256, 5), torch.randn(1, 256, 5)
    with torch.inference_mode():
        gnn.layers = torch.nn.ModuleList(list(gnn.layers)[:1])
        assert torch.equal(gnn(d0, d1)[0], gnn(d0, other)[0])
        gnn.layers = torch.nn.ModuleList(list(AttentionalGNN().eval().layers)[:2])
        assert not torch.allclose(gnn(d0, d1)[0], gnn(d0, other)[0])


def test_sinkhorn_marginals():
    torch.manual_seed(0)
    m, n = 5, 7
    z = log_optimal_transport(torch.randn(2, m, n) * 3, torch.tensor(1.0), 100)
    assert z.shape == (2, m + 1, n + 1)
    rows, cols = torch.logsumexp(z, dim=2), torch.logsumexp(z, dim=1)
    # in log space: each keypoint's mass is 1 (log 0); the dustbins take up to all of the other image
    torch.testing.assert_close(cols[:, :n], torch.zeros(2, n), atol=1e-5, rtol=0)
    torch.testing.assert_close(cols[:, n], torch.full((2,), float(np.log(m))), atol=1e-5, rtol=0)
    torch.testing.assert_close(rows[:, :m], torch.zeros(2, m), atol=1e-4, rtol=0)
    torch.testing.assert_close(rows[:, m], torch.full((2,), float(np.log(n))), atol=1e-4, rtol=0)


def test_mutual_matches_are_one_to_one():
    torch.manual_seed(2)
    z = log_optimal_transport(torch.randn(1, 30, 25) * 4, torch.tensor(1.0), 50)[0]
    i, j, c = mutual_matches(z)
    assert len(i) > 0 and len(set(i.tolist())) == len(i) and len(set(j.tolist())) == len(j)
    inner = z[:-1, :-1]
    assert torch.equal(inner[i].argmax(1), j) and torch.equal(inner[:, j].argmax(0), i)
    torch.testing.assert_close(c, inner[i, j].exp())


def test_self_match_is_well_formed(backend, image):
    f = backend.extract(image)
    m = backend.match(f, Features.from_bytes(f.to_bytes()))
    assert m.ref.dtype == np.int64 and m.query.dtype == np.int64 and m.confidence.dtype == np.float32
    assert len(m) > 0
    assert m.ref.min() >= 0 and m.ref.max() < len(f) and m.query.min() >= 0 and m.query.max() < len(f)
    assert len(np.unique(m.ref)) == len(m) and len(np.unique(m.query)) == len(m)
    assert np.all((m.confidence >= 0) & (m.confidence <= 1))


def test_threshold_reproduces_superglue(backend, image):
    """``match(...).above(t)`` equals SuperGlue's own rule: mutual best and exp(score) > t."""
    f = backend.extract(image)
    g = backend.extract(cv2.flip(image, 1))
    m = backend.match(f, g)
    with torch.inference_mode():
        z = backend.superglue(*backend._tensors(f, "r"), *backend._tensors(g, "q"), iters=20)[0, :-1, :-1]
    best0, best1 = z.argmax(1), z.argmax(0)
    mutual0 = best1[best0] == torch.arange(len(f))
    for t in (0.0, 0.001, 0.2, 0.5):
        valid = torch.nonzero(mutual0 & (z.max(1).values.exp() > t))[:, 0].numpy()
        a = m.above(t)
        assert np.array_equal(a.ref, valid) and np.array_equal(a.query, best0[valid].numpy())
    counts = [len(m.above(t)) for t in np.linspace(0, 1, 21)]
    assert all(x >= y for x, y in zip(counts, counts[1:], strict=False))
    keep = set(zip(m.above(0.5).ref.tolist(), m.above(0.5).query.tolist(), strict=True))
    assert keep <= set(zip(m.ref.tolist(), m.query.tolist(), strict=True))


def test_empty_and_foreign_features(backend, image):
    f = backend.extract(image)
    empty = Features(np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, 256), np.float32),
                     (160, 120), backend.name)
    assert len(backend.match(f, empty)) == 0 and len(backend.match(empty, f)) == 0
    foreign = Features(f.keypoints, f.scores, f.descriptors, f.image_size, "sift")
    with pytest.raises(FeatureError, match="sift"):
        backend.match(f, foreign)
    bad = Features(f.keypoints, f.scores, f.descriptors[:, :128], f.image_size, backend.name)
    with pytest.raises(FeatureError, match="descriptors"):
        backend.match(f, bad)


def test_registry_and_bf16(weights, image):
    b = get_backend("superpoint-superglue", {"weights_dir": str(weights), **FAST, "bf16": True})
    assert isinstance(b, SuperPointSuperGlue)
    f = b.extract(image)
    m = b.match(f, f)
    assert len(f) > 0 and f.descriptors.dtype == np.float32
    assert np.all((m.confidence >= 0) & (m.confidence <= 1))
