"""Metric definitions on hand-made cases: what counts as a detection and what does not."""

from __future__ import annotations

import numpy as np
import pytest

from detector.metrics import box_iou, match_boxes, one_to_one, score_frame, summarize

GT = [(100, 100, 160, 160), (300, 200, 340, 260)]
SIZE = (640, 480)


def test_box_iou_known_values() -> None:
    iou = box_iou([(0, 0, 10, 10), (5, 0, 15, 10), (20, 20, 30, 30)], [(0, 0, 10, 10)])
    assert iou[:, 0] == pytest.approx([1.0, 50 / 150, 0.0])


def test_perfect_prediction() -> None:
    s = summarize([score_frame("f", GT, GT, ["added", "removed"], image_size=SIZE)])
    assert s["object"]["precision"] == s["object"]["recall"] == s["object"]["f1"] == 1.0
    assert s["frame_accuracy"] == 1.0
    assert s["recall_by_kind"]["added"]["recall"] == 1.0 and s["recall_by_kind"]["removed"]["recall"] == 1.0


def test_empty_prediction_is_all_false_negatives() -> None:
    s = summarize([score_frame("f", [], GT)])
    assert s["object"] == {"precision": 0.0, "recall": 0.0, "f1": 0.0, "tp": 0, "fp": 0, "fn": 2}
    assert s["frame_accuracy"] == 0.0


def test_all_wrong_predictions() -> None:
    s = summarize([score_frame("f", [(500, 10, 560, 60), (0, 400, 40, 440)], GT)])
    assert s["object"]["tp"] == 0 and s["object"]["fp"] == 2 and s["object"]["fn"] == 2
    assert s["object"]["f1"] == 0.0


def test_one_to_one_two_predictions_on_one_gt() -> None:
    gt = [(100, 100, 200, 200)]
    pred = [(100, 100, 200, 200), (105, 105, 195, 195)]  # both overlap the GT box well
    s = summarize([score_frame("f", pred, gt)])
    assert (s["object"]["tp"], s["object"]["fp"], s["object"]["fn"]) == (1, 1, 0)


def test_hungarian_prefers_global_assignment() -> None:
    # greedy on the first prediction would steal GT 0 and leave GT 1 unpaired
    gt = np.array([(0, 0, 100, 100), (60, 0, 160, 100)])
    pred = np.array([(30, 0, 130, 100), (0, 0, 90, 100)])
    pairs = match_boxes(pred, gt)
    assert sorted((p, g) for p, g, _ in pairs) == [(0, 1), (1, 0)]


def test_full_frame_box_is_not_a_detection() -> None:
    full = [(0, 0, 640, 480)]
    s = summarize([score_frame("f", full, [(100, 100, 163, 163)])])
    assert s["object"]["tp"] == 0
    # and the tolerant rule refuses it too, because of the 4× area cap
    assert s["tolerant"]["tp"] == 0


def test_tolerant_rule_accepts_a_loose_box_within_the_area_cap() -> None:
    gt = [(100, 100, 160, 160)]  # 3600 px²
    loose = [(90, 90, 200, 200)]  # covers the GT fully, 12100 px² ≤ 4×3600, IoU 0.30 > … check strict too
    s = summarize([score_frame("f", loose, gt)])
    assert s["tolerant"]["tp"] == 1
    too_big = [(60, 60, 200, 200)]  # 19600 px² > 14400
    assert summarize([score_frame("f", too_big, gt)])["tolerant"]["tp"] == 0


def test_box_only_gt_has_no_pixel_score_but_object_score() -> None:
    s = summarize([score_frame("f", GT, GT, image_size=SIZE, gt_masks=[None, None])])
    assert s["pixel"]["frames"] == 0 and s["pixel"]["iou"] is None
    assert s["object"]["f1"] == 1.0


