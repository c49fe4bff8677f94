"""Self-calibration per camera (the paper's method): the match threshold Δ and DBSCAN's eps.

**Δ.** For N clean pairs and each Δ in 0.0, 0.1, …, 0.9: keep the matches above Δ, take the displacement
length ``d = ‖kp_ref[i] − kp_query[j]‖`` of each, and score the pair with ``cv / mp`` — the coefficient of
variation of the displacements (σ/μ: small when every match moves the same way, as the true matches of a
horizontal shift do) divided by the number of matches mp. The curve is the mean score over the usable
pairs (min/max over pairs kept as the band of the paper's figure); Δ* is its knee, found by Kneedle
exactly as the paper uses it (``find_knee``: ``curve="convex", direction="increasing", online=False``, over
the whole sweep; the paper's three published curves give its 0.6 / 0.5 / 0.5). A curve that cannot hold a
knee — flat within ``FLAT_REL``, a range within ``NOISE_SE`` standard errors of the pairs' scatter, or not
rising — falls back to the backend's default Δ, and ``Calibration.fallback`` says why. A steep falling
start (``DIP_REL``: a backend whose Δ = 0 keeps every wrong match, e.g. SIFT's ``1 − ratio``) is skipped
and recorded in ``knee_from``.

**Which pairs** (``choose_pairs``, measured by ``benchmarks/calibration_pairs.py`` on real frames, see
BENCHMARKS.md "Self-calibration"):
1. clean-run pairs whose relative pose is a sideways translation or a pure yaw (``pair_motion``), when at
   least ``MIN_PAIRS`` qualify — the paper's "image pairs with a horizontal shift";
2. otherwise frames i, i + 1 of the clean run. Neither the real robot run (ObChange LivingArea, 6 views)
   nor the simulator's runs (the robot drives forward) has a single pose-chosen pair, so this is what
   robots' runs get; on real frames its knee does separate right from wrong matches (TUM fr3, XFeat +
   LighterGlue: match precision 0.904 at Δ = 0 → 0.979 at Δ* = 0.6; SIFT 0.714 → 0.995).
Exact synthetic shifts of one frame (``synthetic_shift``: every correct match moves by the same vector)
were measured and are not used: both images share the same pixels, so there are almost no wrong matches
(precision 0.94–1.0 at Δ = 0) and the curve has no knee (noise for XFeat, falling for SIFT). A user's own
pairs (``fleetwatch calibrate PAIRS``) are used as given.

**eps** (``calibrate_eps``): once per camera, the mean of the clean frames' k-distance knees (k = minPts),
as the paper's Algorithm 1 does ("average Eps … for some random images"), stored in the calibration file
beside Δ and used for every frame of the camera. Recomputed per frame from the query's own unmatched
points, the knee found more clusters — all false — on change-free simulated pairs (per pair: ORB 4.8 vs 0.0,
XFeat + LighterGlue 8.2 vs 3.3, SIFT 2.3 vs 2.0; ``benchmarks/calibration_eps.py``).

**Which comparison method** (``check_method``): the default preset's parallax method was built for real
revisits and verifies every region against strict cues; the homography method (one plane, a thresholded
photometric change map) finds far more where one plane and the colours explain the scene (the simulator:
F1 0.540 against 0.307) and floods the operator where they do not (real rooms: 3.9 false alarms per
change-free frame, 5 per TUM pair). Which case a camera is in shows on its clean run, which holds no change
by construction: the homography method compares pairs of clean-run frames a revisit's baseline apart
(``method_pairs``) at the calibrated Δ, and every region it reports there is false. At most
``METHOD_MAX_FALSE`` per pair over at least ``METHOD_MIN_PAIRS`` compared pairs → this camera takes the
homography method, else the preset's (BENCHMARKS.md "Which method, from the clean run"). Not Δ's
pose-chosen pairs: a pure yaw is a homography whatever the scene, so it cannot show parallax; not frames
i, i + 1 either, whose baseline is the recording rate's.

One ``match`` per pair at Δ = 0, thresholded for every Δ (the Matches contract): a sweep costs one
matching pass per pair. The file format is ``Calibration`` (version 3; versions 1 (Δ only) and 2 are read).
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from detector.features import Backend, Features

log = logging.getLogger(__name__)

DELTAS = np.round(np.arange(0.0, 1.0, 0.1), 1)
"""The paper's sweep: Δ = 0.0 … 0.9 in steps of 0.1 (10 values)."""

