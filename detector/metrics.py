"""Scores of predicted change regions against ground truth: object, frame and pixel level.

Every number ``fleetwatch eval`` reports is defined in ``DEFINITIONS`` (written into the report), so a
reader can tell exactly what was counted. The main score is strict: one-to-one matching of boxes at
IoU ≥ 0.3, so one frame-sized box cannot pass for a detection. The tolerant "covers" score exists only
with a cap on the predicted area, for the same reason.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fleet.geometry import box_area as _area
from fleet.geometry import box_intersection as _intersection
from fleet.geometry import box_iou

IOU_THRESHOLD = 0.3
COVER_THRESHOLD = 0.5  # tolerant rule: the prediction covers ≥ 50 % of the GT box …
COVER_MAX_AREA_RATIO = 4.0  # … and is at most 4× the GT box's area
# object size by GT box area in pixels (COCO's bins)
SIZE_BINS: tuple[tuple[str, float], ...] = (("small", 32.0**2), ("medium", 96.0**2), ("large", float("inf")))

DEFINITIONS: dict[str, str] = {
    "pairing": (
        f"Predicted regions (their boxes) and ground-truth boxes are paired one-to-one by the Hungarian "
        f"algorithm among the pairs with IoU ≥ {IOU_THRESHOLD} only: it maximises the number of such pairs "
        "first, and the total IoU among the pairings with that number second."
    ),
    "object P/R/F1": (
        "TP = paired predictions, FP = unpaired predictions, FN = unpaired GT objects, summed over all "
        "scored frames (micro); P = TP/(TP+FP), R = TP/(TP+FN), F1 = 2PR/(P+R)."
    ),
    "frame accuracy": (
        "The paper's frame-level accuracy under the same pairing, over all scored frames: a frame with "
        "changes is correct when at least one GT object is paired (whatever false regions it also has); a "
        "change-free frame is correct when nothing is detected; a frame that could not be compared "
        "(cannot_compare) is never correct."
    ),
    "strict frame accuracy": (
        "A frame is correct when every GT object is paired and no predicted region is unpaired (change-free: "
        "nothing detected); a frame that could not be compared is never correct."
    ),
    "cannot_compare frames": (
        "Frames the pipeline refused (too few matches, no reference near the pose, …): their GT objects count "
        "as FN, they predict nothing, and they count as wrong in both frame accuracies."
    ),
    "false regions per frame": "Unpaired predicted regions (FP) on all scored frames ÷ number of scored frames.",
    "false alarms / change-free frame": "Predicted regions on change-free frames ÷ number of change-free frames.",
    "change-free frames with any alarm": "Share of change-free frames with at least one predicted region.",
    "pixel IoU/F1": (
        "Over frames whose GT objects all have masks (change-free frames included): prediction mask = "
        "union of region polygons (boxes where a region has none), GT mask = union of object masks; "
        "IoU = Σ|P∩G| / Σ|P∪G|, F1 = 2Σ|P∩G| / (Σ|P|+Σ|G|), summed over frames."
    ),
    "tolerant P/R/F1": (
        f"One-to-one pairing where a prediction may pair with a GT box it covers by ≥ {COVER_THRESHOLD:.0%} "
        f"of the GT box's area, only if its own area is ≤ {COVER_MAX_AREA_RATIO:g}× the GT box's area "
        "(so a frame-sized box does not count)."
    ),
    "trivial full-frame predictor": (
        "One box covering the whole frame on every frame, scored by the same rules: the floor any method "
        "must beat."
    ),
    "recall by kind": "Share of GT objects of each kind (added / removed / moved / unknown) that are paired.",
    "kind right": (
        "Of the paired GT objects whose kind is added or removed, the share whose region says the same: "
        "`added` for an added object, `missing` for a removed one (what the monitor shows the operator). "
        "Moved objects are left out (a move is both), and so are GT objects without a kind."
    ),
    "recall by size": (
        "Share of GT objects paired, by GT box area: small < 32², medium < 96², large ≥ 96² pixels; and by "
        "the exporter's own size label where the GT gives one."
    ),
}


def one_to_one(score: np.ndarray, admissible: np.ndarray) -> list[tuple[int, int]]:
    """Hungarian pairing over admissible (row, col) cells: most pairs first, then the largest total ``score``.

    Inadmissible cells cost 1e6 (more than any sum of scores in [0, 1]), so an assignment with one more
    admissible pair always wins; among those with the most pairs, the total score is maximised."""
    if score.size == 0 or not admissible.any():
        return []
    cost = np.where(admissible, -score, 1e6)
    from scipy.optimize import linear_sum_assignment  # here: `fleetwatch --help` imports this module

    rows, cols = linear_sum_assignment(cost)
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if admissible[r, c]]


def match_boxes(pred: np.ndarray, gt: np.ndarray, threshold: float = IOU_THRESHOLD) -> list[tuple[int, int, float]]:
    """One-to-one pairs ``(pred_index, gt_index, iou)`` with IoU ≥ ``threshold``."""
    iou = box_iou(pred, gt)
    return [(r, c, float(iou[r, c])) for r, c in one_to_one(iou, iou >= threshold)]


def match_covering(pred: np.ndarray, gt: np.ndarray) -> list[tuple[int, int]]:
    """Tolerant one-to-one pairs: prediction covers ≥ 50 % of the GT box and is ≤ 4× its area."""
    pred = np.asarray(pred, dtype=np.float64).reshape(-1, 4)
    gt = np.asarray(gt, dtype=np.float64).reshape(-1, 4)
    cover = _intersection(pred, gt) / np.maximum(_area(gt)[None, :], 1e-12)
    small_enough = _area(pred)[:, None] <= COVER_MAX_AREA_RATIO * _area(gt)[None, :]
    return one_to_one(cover, (cover >= COVER_THRESHOLD) & small_enough)


def size_bin(area: float) -> str:
    for name, upper in SIZE_BINS:
        if area < upper:
            return name
    return SIZE_BINS[-1][0]


def prediction_mask(
    boxes: Sequence[Sequence[float]], polygons: Sequence[Sequence[Sequence[int]]], image_size: tuple[int, int]
) -> np.ndarray:
    """Boolean H×W union of region polygons (a region's box where it has no polygon of ≥ 3 points)."""
    import cv2

    w, h = image_size
    m = np.zeros((h, w), np.uint8)
    for i, b in enumerate(boxes):
        poly = polygons[i] if i < len(polygons) else []
        if poly is not None and len(poly) >= 3:
            cv2.fillPoly(m, [np.asarray(poly, dtype=np.int32).reshape(-1, 1, 2)], 1)
        else:
            x0, y0, x1, y1 = (int(round(v)) for v in b)
            m[max(0, y0):max(0, y1), max(0, x0):max(0, x1)] = 1
    return m.astype(bool)


@dataclass
class FrameScore:
    """Everything the summaries need about one scored frame."""

    frame: str
    group: str
    n_pred: int
    n_gt: int
    tp: int
    pairs: list[tuple[int, int, float]]
    tolerant_tp: int
    gt_kinds: list[str]
    gt_size_bins: list[str]
    gt_size_labels: list[str | None]
    gt_paired: list[bool]
    pred_kinds: list[str] = field(default_factory=list)  # the regions' kinds (added / missing), when known
    pixel: tuple[int, int, int] | None = None  # (|P∩G|, |P|, |G|) where masks exist
    compared: bool = True  # False: cannot_compare — an empty prediction for P/R, never a correct frame
    tags: dict[str, str] = field(default_factory=dict)

    @property
    def fp(self) -> int:
        return self.n_pred - self.tp

    @property
    def fn(self) -> int:
        return self.n_gt - self.tp

    @property
    def change_free(self) -> bool:
        return self.n_gt == 0

    @property
    def correct(self) -> bool:
        """The paper's frame rule (``DEFINITIONS["frame accuracy"]``); a refused frame is never correct."""
        if not self.compared:
            return False
        return self.n_pred == 0 if self.change_free else self.tp >= 1

    @property
    def strict_correct(self) -> bool:
        """Every GT object paired and no false region (``DEFINITIONS["strict frame accuracy"]``)."""
        return self.compared and self.fp == 0 and self.fn == 0


def score_frame(
    frame: str,
    pred_boxes: Sequence[Sequence[float]],
    gt_boxes: Sequence[Sequence[float]],
    gt_kinds: Sequence[str | None] = (),
    gt_size_labels: Sequence[str | None] = (),
    image_size: tuple[int, int] | None = None,
    pred_polygons: Sequence[Sequence[Sequence[int]]] = (),
    gt_masks: Sequence[np.ndarray | None] | None = None,
    group: str = "",
    compared: bool = True,
    tags: dict[str, str] | None = None,
    pred_kinds: Sequence[str] = (),
) -> FrameScore:
    """Score one frame. ``gt_masks`` (one per GT box, or ``None``) enables the pixel score when all exist;
    ``pred_kinds`` (one per predicted box) the "kind right" score."""
    pred = np.asarray(pred_boxes, dtype=np.float64).reshape(-1, 4)
    gt = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 4)
    pairs = match_boxes(pred, gt)
    paired = [False] * len(gt)
    for _, g, _ in pairs:
        paired[g] = True
    pixel = None
    if image_size is not None and gt_masks is not None and all(m is not None for m in gt_masks):
        w, h = image_size
        g_mask = np.zeros((h, w), bool)
        for m in gt_masks:
            g_mask |= m  # type: ignore[operator]
        p_mask = prediction_mask(pred.tolist(), list(pred_polygons), image_size)
        pixel = (int((p_mask & g_mask).sum()), int(p_mask.sum()), int(g_mask.sum()))
    kinds = [k or "unknown" for k in gt_kinds] if gt_kinds else ["unknown"] * len(gt)
    labels = list(gt_size_labels) if gt_size_labels else [None] * len(gt)
    return FrameScore(
        frame=frame, group=group, n_pred=len(pred), n_gt=len(gt), tp=len(pairs), pairs=pairs,
        tolerant_tp=len(match_covering(pred, gt)), gt_kinds=kinds,
        gt_size_bins=[size_bin(float(a)) for a in _area(gt)], gt_size_labels=labels, gt_paired=paired,
        pred_kinds=list(pred_kinds), pixel=pixel, compared=compared, tags=dict(tags or {}),
    )


