"""Mask R-CNN segmenter: weights-file checks (with or without torchvision) and the output contract."""

from __future__ import annotations

import numpy as np
import pytest

from detector.features import FeatureError
from detector.maskrcnn import COCO_CATEGORIES, MaskRCNNSegmenter, SegmenterWeightsError
from detector.segment import Instance
from fleet.conf import ConfigError

# ---- checks made before torchvision is imported: they run everywhere ----------------------------------


def test_missing_weights_file_is_named(tmp_path):
    missing = tmp_path / "nowhere" / "maskrcnn_coco.pth"
    with pytest.raises(SegmenterWeightsError, match=r"not found: .*maskrcnn_coco\.pth.*does not exist"):
        MaskRCNNSegmenter({"weights": str(missing)})
    with pytest.raises(SegmenterWeightsError, match="needs weights"):
        MaskRCNNSegmenter()


def test_bad_settings_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="score_treshold"):
        MaskRCNNSegmenter({"score_treshold": 0.3})
    with pytest.raises(ConfigError, match="mask_threshold"):
        MaskRCNNSegmenter({"mask_threshold": 1.5, "weights": str(tmp_path / "w.pth")})


def test_coco_categories_are_torchvisions_91():
    assert len(COCO_CATEGORIES) == 91 and COCO_CATEGORIES[1] == "person" and COCO_CATEGORIES[90] == "toothbrush"
    assert COCO_CATEGORIES.count("N/A") == 10
    tv = pytest.importorskip("torchvision.models.detection")
    assert list(COCO_CATEGORIES) == tv.MaskRCNN_ResNet50_FPN_Weights.COCO_V1.meta["categories"]


# ---- with torchvision: random-init weights of the real architecture -------------------------------------


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory):
    pytest.importorskip("torchvision")
    import torch
    from torchvision.models.detection import maskrcnn_resnet50_fpn

    torch.manual_seed(0)
    model = maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=91)
    path = tmp_path_factory.mktemp("maskrcnn") / "maskrcnn_random.pth"
    torch.save(model.state_dict(), path)
    return path


@pytest.fixture(scope="module")
def segmenter(random_weights):
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    # random weights score every class near 1/91: threshold 0 so instances come out; small input for speed
    yield MaskRCNNSegmenter(
        {"weights": str(random_weights), "score_threshold": 0.0, "mask_threshold": 0.45, "min_size": 128,
         "max_instances": 8}
    )
    torch.set_num_threads(before)


def _image(h: int = 96, w: int = 128) -> np.ndarray:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    img[20:60, 30:90] = (40, 200, 90)
    return img


def test_segments_with_loaded_weights(segmenter):
    img = _image()
    out = segmenter.segment(img)
    assert out, "random weights at threshold 0 still give detections"
    assert all(isinstance(i, Instance) for i in out)
    for inst in out:
        assert inst.mask.dtype == bool and inst.mask.shape == img.shape[:2] and inst.mask.any()
        # COCO's unused ids ("N/A") come back as None (random weights do predict them)
        assert inst.label is None or (inst.label in COCO_CATEGORIES and inst.label not in ("__background__", "N/A"))
        assert isinstance(inst.score, float) and 0.0 <= inst.score <= 1.0
    scores = [i.score for i in out]
    assert scores == sorted(scores, reverse=True)
    # deterministic
    again = segmenter.segment(img)
    assert [i.label for i in again] == [i.label for i in out]
    assert all(np.array_equal(a.mask, b.mask) for a, b in zip(again, out, strict=True))


def test_roi_limits_masks(segmenter):
    img = _image()
    box = (16, 8, 80, 72)
    for roi in (box, np.pad(np.ones((64, 64), bool), ((8, 24), (16, 48)))):
        out = segmenter.segment(img, roi=roi)
        for inst in out:
            ys, xs = np.nonzero(inst.mask)
            assert xs.min() >= 16 and xs.max() < 80 and ys.min() >= 8 and ys.max() < 72
    assert segmenter.segment(img, roi=np.zeros(img.shape[:2], bool)) == []


def test_thresholds_and_instance_cap(segmenter):
    img = _image()
    out = segmenter.segment(img)
    assert 1 < len(out) <= 8
    cut = out[len(out) // 2].score  # scores come best first
    segmenter.conf["score_threshold"] = cut
    try:
        kept = segmenter.segment(img)
    finally:
        segmenter.conf["score_threshold"] = 0.0
    assert kept and len(kept) < len(out) and all(i.score > cut for i in kept)


def test_bad_image_and_mismatched_weights(segmenter, random_weights, tmp_path):
    with pytest.raises(FeatureError, match="H×W×3"):
        segmenter.segment(np.zeros((32, 32), np.uint8))
    with pytest.raises(FeatureError, match="uint8"):
        segmenter.segment(np.zeros((32, 32, 3), np.float32))
    import torch

    state = torch.load(random_weights, weights_only=True)
    del state["roi_heads.mask_predictor.mask_fcn_logits.bias"]
    state["roi_heads.box_predictor.cls_score.weight"] = torch.zeros(81, 1024)  # an 81-class (no N/A) model
    bad = tmp_path / "bad.pth"
    torch.save(state, bad)
    with pytest.raises(SegmenterWeightsError, match=r"2 problems.*missing roi_heads.mask_predictor.mask_fcn_logits"
                       r".bias.*cls_score.weight: shape \(81, 1024\), expected \(91, 1024\)"):
        MaskRCNNSegmenter({"weights": str(bad)})
    (tmp_path / "junk.pth").write_bytes(b"junk")
    with pytest.raises(SegmenterWeightsError, match="cannot read"):
        MaskRCNNSegmenter({"weights": str(tmp_path / "junk.pth")})