MIN_MATCHES = 3  # a pair's score at one Δ needs this many matches (σ of fewer says nothing)
MIN_PAIRS = 2  # fewer usable pairs → fallback Δ


class CalibrationError(ValueError):
    """A calibration that cannot be computed or a calibration file that cannot be read."""


class Calibration(msgspec.Struct):
    """The result of self-calibration for one camera + backend, stored as JSON."""

    camera: str
    backend: str
    backend_settings: dict
    deltas: list[float]
    curve: list[float | None]  # mean cv/mp over usable pairs per Δ; None where no pair had ≥ 3 matches
    band_min: list[float | None]
    band_max: list[float | None]
    delta: float  # Δ*, the threshold to use
    n_pairs: int  # usable pairs
    fallback: str = ""  # why Δ is the backend's default instead of the knee (empty when the knee was found)
    version: int = 3  # 1: Δ only; 2: + the knee's search start, DBSCAN eps, the pairs used; 3: + the method
    knee_from: float = 0.0  # Δ where the knee search started (> 0 after a falling start, ``search_start``)
    pair_rule: str = ""  # how the pairs were chosen (e.g. "sideways/yaw by pose", "consecutive frames")
    pairs: list[str] = []  # the usable pairs (the curve's), "ref → query" names
    eps: float | None = None  # DBSCAN eps for this camera, px (None in version-1 files: the pipeline then
    # takes the reference frame's k-distance knee, ``HomographyMethod._cluster_regions``)
    eps_per_image: list[float] = []  # the per-image k-distance knees eps averages
    eps_min_pts: int = 5  # k of the k-distance (DBSCAN minPts)
    eps_fallback: str = ""  # why eps is EPS_FALLBACK_PX (empty when calibrated)
    method: str = ""  # comparison method for this camera from ``check_method`` ("" = the preset's own)
    method_false: float | None = None  # false regions per clean pair of the homography method (None: not run)
    method_pairs: int = 0  # clean pairs the homography method could compare
    method_why: str = ""  # the check's outcome, in words


CALIBRATION_VERSION = 3


def default_delta(backend: Backend | str) -> float:
    """The backend's documented default threshold, used when calibration cannot find a knee."""
    from detector.features import BACKENDS

    name = backend.name if isinstance(backend, Backend) else backend
    if name not in BACKENDS:
        raise CalibrationError(f"unknown backend {name!r} (valid: {', '.join(BACKENDS)})")
    return BACKENDS[name].default_delta


def pair_scores(ref: Features, query: Features, matches, deltas: np.ndarray = DELTAS) -> np.ndarray:
    """``cv / mp`` of one pair for each Δ (NaN where fewer than ``MIN_MATCHES`` matches survive)."""
    out = np.full(len(deltas), np.nan)
    for k, d in enumerate(deltas):
        m = matches.above(float(d))
        if len(m) < MIN_MATCHES:
            continue
        dist = np.linalg.norm(ref.keypoints[m.ref] - query.keypoints[m.query], axis=1).astype(np.float64)
        mu = dist.mean()
        if mu <= 1e-9:
            continue  # no displacement: not a shifted pair
        out[k] = (dist.std() / mu) / len(m)
    return out


FLAT_REL = 0.02
"""A curve whose range (max − min) is below this share of its median level is flat: no knee. Adding or
removing one match out of ~50 moves cv/mp by ~2 %, so a smaller range is below what the score can resolve."""

DIP_REL = 0.1
"""A start that falls by more than this share of the curve's minimum is not part of the paper's curve: it is
a backend whose Δ = 0 keeps every wrong match (SIFT's ``1 − ratio``); the knee is then sought from the
minimum on, and the calibration says so. The paper's own curves dip by at most 2.7 % (searched whole)."""

NOISE_SE = 2.0
"""With per-pair scores: a curve whose range is below this many standard errors of the mean (over pairs,
averaged over Δ) is noise, not a bend."""