def test_pixel_scores_with_masks_and_polygons() -> None:
    m = np.zeros((480, 640), bool)
    m[100:160, 100:160] = True
    # prediction: a polygon covering the left half of the object
    poly = [[(100, 100), (130, 100), (130, 160), (100, 160)]]
    s = summarize([score_frame("f", [(100, 100, 160, 160)], [(100, 100, 160, 160)], image_size=SIZE,
                               pred_polygons=poly, gt_masks=[m])])
    # fillPoly fills the outline inclusively: 31 columns × 61 rows, of which 31 × 60 lie on the object
    assert s["pixel"]["iou"] == pytest.approx(31 * 60 / (3600 + 31))
    assert s["pixel"]["f1"] == pytest.approx(2 * 31 * 60 / (31 * 61 + 3600))


def test_change_free_frames_false_alarms_and_accuracy() -> None:
    scores = [score_frame("a", [], []), score_frame("b", [(0, 0, 10, 10), (20, 20, 30, 30)], []),
              score_frame("c", [(0, 0, 10, 10)], [(0, 0, 10, 10)])]
    s = summarize(scores)
    assert s["change_free_frames"] == 2
    assert s["false_alarms_per_change_free_frame"] == 1.0
    assert s["change_free_frames_with_alarm"] == 0.5
    assert s["frame_accuracy"] == pytest.approx(2 / 3)


def test_frame_correct_when_one_of_two_objects_found() -> None:
    s = summarize([score_frame("f", [GT[0]], GT)])
    assert s["frame_accuracy"] == 1.0 and s["object"]["recall"] == 0.5


def test_recall_by_size_bins() -> None:
    gt = [(0, 0, 20, 20), (100, 100, 200, 200)]  # small (400 px²), large (10000 px²)
    s = summarize([score_frame("f", [gt[1]], gt)])
    assert s["recall_by_size"]["small"] == {"recall": 0.0, "n": 1}
    assert s["recall_by_size"]["large"] == {"recall": 1.0, "n": 1}


def test_cannot_compare_frames_are_never_correct() -> None:
    """A refused frame predicts nothing: a change-free one must not count as a correct, quiet frame."""
    scores = [score_frame("free-refused", [], [], compared=False), score_frame("free-ok", [], []),
              score_frame("changed-refused", [], [GT[0]], compared=False)]
    s = summarize(scores)
    assert s["cannot_compare_frames"] == 2
    assert s["cannot_compare_change_free"] == 1 and s["cannot_compare_with_changes"] == 1
    assert s["frame_accuracy"] == pytest.approx(1 / 3)
    assert s["frame_accuracy_change_free"] == 0.5
    assert s["object"]["fn"] == 1


def test_false_regions_per_frame_counts_every_frame() -> None:
    """FP over all frames (the headline) beside the change-free figure; strict accuracy needs no FP."""
    scores = [score_frame("a", [GT[0], (500, 10, 560, 60)], [GT[0]]), score_frame("b", [(0, 0, 10, 10)], []),
              score_frame("c", [GT[1]], [GT[1]])]
    s = summarize(scores)
    assert s["false_regions_per_frame"] == pytest.approx(2 / 3)
    assert s["false_alarms_per_change_free_frame"] == 1.0
    assert s["frame_accuracy"] == pytest.approx(2 / 3)  # "a" has a hit: correct despite its false region
    assert s["frame_accuracy_strict"] == pytest.approx(1 / 3)  # only "c" is exactly right


def test_pairing_maximises_the_number_of_pairs_first() -> None:
    # the largest total IoU is one pair (0.9); two pairs of 0.31 (total 0.62) are preferred
    iou = np.array([[0.9, 0.31], [0.31, 0.0]])
    assert sorted(one_to_one(iou, iou >= 0.3)) == [(0, 1), (1, 0)]


def test_kind_right_counts_what_the_operator_is_told() -> None:
    """An added object reported `missing` is a wrong kind; a moved one counts neither way."""
    gt = [(10, 10, 60, 60), (100, 100, 160, 160), (200, 200, 260, 260)]
    s = summarize([score_frame("f", gt, gt, ["added", "removed", "moved"], pred_kinds=["missing", "missing", "added"])])
    assert s["kind_right"] == {"share": 0.5, "right": 1, "n": 2, "wrong": {"added reported missing": 1}}
    assert summarize([score_frame("f", gt, gt, ["added", "removed", "moved"])])["kind_right"]["n"] == 0