def _prf(tp: int, fp: int, fn: int) -> dict[str, float]:
    p = tp / (tp + fp) if tp + fp else 0.0
    r = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * p * r / (p + r) if p + r else 0.0
    return {"precision": p, "recall": r, "f1": f1, "tp": tp, "fp": fp, "fn": fn}


def _recall_by(scores: Sequence[FrameScore], attr: str) -> dict[str, dict[str, float]]:
    hit: dict[str, int] = defaultdict(int)
    tot: dict[str, int] = defaultdict(int)
    for s in scores:
        for key, ok in zip(getattr(s, attr), s.gt_paired, strict=True):
            if key is None:
                continue
            tot[str(key)] += 1
            hit[str(key)] += int(ok)
    return {k: {"recall": hit[k] / tot[k], "n": tot[k]} for k in sorted(tot)}


KIND_OF_REGION = {"added": "added", "removed": "missing"}  # GT kind → the region kind that says it


def kind_right(scores: Sequence[FrameScore]) -> dict[str, Any]:
    """``DEFINITIONS["kind right"]``: how often a found added / removed object is reported as such."""
    n = right = 0
    wrong: dict[str, int] = defaultdict(int)
    for s in scores:
        if len(s.pred_kinds) != s.n_pred:
            continue
        for p, g, _ in s.pairs:
            want = KIND_OF_REGION.get(s.gt_kinds[g])
            if want is None:
                continue
            n += 1
            if s.pred_kinds[p] == want:
                right += 1
            else:
                wrong[f"{s.gt_kinds[g]} reported {s.pred_kinds[p]}"] += 1
    return {"share": right / n if n else None, "right": right, "n": n, "wrong": dict(sorted(wrong.items()))}