def curve_shape(curve: Sequence[float], rows: np.ndarray | None = None) -> str:
    """Why the curve cannot hold a knee (``""`` when it can): too short, flat, noisy or not rising.

    ``rows`` (pairs × Δ, NaN where a pair had too few matches) gives the noise level; without it only the
    relative range is checked.
    """
    y = np.asarray(curve, float)
    y = y[np.isfinite(y)]
    if len(y) < 3:
        return f"the score curve has {len(y)} defined point(s) (need 3)"
    level = float(np.median(np.abs(y)))
    span = float(y.max() - y.min())
    if level <= 0 or span <= FLAT_REL * level:
        return f"the score curve is flat (range {span:.3g} ≤ {FLAT_REL:.0%} of its level {level:.3g})"
    if rows is not None and len(rows) >= 2:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            n = np.isfinite(rows).sum(axis=0)
            se = np.nanstd(rows, axis=0, ddof=1) / np.sqrt(np.maximum(n, 1))
        se = se[(n >= 2) & np.isfinite(se)]
        if len(se) and span <= NOISE_SE * float(se.mean()):
            return (f"the score curve is noise (range {span:.3g} ≤ {NOISE_SE:g} standard errors "
                    f"{float(se.mean()):.3g} over pairs)")
    y = y[search_start(y):]
    if len(y) < 3:
        return "the score curve does not rise (fewer than 3 points after its falling start)"
    if y[-1] <= y[0] + FLAT_REL * level:
        return "the score curve does not rise (its end is not above its start)"
    return ""


def search_start(curve: Sequence[float]) -> int:
    """Index where the knee search starts: 0, or the minimum when the curve first falls by > ``DIP_REL``."""
    y = np.asarray(curve, float)
    if not len(y) or not np.isfinite(y).all():
        raise CalibrationError("search_start needs a curve of finite values")
    low = int(np.argmin(y))
    return low if y[:low + 1].max() > (1 + DIP_REL) * y[low] else 0


def find_knee(deltas: Sequence[float], curve: Sequence[float]) -> float | None:
    """The Δ where the rising curve bends (Kneedle over the whole sweep), or None.

    Kneedle exactly as the paper uses it: ``kneed.KneeLocator(curve="convex", direction="increasing",
    online=False)`` with kneed's defaults (S = 1, ``interp1d``), over every defined point of the sweep.
    - ``convex``/``increasing``: cv/mp rises slowly while Δ only removes wrong matches, then steeply once
      it removes the true ones and mp collapses; the knee is where the steep part begins.
    - ``online=False``: the *first* knee, where the rise begins. Online mode may move the knee to a later
      bend made of the last few matches. (On the paper's three published curves both give 0.6 / 0.5 / 0.5,
      ``tests/test_calibrate.py``; searching only between the curve's minimum and maximum gave 0.7 for the
      third.)
    A falling start of more than ``DIP_REL`` is skipped (``search_start``). Curves that cannot hold a
    knee (``curve_shape``) give None.
    """
    from kneed import KneeLocator

    x = np.asarray(deltas, float)
    y = np.asarray(curve, float)
    if len(x) != len(y):
        raise CalibrationError(f"{len(x)} Δ values but {len(y)} curve values")
    ok = np.isfinite(y)
    x, y = x[ok], y[ok]
    if curve_shape(y):
        return None
    k0 = search_start(y)
    x, y = x[k0:], y[k0:]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # kneed warns "no knee/elbow found"; we report it ourselves
        knee = KneeLocator(x, y, curve="convex", direction="increasing", online=False).knee
    return None if knee is None else float(np.round(knee, 3))


# ------------------------------------------------------------------------------------ which method

METHOD_MAX_FALSE = 0.5  # homography method's false regions per clean pair at most: issue 8's target for
# change-free frames (≤ 0.5 false alarms each). Measured (BENCHMARKS.md): 0.17 / 0.33 / 0.75 on the simulator's
# plant / warehouse / office sites, 4.50 on the TUM office frames; the ObChange clean run has no pair a revisit apart
METHOD_MIN_PAIRS = 3  # clean pairs it must have compared for the figure to mean anything
METHOD_BASELINE_M = (0.1, 0.3)  # the check's pairs: the first later frame ≥ 0.1 m away, if within 0.3 m
METHOD_MAX_ROT_DEG = 10.0  # … and turned by at most this


class MethodCheck(msgspec.Struct, frozen=True):
    """The outcome of ``check_method`` for one camera."""

    method: str  # "homography" or "" (the preset's own)
    false_per_pair: float | None  # regions per compared clean pair (all false); None when none compared
    pairs: int  # clean pairs compared
    why: str


