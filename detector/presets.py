"""The settings of every comparison method and the presets that choose among them, checked by name.

``DEFAULT_CONF`` holds every setting with the reason for its value (and, where one was measured, the
BENCHMARKS.md section); ``PRESETS`` are the named starting points (``default``, ``homography``, ``paper``);
``resolve_conf`` merges a user's settings over a preset and checks them without building anything, so a
typo is refused before minutes of start-up (``fleetwatch up``). ``detector.pipeline`` runs the recipe.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from detector.regions import DEFAULT_CONF as REGIONS_CONF
from fleet.conf import ConfigError, merge_conf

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
    # planar for the comparison and the homography method runs instead (1.01 = never). 0.8, not 0.85: on
    # three sets at once the dev set F1 0.438 → 0.495 (four objects more, one false alarm on a change-free
    # frame), the simulator 0.555 → 0.572, the TUM parallax pairs unchanged (no record changed):
    # BENCHMARKS.md, "Which frames are planar"
    "planar_share": 0.8,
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
        # touching objects (two cups side by side): a changed component is split where it narrows to a neck
        # under this share of its parts' inscribed radius, when every part is compact (solidity ≥ neck_solid);
        # 0 = off. With regions.neck (the parallax method's): dev F1 0.495 → 0.538, simulator 0.572 → 0.573,
        # TUM pairs unchanged (BENCHMARKS.md, "Objects side by side")
        "neck": 0.6,
        "neck_solid": 0.85,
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


def resolve_conf(preset: str, conf: dict[str, Any] | None = None) -> dict[str, Any]:
    """``preset``'s settings with ``conf`` merged in and checked, building no backend: cheap enough to run
    before anything slow starts (``fleetwatch up`` does, so a typo is not found after minutes of start-up)."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r} (valid: {', '.join(PRESETS)})")
    out = merge_conf(merge_conf(DEFAULT_CONF, PRESETS[preset], f"preset {preset!r}"), conf, "pipeline")
    check_conf(out)
    return out


def check_conf(c: dict[str, Any]) -> None:
    """Every setting of ``c`` (a merged configuration) checked; a bad one raises ``ConfigError`` naming it."""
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
    if c["regions"]["neck_solid"] > 1:
        raise ConfigError(f"pipeline: regions.neck_solid must be in [0, 1], got {c['regions']['neck_solid']!r}")
    if c["regions"]["trim"] >= 1:  # a disk of the whole inscribed radius leaves at most the inscribed circle
        raise ConfigError(f"pipeline: regions.trim must be in [0, 1), got {c['regions']['trim']!r}")
    if c["regions"]["grow"] not in (0, 1):
        raise ConfigError(f"pipeline: regions.grow must be 0 (off) or 1 (on), got {c['regions']['grow']!r}")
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
    for k in ("threshold", "verify", "neck_solid"):
        if not (num(p[k]) and 0 <= p[k] <= 1):
            raise ConfigError(f"pipeline: photometric.{k} must be in [0, 1], got {p[k]!r}")
    for k in ("noise", "min_area", "min_points", "search", "chroma", "min_brightness", "verify_search", "close",
              "nested_ratio", "nested_min_frac", "nested_iou", "nested_min_points",
              "max_sliver", "nested_ring", "neck"):
        if not (num(p[k]) and p[k] >= 0):
            raise ConfigError(f"pipeline: photometric.{k} must be a number ≥ 0, got {p[k]!r}")
    for k in ("nested", "nested_same"):
        if not isinstance(p[k], bool):
            raise ConfigError(f"pipeline: photometric.{k} must be true or false, got {p[k]!r}")