def summarize(scores: Sequence[FrameScore], by_group: bool = True) -> dict[str, Any]:
    """Aggregate frame scores into the numbers of ``DEFINITIONS`` (micro over frames)."""
    tp = sum(s.tp for s in scores)
    fp = sum(s.fp for s in scores)
    fn = sum(s.fn for s in scores)
    ttp = sum(s.tolerant_tp for s in scores)
    n_pred = sum(s.n_pred for s in scores)
    n_gt = sum(s.n_gt for s in scores)
    free = [s for s in scores if s.change_free]
    changed = [s for s in scores if not s.change_free]
    px = [s.pixel for s in scores if s.pixel is not None]
    inter, p_area, g_area = (sum(v[i] for v in px) for i in range(3)) if px else (0, 0, 0)
    union = p_area + g_area - inter
    out: dict[str, Any] = {
        "frames": len(scores),
        "frames_with_changes": len(changed),
        "change_free_frames": len(free),
        "cannot_compare_frames": sum(not s.compared for s in scores),
        "cannot_compare_with_changes": sum(not s.compared for s in changed),
        "cannot_compare_change_free": sum(not s.compared for s in free),
        "object": _prf(tp, fp, fn),
        "tolerant": _prf(ttp, n_pred - ttp, n_gt - ttp),
        "frame_accuracy": (sum(s.correct for s in scores) / len(scores)) if scores else 0.0,
        "frame_accuracy_strict": (sum(s.strict_correct for s in scores) / len(scores)) if scores else 0.0,
        "false_regions_per_frame": fp / len(scores) if scores else None,
        "frame_accuracy_changed": (sum(s.correct for s in changed) / len(changed)) if changed else None,
        "frame_accuracy_change_free": (sum(s.correct for s in free) / len(free)) if free else None,
        "false_alarms_per_change_free_frame": (sum(s.n_pred for s in free) / len(free)) if free else None,
        "change_free_frames_with_alarm": (sum(s.n_pred > 0 for s in free) / len(free)) if free else None,
        "predictions_per_frame": n_pred / len(scores) if scores else 0.0,
        "pixel": {
            "frames": len(px),
            "iou": inter / union if union else None,
            "f1": 2 * inter / (p_area + g_area) if p_area + g_area else None,
        },
        "recall_by_kind": _recall_by(scores, "gt_kinds"),
        "kind_right": kind_right(scores),
        "recall_by_size": _recall_by(scores, "gt_size_bins"),
        "recall_by_size_label": _recall_by(scores, "gt_size_labels"),
    }
    if by_group:
        groups: dict[str, list[FrameScore]] = defaultdict(list)
        for s in scores:
            groups[s.group].append(s)
        tagged: dict[str, dict[str, list[FrameScore]]] = defaultdict(lambda: defaultdict(list))
        for s in scores:
            for k, v in s.tags.items():
                tagged[k][v].append(s)
        out["by_group"] = {g: _brief(v) for g, v in sorted(groups.items())} if len(groups) > 1 else {}
        out["by_tag"] = {k: {v: _brief(ss) for v, ss in sorted(vals.items())} for k, vals in sorted(tagged.items())}
    return out


def _brief(scores: Sequence[FrameScore]) -> dict[str, Any]:
    s = summarize(scores, by_group=False)
    return {
        "frames": s["frames"], "f1": s["object"]["f1"], "precision": s["object"]["precision"],
        "recall": s["object"]["recall"], "frame_accuracy": s["frame_accuracy"],
        "false_regions_per_frame": s["false_regions_per_frame"],
        "false_alarms_per_change_free_frame": s["false_alarms_per_change_free_frame"],
        "cannot_compare_frames": s["cannot_compare_frames"],
    }