def check_method(compare: Callable[[Any, Any], Any], pairs: Iterable[tuple[Any, Any]],
                 max_false: float = METHOD_MAX_FALSE, min_pairs: int = METHOD_MIN_PAIRS,
                 workers: int = 1) -> MethodCheck:
    """Run the homography method over clean pairs and choose it when it stays quiet (module docstring).

    ``compare(a, b)`` compares pair member ``b`` with reference ``a`` by the homography method at the
    camera's calibrated Δ and returns its ``Report``; a pair it cannot compare (no overlap) is not counted,
    and one that raises is skipped with a log line (the calibration of Δ stands either way). ``workers`` > 1
    compares that many pairs at once in threads (the store's first start: one torch thread per core)."""

    def one(pair: tuple[Any, Any]) -> Any:
        try:
            return compare(*pair)
        except Exception as e:  # noqa: BLE001 - a bad pair must not cost the camera its calibration
            log.warning("method check: pair skipped: %s", e)
            return None

    if workers > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(workers, thread_name_prefix="method-check") as ex:
            reports = list(ex.map(one, pairs))
    else:
        reports = [one(p) for p in pairs]
    ok = [r for r in reports if getattr(r, "status", "") == "ok"]
    n, regions = len(ok), sum(len(r.regions) for r in ok)
    if n < min_pairs:
        return MethodCheck("", None, n, f"the homography method compared {n} clean pair(s) (< {min_pairs}): "
                                        "the preset's method")
    rate = regions / n
    if rate <= max_false:
        return MethodCheck("homography", rate, n, f"the homography method reported {rate:.2f} false regions per "
                                                  f"clean pair over {n} (≤ {max_false:g}): it is used")
    return MethodCheck("", rate, n, f"the homography method reported {rate:.2f} false regions per clean pair over "
                                    f"{n} (> {max_false:g}): the preset's method")


def switches_method(pipeline: Any) -> bool:
    """Whether ``pipeline``'s method is one the check may switch: only the parallax method (the default
    preset's); the homography method has nothing to switch to and the ``paper`` preset stays the paper's."""
    return getattr(pipeline, "conf", {}).get("method") == "parallax"


def check_camera_method(pipeline: Any, pairs: Sequence[tuple[Any, Any]], rule: str,
                        load: Callable[[Any], tuple[Any, Any]], delta: float, eps: float | None,
                        workers: int = 1) -> MethodCheck:
    """``check_method`` for a camera, as the store, ``fleetwatch eval`` and ``fleetwatch calibrate`` run it:
    ``pairs`` of clean frames (``method_pairs``, chosen by ``rule``, named in ``why``), each member turned
    into (image, features) by ``load``, compared by ``pipeline``'s homography method at the camera's Δ and
    eps, as its frames will be."""

    def compare(a: Any, b: Any) -> Any:
        (ia, fa), (ib, fb) = load(a), load(b)
        return pipeline.compare(ia, ib, fa, fb, delta=delta, eps=eps, method="homography")

    chk = check_method(compare, pairs, workers=workers)
    return msgspec.structs.replace(chk, why=f"{chk.why} ({rule})")


def method_pairs(poses: Sequence[Any], n: int, usable: Sequence[bool] | None = None,
                 groups: Sequence[Any] | None = None) -> tuple[list[tuple[int, int]], str]:
    """The method check's clean pairs, and how they were chosen: a revisit's baseline, not the frame rate's.

    With poses: for each frame, the first later frame of its sequence (within ``PAIR_MAX_GAP``) whose camera
    centre is at least ``METHOD_BASELINE_M[0]`` away, kept when it is within ``METHOD_BASELINE_M[1]`` and
    turned by at most ``METHOD_MAX_ROT_DEG`` — the scale at which a revisit differs from its nearest
    reference (ObChange's revisits: 0–0.15 m; the simulator's: 0.15–0.3 m path offsets). Frames i, i + 1
    would make the check depend on the recording rate: at 20 Hz and 0.5 m/s they are 2.5 cm apart, where
    one homography explains any room. ``n`` pairs at most, spread over the run. Without poses: frames i,
    i + 1 (``consecutive_pairs``)."""
    ok = list(usable) if usable is not None else [True] * len(poses)
    if all(p is None for p in poses):
        return consecutive_pairs(len(poses), n, 1, ok, groups), "pairs of frames i, i+1 (no poses)"
    lo, hi = METHOD_BASELINE_M
    cand = []
    for i, a in enumerate(poses):
        if a is None or not ok[i]:
            continue
        for j in range(i + 1, min(len(poses), i + 1 + PAIR_MAX_GAP)):
            b = poses[j]
            if b is None or not ok[j] or (groups is not None and groups[j] != groups[i]):
                continue
            d = float(np.linalg.norm(np.asarray(b.t) - np.asarray(a.t)))
            if d >= lo:
                turn = float(np.degrees((a.rotation.inv() * b.rotation).magnitude()))
                if d <= hi and turn <= METHOD_MAX_ROT_DEG:
                    cand.append((i, j))
                break
    if n > 0 and len(cand) > n:
        idx = np.unique(np.linspace(0, len(cand) - 1, n).round().astype(int))
        cand = [cand[k] for k in idx]
    return cand, f"pairs of clean frames {lo:g}–{hi:g} m apart (a revisit's baseline)"


def with_method(cal: Calibration, check: MethodCheck) -> Calibration:
    """``cal`` with the outcome of ``check_method`` recorded."""
    return msgspec.structs.replace(cal, method=check.method, method_false=check.false_per_pair,
                                   method_pairs=check.pairs, method_why=check.why)


# --------------------------------------------------------------------------------- shifted pairs by pose

SIDEWAYS_RATIO = 2.0  # sideways pair: |t_x| ≥ this × the rest of the translation (camera frame)
SIDEWAYS_MAX_ROT_DEG = 5.0  # … and the view turns by at most this
SIDEWAYS_BASELINE_M = (0.02, 0.5)  # … over a baseline in this range (m)
YAW_UP_COS = float(np.cos(np.radians(15.0)))  # yaw pair: rotation axis within 15° of the world's up axis
YAW_DEG = (2.0, 20.0)  # … turning by this much (a third of a 60° field of view at most)
YAW_MAX_BASELINE_M = 0.1  # … while the camera centre moves at most this (a camera off the turning axis)
PAIR_MAX_GAP = 30  # frames between the two members of a candidate pair


class PairMotion(msgspec.Struct, frozen=True):
    """Relative motion of frame ``j`` seen from frame ``i`` (camera frame of ``i``: x right, y down, z ahead)."""

    i: int
    j: int
    t: tuple[float, float, float]  # centre of j in i's camera frame, m
    rot_deg: float  # angle between the two orientations
    up_cos: float  # |cos| between the rotation axis and the world's up axis
    kind: str  # "sideways" | "yaw" | "" (not a shifted pair)


def pair_motion(i: int, j: int, a: Any, b: Any, up: Sequence[float] = (0.0, 0.0, 1.0)) -> PairMotion:
    """Classify the relative camera pose of two clean-run frames (``fleet.geometry.Pose``, camera in map)."""
    t = a.rotation.inv().apply(b.t - a.t)
    rv = (a.rotation.inv() * b.rotation).as_rotvec()
    ang = float(np.degrees(np.linalg.norm(rv)))
    axis_world = a.rotation.apply(rv) / max(float(np.linalg.norm(rv)), 1e-12)
    up_cos = abs(float(np.dot(axis_world, np.asarray(up, float) / np.linalg.norm(up))))
    base = float(np.linalg.norm(t))
    kind = ""
    if (ang <= SIDEWAYS_MAX_ROT_DEG and SIDEWAYS_BASELINE_M[0] <= base <= SIDEWAYS_BASELINE_M[1]
            and abs(t[0]) >= SIDEWAYS_RATIO * float(np.hypot(t[1], t[2]))):
        kind = "sideways"
    elif YAW_DEG[0] <= ang <= YAW_DEG[1] and up_cos >= YAW_UP_COS and base <= YAW_MAX_BASELINE_M:
        kind = "yaw"
    return PairMotion(i, j, (float(t[0]), float(t[1]), float(t[2])), ang, up_cos, kind)


def shift_pairs_by_pose(poses: Sequence[Any], n: int, max_gap: int = PAIR_MAX_GAP,
                        groups: Sequence[Any] | None = None) -> list[PairMotion]:
    """Up to ``n`` clean-run pairs whose relative pose is a sideways translation or a pure yaw.

    ``poses``: the camera pose of each frame (``None`` where unknown), in run order; ``groups`` (one label
    per frame, e.g. the robot) keeps pairs within one sequence. Candidates are pairs at most ``max_gap``
    frames apart; the ones that qualify (``pair_motion``) are spread over the run.
    """
    out = []
    for i, a in enumerate(poses):
        if a is None:
            continue
        for j in range(i + 1, min(len(poses), i + 1 + max_gap)):
            if poses[j] is None or (groups is not None and groups[j] != groups[i]):
                continue
            m = pair_motion(i, j, a, poses[j])
            if m.kind:
                out.append(m)
    if n > 0 and len(out) > n:
        idx = np.unique(np.linspace(0, len(out) - 1, n).round().astype(int))
        out = [out[k] for k in idx]
    return out


def choose_pairs(poses: Sequence[Any], n: int, step: int = 1, usable: Sequence[bool] | None = None,
                 groups: Sequence[Any] | None = None) -> tuple[list[tuple[int, int]], str]:
    """The calibration pairs of a clean run by the documented rule, and the rule's name.

    1. Pairs whose relative pose is a sideways translation or a pure yaw (``shift_pairs_by_pose``), when at
       least ``MIN_PAIRS`` qualify: the paper's horizontally shifted pairs.
    2. Otherwise frames ``i, i + step`` of the run (real small-baseline pairs). Measured on real frames
       (``benchmarks/calibration_pairs.py``): their knee raises match precision (TUM, XFeat +
       LighterGlue: 0.904 at Δ = 0 → 0.979 at Δ* = 0.6), while exact synthetic shifts of one frame have
       almost no wrong matches to separate and their curve has no knee; and neither a robot's clean run
       (ObChange) nor the simulator's has pose-chosen shifted pairs, since ground robots drive forward.
    ``usable[i]`` False drops frame i (no image or pose); ``groups`` keeps pairs within one sequence.
    """
    ok = list(usable) if usable is not None else [True] * len(poses)
    chosen = shift_pairs_by_pose([p if ok[i] else None for i, p in enumerate(poses)], n, groups=groups)
    if len(chosen) >= MIN_PAIRS:
        kinds = sorted({m.kind for m in chosen})
        return [(m.i, m.j) for m in chosen], f"pairs chosen by pose ({'/'.join(kinds)}: the paper's shifted pairs)"
    step = max(1, int(step))
    cand = consecutive_pairs(len(poses), n, step, ok, groups)
    why = "no pose" if all(p is None for p in poses) else f"{len(chosen)} pose-chosen shifted pair(s)"
    return cand, f"pairs of frames i, i+{step} of the clean run ({why}; real small-baseline pairs)"


def consecutive_pairs(n_frames: int, n: int, step: int = 1, usable: Sequence[bool] | None = None,
                      groups: Sequence[Any] | None = None) -> list[tuple[int, int]]:
    """Up to ``n`` pairs of frames ``i, i + step`` spread over a run of ``n_frames`` (``usable``: frames that
    have an image; ``groups``: pairs stay within one sequence). ``choose_pairs``' second rule, and the
    method check's pairs where there are no poses (``method_pairs``)."""
    ok = list(usable) if usable is not None else [True] * n_frames
    step = max(1, int(step))
    cand = [(i, i + step) for i in range(n_frames - step) if ok[i] and ok[i + step]
            and (groups is None or groups[i] == groups[i + step])]
    if n > 0 and len(cand) > n:
        idx = np.unique(np.linspace(0, len(cand) - 1, n).round().astype(int))
        cand = [cand[k] for k in idx]
    return cand


SHIFTS_PX = (4, 8, 16, 32)
"""Offsets of the synthetic shifts (a few to tens of pixels), cycled over the frames."""


def synthetic_shift(image: np.ndarray, shift: int) -> tuple[np.ndarray, np.ndarray]:
    """Two crops of one frame offset sideways by ``shift`` px: every correct match moves by exactly −shift."""
    if not isinstance(image, np.ndarray) or image.ndim not in (2, 3):
        raise CalibrationError(f"synthetic_shift needs an image array, got {type(image).__name__}")
    w = image.shape[1]
    if not 0 < shift < w // 2:
        raise CalibrationError(f"shift {shift} px must be in (0, {w // 2}) for a {w} px wide image")
    return np.ascontiguousarray(image[:, : w - shift]), np.ascontiguousarray(image[:, shift:])


def calibrate(
    backend: Backend,
    pairs: Iterable[tuple[np.ndarray | Features, np.ndarray | Features]],
    camera: str,
    deltas: np.ndarray = DELTAS,
    progress: bool = False,
    total: int | None = None,
    pair_names: Sequence[str] = (),
    pair_rule: str = "",
    min_pts: int = 5,
) -> Calibration:
    """Self-calibrate Δ and DBSCAN's eps for ``camera`` from clean pairs (images or ``Features``).

    ``pair_names`` (one per given pair) and ``pair_rule`` say which pairs and why; the usable ones are
    recorded in ``Calibration.pairs``. eps comes from the pairs' own clean frames (``calibrate_eps``, each
    frame once). Fallback (recorded in
    ``Calibration.fallback``, with a warning): fewer than 2 usable pairs, or a curve that cannot hold a
    knee (``curve_shape``) or has none → the backend's default Δ (``default_delta``).
    """
    rows = []
    used: list[str] = []  # names of the usable pairs
    seen: dict[int, Features] = {}
    it = pairs
    if progress:
        from tqdm import tqdm

        it = tqdm(pairs, total=total, desc=f"calibrate {camera}", unit="pair")
    n_seen = 0
    for a, b in it:
        n_seen += 1
        fa = a if isinstance(a, Features) else backend.extract(a)
        fb = b if isinstance(b, Features) else backend.extract(b)
        seen.setdefault(id(a), fa)
        seen.setdefault(id(b), fb)
        matches = backend.match(fa, fb)
        s = pair_scores(fa, fb, matches, deltas)
        if np.isfinite(s).sum() < 2:
            log.info("pair %d unusable: %d matches at Δ=0", n_seen, len(matches))
            continue
        rows.append(s)
        if n_seen <= len(pair_names):
            used.append(pair_names[n_seen - 1])
    if n_seen == 0:
        raise CalibrationError("no frame pairs given")
    fallback = ""
    if len(rows) < MIN_PAIRS:
        fallback = f"only {len(rows)} usable pair(s) of {n_seen} (need {MIN_PAIRS})"
        arr = np.array(rows).reshape(-1, len(deltas)) if rows else np.full((1, len(deltas)), np.nan)
    else:
        arr = np.array(rows)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns
        curve = np.nanmean(arr, axis=0)
        lo = np.nanmin(arr, axis=0)
        hi = np.nanmax(arr, axis=0)
    delta = None
    knee_from = 0.0
    if not fallback:
        fallback = curve_shape(curve, arr)
        if not fallback:
            delta = find_knee(deltas, curve)
            fin = np.isfinite(curve)
            knee_from = float(np.asarray(deltas)[fin][search_start(curve[fin])])
            if delta is None:
                fallback = "Kneedle found no knee in the score curve (not convex)"
    if fallback:
        delta = default_delta(backend)
        warnings.warn(f"calibration of {camera!r}: {fallback}; using {backend.name}'s default Δ={delta}",
                      stacklevel=2)
        log.warning("calibration of %r: %s; using default Δ=%s", camera, fallback, delta)

    ecal = calibrate_eps(list(seen.values()), min_pts=min_pts)

    def lst(v: np.ndarray) -> list[float | None]:
        return [None if not np.isfinite(x) else float(x) for x in v]

    return Calibration(
        camera=camera,
        backend=backend.name,
        backend_settings=backend.settings(),
        deltas=[float(d) for d in deltas],
        curve=lst(curve),
        band_min=lst(lo),
        band_max=lst(hi),
        delta=float(delta),
        n_pairs=len(rows),
        fallback=fallback,
        knee_from=knee_from,
        pair_rule=pair_rule,
        pairs=used,
        eps=ecal.eps,
        eps_per_image=ecal.per_image,
        eps_min_pts=min_pts,
        eps_fallback=ecal.fallback,
    )


def save_calibration(cal: Calibration, path: str | Path) -> None:
    Path(path).write_bytes(msgspec.json.format(msgspec.json.encode(cal), indent=2))


def load_calibration(path: str | Path) -> Calibration:
    """Read a calibration file; a missing, unreadable or malformed file raises ``CalibrationError``."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise CalibrationError(f"cannot read calibration file {p}: {e.strerror or e}") from e
    try:
        cal = msgspec.json.decode(data, type=Calibration)
    except msgspec.DecodeError as e:
        raise CalibrationError(f"calibration file {p} is not a valid calibration: {e}") from e
    if not 0.0 <= cal.delta < 1.0:
        raise CalibrationError(f"calibration file {p}: delta {cal.delta} is outside [0, 1)")
    if not 1 <= cal.version <= CALIBRATION_VERSION:
        raise CalibrationError(f"calibration file {p}: version {cal.version} is not one this fleetwatch reads "
                               f"(1 … {CALIBRATION_VERSION}); recalibrate with `fleetwatch calibrate`")
    if cal.eps is not None and not cal.eps > 0:
        raise CalibrationError(f"calibration file {p}: eps {cal.eps} must be > 0 px")
    return cal


def plot_calibration(cal: Calibration, path: str | Path) -> None:
    """The paper's figure: mean cv/mp per Δ on a linear axis, the min/max band over pairs, the knee Δ*."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.array(cal.deltas)

    def arr(v: list[float | None]) -> np.ndarray:
        return np.array([np.nan if a is None else a for a in v], float)

    y = arr(cal.curve)
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    ax.fill_between(x, arr(cal.band_min), arr(cal.band_max), alpha=0.25, label="min–max over pairs")
    ax.plot(x, y, "o-", label=f"mean over {cal.n_pairs} pairs")
    if cal.fallback:
        ax.axvline(cal.delta, color="r", ls="--", label=f"Δ = {cal.delta:.2f} (fallback: no knee)")
    else:
        k = int(np.argmin(np.abs(x - cal.delta)))
        ax.plot([x[k]], [y[k]], "r*", ms=14, zorder=5, label=f"knee Δ* = {cal.delta:.2f}")
        ax.axvline(cal.delta, color="r", ls="--", lw=0.8)
        if cal.knee_from > 0:
            ax.axvspan(x[0], cal.knee_from, color="grey", alpha=0.1, label="falling start (not searched)")
    if np.isfinite(y).any():  # the band's extremes can dwarf the mean: frame the curve, as the paper does
        lo, hi = np.nanmin(y), np.nanmax(y)
        pad = 0.15 * (hi - lo) if hi > lo else 0.1 * abs(hi) + 1e-12
        ax.set_ylim(lo - pad, hi + pad)
    ax.set_xlabel("match threshold Δ")
    ax.set_ylabel("cv / mp (mean over pairs)")
    ax.set_title(f"self-calibration: {cal.camera} / {cal.backend}")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


EPS_FALLBACK_PX = 30.0
"""DBSCAN eps when no clean frame gives a k-distance knee (or no calibration is given), px."""


class EpsCalibration(msgspec.Struct, frozen=True):
    """DBSCAN eps of one camera: the mean of the per-image k-distance knees over clean-run frames."""

    eps: float  # px, what every frame of the camera uses
    per_image: list[float]  # knee of each image that had one, px
    n_images: int  # images looked at
    min_pts: int  # the k of the k-distance (= DBSCAN minPts)
    fallback: str = ""  # why eps is EPS_FALLBACK_PX (empty when calibrated)


def calibrate_eps(keypoint_sets: Iterable[np.ndarray | Features], min_pts: int = 5) -> EpsCalibration:
    """eps once per camera, as the paper's Algorithm 1 does ("average Eps … for some random images").

    Each clean frame's keypoints give one knee of the sorted k-distance curve (``kdistance_knee``, k =
    minPts); eps is their mean. Recomputing it per frame from that frame's unmatched points (what the
    paper does not do) puts the knee among the noise points themselves: more false clusters on
    change-free frames (module docstring).
    """
    knees, n = [], 0
    for pts in keypoint_sets:
        n += 1
        kp = pts.keypoints if isinstance(pts, Features) else pts
        e = kdistance_knee(kp, k=min_pts)
        if e is not None:
            knees.append(float(e))
    if n == 0:
        raise CalibrationError("no clean frames given to calibrate DBSCAN's eps")
    if not knees:
        why = f"no k-distance knee in any of {n} clean frame(s)"
        log.warning("DBSCAN eps: %s; using %g px", why, EPS_FALLBACK_PX)
        return EpsCalibration(EPS_FALLBACK_PX, [], n, min_pts, why)
    return EpsCalibration(float(np.mean(knees)), [round(v, 3) for v in knees], n, min_pts)


def kdistance_knee(points: np.ndarray, k: int = 5) -> float | None:
    """Knee of one image's sorted k-distance curve (px), or None (fewer than k + 2 points, or no knee)."""
    v = dbscan_eps(points, k=k, fallback=-1.0)
    return None if v < 0 else v


def dbscan_eps(points: np.ndarray, k: int = 5, fallback: float = 30.0) -> float:
    """DBSCAN eps from the knee of the sorted k-distance curve (distance to each point's k-th neighbour).

    The sorted k-distances rise slowly inside clusters and steeply for noise points: increasing convex,
    so the knee is where noise begins. Fewer than k + 2 points or no knee → ``fallback`` (px).
    kneed's ``online`` mode: offline it picks the most prominent knee, which on a curve with a long noise
    tail lies inside the tail (eps ≈ 150 px for clusters spaced 5 px); online it keeps the first bend.
    """
    from kneed import KneeLocator
    from sklearn.neighbors import NearestNeighbors

    pts = np.asarray(points, float).reshape(-1, 2)
    if len(pts) < k + 2:
        return float(fallback)
    dist, _ = NearestNeighbors(n_neighbors=k + 1).fit(pts).kneighbors(pts)
    kd = np.sort(dist[:, k])
    if np.ptp(kd) <= 1e-9:
        return float(fallback)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        knee = KneeLocator(np.arange(len(kd)), kd, curve="convex", direction="increasing", online=True).knee
    if knee is None or kd[int(knee)] <= 0:
        return float(fallback)
    return float(kd[int(knee)])
