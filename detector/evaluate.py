"""Score the pipeline on a dataset with ground truth: ``fleetwatch eval DATASET``.

Runs mode works as a robot would: each query frame's reference is chosen *by camera pose* from the clean
reference run (``fleet.index.KeyframeIndex``, the paper's distance d and angle o limits), and Δ is
self-calibrated from the reference run's own consecutive frames (the paper's shifted pairs) — no ground
truth tunes anything. Pairs mode scores the given pairs. The output directory holds ``report.md`` (every
metric's definition beside its value, the trivial full-frame predictor's score, timings, memory, what
could not be compared and why, what could not be read), ``metrics.json``, ``frames.jsonl``, plots and
panels of the worst frames.
"""

from __future__ import annotations

import argparse
import json
import logging
import resource
import sys
import time
import warnings
from collections import Counter, OrderedDict, defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from detector.compare import first_that_compares, wants_confirmation
from detector.metrics import DEFINITIONS, FrameScore, score_frame, summarize
from fleet.conf import ConfigError, check_number, merge_conf
from fleet.dataset import Dataset, DatasetError, GroundTruth, Problem, Run, load_dataset
from fleet.report import reason_class

log = logging.getLogger(__name__)

default_conf: dict[str, Any] = {
    "preset": "default",  # Pipeline preset: default | paper
    "backend": None,  # keypoint backend name; None = the preset's
    "pipeline": None,  # extra Pipeline settings dict (merged by the pipeline's own default_conf)
    "max_distance": 1.0,  # m, reference selection limit (the paper's d)
    "max_angle_deg": 30.0,  # degrees between optical axes (the paper's o)
    "pose_max_gap": 1.0,  # s, widest gap in the trajectory a frame's pose may be interpolated across
    "delta": None,  # None = self-calibrate; a number = use it (recorded as the Δ source)
    "calibration_pairs": 12,  # consecutive reference-frame pairs used for self-calibration
    "calibration_step": 1,  # frames between the two images of a calibration pair
    "method_check": True,  # choose the camera's method on its reference run (detector.calibrate.check_method)
    "limit": 0,  # score at most this many query frames (0 = all), spread evenly over the dataset
    "delta_grid": [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9],  # F1-vs-Δ plot
    "delta_subset": 24,  # frames re-compared over the Δ grid (0 = no plot)
    "panels": 8,  # worst frames drawn
    "cache_size": 64,  # reference frames whose image and features stay in memory
    "progress": True,  # tqdm bar on stderr
    # multi-reference confirmation, as the detector service does it (detector.compare): a frame with regions
    # (or unseen changes) is compared with the next of the top_k references by pose too; the regions it
    # confirms or does not refute stay, and the unseen changes it shows are added
    "confirm": True,
    "confirm_iou": 0.1,  # detector service's confirm_iou
    "confirm_keypoints": 256,  # detector service's confirm_keypoints (the second comparisons' keypoints per side)
    "top_k": 3,  # references asked for per frame (the store's default top_k)
}


class EvalError(RuntimeError):
    """The evaluation cannot run at all (e.g. no usable reference frame)."""


@dataclass
class Job:
    """One query frame to score: where its images come from and where its ground truth is."""

    frame: str  # id used in reports
    group: str  # query run name (runs mode) or "pairs"
    load_query: Callable[[], np.ndarray]
    load_gt: Callable[[], GroundTruth]
    ref_key: Any = None  # cache key of the reference; None = cannot compare (see reason)
    load_ref: Callable[[], np.ndarray] | None = None
    reason: str = ""  # why no reference could be selected
    selection: dict[str, float] = field(default_factory=dict)  # distance / angle to the chosen reference
    others: list[tuple[Any, Callable[[], np.ndarray]]] = field(default_factory=list)  # next references by pose


class _LRU:
    """Reference images and features, extracted once and kept while they are still used."""

    def __init__(self, size: int) -> None:
        self.size = max(1, size)
        self.d: OrderedDict[Any, Any] = OrderedDict()

    def get(self, key: Any, make: Callable[[], Any]) -> Any:
        if key in self.d:
            self.d.move_to_end(key)
            return self.d[key]
        value = make()
        self.d[key] = value
        if len(self.d) > self.size:
            self.d.popitem(last=False)
        return value


# ------------------------------------------------------------------------------------------ job building


def _reference_index(ref: Run, max_gap: float) -> tuple[Any, list[int], list[Problem]]:
    """KeyframeIndex over the reference frames that have an image and a pose."""
    from fleet.index import KeyframeIndex

    poses, keep, problems = [], [], []
    for i in range(len(ref)):
        if i in ref.missing:
            continue
        p = ref.camera_pose(i, max_gap=max_gap)
        if p is None:
            problems.append(Problem(str(ref.frames[i][1]), "reference frame has no pose at its timestamp"))
            continue
        poses.append(p)
        keep.append(i)
    return KeyframeIndex(poses), keep, problems


def build_jobs(ds: Dataset, conf: dict[str, Any]) -> tuple[list[Job], list[Problem], dict[str, int]]:
    """The frames to score and their references; unlabelled frames are counted, not scored."""
    jobs: list[Job] = []
    problems: list[Problem] = []
    counts: Counter[str] = Counter()
    if ds.mode == "pairs":
        for n, p in enumerate(ds.pairs):
            if p.gt is None:
                counts["unlabelled"] += 1
                continue
            jobs.append(Job(
                frame=f"{n:05d}:{p.query.relative_to(ds.root)}", group="pairs",
                load_query=lambda p=p: _img(p.query), load_gt=lambda p=p: p.ground_truth(ds.root),
                ref_key=("pair", str(p.reference)), load_ref=lambda p=p: _img(p.reference),
            ))
        return jobs, problems, dict(counts)
    ref = ds.reference
    assert ref is not None  # load_dataset guarantees it in runs mode
    index, keep, ref_problems = _reference_index(ref, conf["pose_max_gap"])
    problems += ref_problems
    if not len(index):
        raise EvalError(f"{ref.dir}: no reference frame has both an image and a pose; nothing to compare with")
    for run in ds.queries:
        for i in range(len(run)):
            if not run.gt_path(i).exists():
                counts["unlabelled"] += 1
                continue
            if i in run.missing:
                continue  # already a Problem from load_dataset
            job = Job(frame=run.frame_id(i), group=run.name, load_query=lambda r=run, i=i: r.image(i),
                      load_gt=lambda r=run, i=i: r.ground_truth(i))
            pose = run.camera_pose(i, max_gap=conf["pose_max_gap"])
            if pose is None:
                job.reason = "no camera pose at the frame's timestamp (outside the trajectory or in a gap)"
            else:
                cands = index.query(pose, conf["max_distance"], conf["max_angle_deg"], top_k=max(1, conf["top_k"]))
                if not cands:
                    job.reason = (
                        f"no reference frame within {conf['max_distance']} m and {conf['max_angle_deg']}°"
                    )
                else:
                    c = cands[0]
                    j = keep[c.index]
                    job.ref_key = ("ref", j)
                    job.load_ref = lambda j=j: ref.image(j)
                    job.selection = {"reference": float(j), "distance_m": c.distance, "angle_deg": c.angle_deg}
                    job.others = [(("ref", keep[o.index]), lambda j=keep[o.index]: ref.image(j)) for o in cands[1:]]
            jobs.append(job)
    return jobs, problems, dict(counts)


def _img(path: Path) -> np.ndarray:
    from fleet.dataset import load_image

    return load_image(path)


def _spread(items: Sequence[Any], n: int) -> list[Any]:
    """``n`` items spread evenly over ``items`` (all when n ≤ 0 or n ≥ len)."""
    if n <= 0 or n >= len(items):
        return list(items)
    idx = np.unique(np.linspace(0, len(items) - 1, n).round().astype(int))
    return [items[i] for i in idx]


# ------------------------------------------------------------------------------------------- calibration


Source = tuple[Any, Callable[[], np.ndarray]]  # (cache key, image loader)


def calibration_pairs(ds: Dataset, conf: dict[str, Any], for_method: bool = False
                      ) -> tuple[list[tuple[Source, Source]], str, list[str]]:
    """Clean pairs for self-calibration, a sentence saying how they were chosen, and their names.

    Runs mode: the reference run's pairs by ``detector.calibrate.choose_pairs`` (sideways / yaw by pose,
    else frames i, i + step), or with ``for_method`` the method check's (``detector.calibrate.method_pairs``:
    frames a revisit's baseline apart). Pairs mode: the reference images of consecutive pairs. Cache keys
    match the jobs', so no image is extracted twice.
    """
    from detector.calibrate import choose_pairs, method_pairs

    n, step = conf["calibration_pairs"], max(1, conf["calibration_step"])
    if ds.mode == "runs":
        ref = ds.reference
        assert ref is not None

        def src(i: int) -> Source:
            return ("ref", i), lambda: ref.image(i)

        usable = [i not in ref.missing for i in range(len(ref))]
        poses = [None if i in ref.missing else ref.camera_pose(i, max_gap=conf["pose_max_gap"])
                 for i in range(len(ref))]
        if for_method:
            chosen, rule = method_pairs(poses, n, usable)
        else:
            chosen, rule = choose_pairs(poses, n, step, usable=usable)
        pairs = [(src(i), src(j)) for i, j in chosen]
        names = [f"{ref.frames[i][1].name} → {ref.frames[j][1].name}" for i, j in chosen]
        return pairs, f"{len(pairs)} {rule} of the reference run {ref.name!r}", names
    refs: list[Path] = []
    for p in ds.pairs:
        if not refs or refs[-1] != p.reference:
            refs.append(p.reference)

    def psrc(path: Path) -> Source:
        return ("pair", str(path)), lambda: _img(path)

    ok = [k for k in range(len(refs) - 1) if refs[k].is_file() and refs[k + 1].is_file()]
    chosen_k = _spread(ok, n)
    pairs = [(psrc(refs[k]), psrc(refs[k + 1])) for k in chosen_k]
    names = [f"{refs[k].name} → {refs[k + 1].name}" for k in chosen_k]
    return pairs, f"{len(pairs)} pairs of consecutive pairs' reference images", names


def self_calibrate(pipeline: Any, ds: Dataset, conf: dict[str, Any],
                   cached: Callable[[Any, Callable[[], np.ndarray]], tuple[np.ndarray, Any]]) -> dict[str, Any]:
    """Δ, DBSCAN's eps and the comparison method from the clean reference images (never from ground truth).

    ``cached(key, load)`` → (image, features). A Δ given in ``conf`` is used as is (eps is still calibrated
    from the same pairs); a failed calibration falls back to the backend's default Δ and the reference
    frame's k-distance knee for eps. The method check (``detector.calibrate.check_method``) runs for a
    pipeline whose method is ``parallax`` when ``conf["method_check"]`` is on, on the same pairs at that Δ."""
    from detector.calibrate import CalibrationError, calibrate, check_camera_method, switches_method

    pairs, where, names = calibration_pairs(ds, conf)

    def gen():
        for a, b in pairs:
            try:
                yield cached(*a)[1], cached(*b)[1]
            except DatasetError as e:
                log.warning("calibration pair skipped: %s", e)

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # a fallback is reported in delta_source instead
            cal = calibrate(pipeline.backend, gen(), camera=ds.name, pair_names=names, pair_rule=where,
                            min_pts=int(pipeline.conf.get("min_pts", 5)) if hasattr(pipeline, "conf") else 5)
    except CalibrationError as e:
        from detector.calibrate import default_delta

        d = float(conf["delta"]) if conf["delta"] is not None else default_delta(pipeline.backend)
        return {"delta": d, "source": f"backend default Δ, because self-calibration failed: {e}", "fallback": str(e),
                "eps": None, "eps_source": "the reference frame's k-distance knee (calibration failed)"}
    src = f"self-calibrated (knee of cv/mp) from {where}"
    if cal.fallback:
        src = f"backend default Δ, because self-calibration from {where} failed: {cal.fallback}"
    delta = cal.delta
    if conf["delta"] is not None:
        delta, src = float(conf["delta"]), "given on the command line / config"
    eps_src = (f"mean of {len(cal.eps_per_image)} clean frames' k-distance knees (minPts {cal.eps_min_pts})"
               if not cal.eps_fallback else f"fallback {cal.eps:g} px: {cal.eps_fallback}")
    out = {"delta": delta, "source": src, "fallback": cal.fallback, "curve": cal.curve,
           "band_min": cal.band_min, "band_max": cal.band_max, "deltas": cal.deltas, "n_pairs": cal.n_pairs,
           "knee_from": cal.knee_from, "pairs": cal.pairs, "eps": cal.eps, "eps_source": eps_src,
           "eps_per_image": cal.eps_per_image, "method": "",
           "method_source": "not checked (method check off)" if not conf["method_check"] else
           "not checked: only the parallax method (preset default) is switched"}
    if conf["method_check"] and switches_method(pipeline):
        mpairs, mrule, _ = calibration_pairs(ds, conf, for_method=True)
        chk = check_camera_method(pipeline, mpairs, mrule, lambda src: cached(*src), delta, cal.eps)
        out.update(method=chk.method, method_false=chk.false_per_pair, method_pairs=chk.pairs,
                   method_source=chk.why)
    return out


# ------------------------------------------------------------------------------------------------ scoring


def _gt_masks(gt: GroundTruth, size: tuple[int, int], problems: list[Problem]) -> list[np.ndarray | None]:
    out: list[np.ndarray | None] = []
    for o in gt.objects:
        try:
            out.append(gt.load_mask(o, size))
        except DatasetError as e:
            problems.append(Problem(str(o.mask_path), f"mask not used for the pixel score: {e}"))
            out.append(None)
    return out


def _score(job: Job, gt: GroundTruth, size: tuple[int, int], boxes: list, polygons: list,
           masks: list | None, compared: bool, kinds: list | None = None) -> FrameScore:
    tags = {k: str(v) for k, v in gt.attrs.items() if isinstance(v, (str, int, bool))}
    return score_frame(
        job.frame, boxes, [o.bbox for o in gt.objects], [o.kind for o in gt.objects],
        [o.size for o in gt.objects], image_size=size, pred_polygons=polygons, gt_masks=masks,
        group=job.group, compared=compared, tags=tags, pred_kinds=kinds or (),
    )


def _confirm(pipeline: Any, report: Any, others: list[tuple[Any, Callable[[], np.ndarray]]], query: np.ndarray,
             q_feats: Any, delta: float, cached: Callable[[Any, Callable[[], np.ndarray]], tuple[np.ndarray, Any]],
             iou: float, mkw: dict[str, Any], keypoints: int = 0) -> tuple[Any, str]:
    """The detector service's multi-reference confirmation (``detector.compare.confirm``) over the frame's
    other references by pose (``others``: those after the one compared), at the ``strongest`` ``keypoints`` of
    each side as the service's (``against_references``)."""
    from detector.compare import confirm, strongest

    q2 = None if q_feats is None else strongest(q_feats, keypoints)

    def against(key: Any, load: Callable[[], np.ndarray], need: Any) -> Any:
        try:
            img, feats = cached(key, load)
        except DatasetError:
            return None
        rf = feats if feats is None or q2 is None else strongest(feats, keypoints)
        rep, trace = pipeline.compare_traced(img, query, ref_feats=rf, query_feats=q2, delta=delta,
                                             regions_needed=need, **mkw)
        return rep, getattr(trace, "query_matched", None)

    return confirm(report, ((str(k[1]), lambda need, k=k, ld=ld: against(k, ld, need)) for k, ld in others),
                   iou, None if q2 is None else q2.keypoints)


def make_pipeline(conf: dict[str, Any]) -> Any:
    from detector.pipeline import Pipeline

    return Pipeline(preset=conf["preset"], conf=conf["pipeline"] or None, backend=conf["backend"])


def evaluate(dataset: str | Path, out: str | Path | None, conf: dict[str, Any] | None = None,
             pipeline: Any = None) -> dict[str, Any]:
    """Score ``dataset``; write the report to ``out`` (when given); return the metrics dict.

    Keys starting with ``_`` hold the per-frame ``FrameScore`` lists (ours, trivial) for pooling datasets.
    """
    conf = merge_conf(default_conf, conf, "eval")
    check_number("eval.confirm_keypoints", conf["confirm_keypoints"], integer=True, minimum=0)
    t_start = time.perf_counter()
    ds = load_dataset(dataset)
    problems = list(ds.problems)
    jobs, job_problems, counts = build_jobs(ds, conf)
    problems += job_problems
    jobs = _spread(jobs, conf["limit"])
    pipeline = pipeline if pipeline is not None else make_pipeline(conf)
    log.info("eval %s: %d frames (%s mode), preset %s", ds.name, len(jobs), ds.mode, conf["preset"])

    extract_ms: list[float] = []

    def timed_extract(img: np.ndarray) -> Any:
        t = time.perf_counter()
        f = pipeline.extract(img)
        extract_ms.append((time.perf_counter() - t) * 1e3)
        return f

    cache = _LRU(conf["cache_size"])

    def cached(key: Any, load: Callable[[], np.ndarray]) -> tuple[np.ndarray, Any]:
        def make() -> tuple[np.ndarray, Any]:
            img = load()
            return img, timed_extract(img)
        return cache.get(key, make)

    cal = self_calibrate(pipeline, ds, conf, cached)
    delta = float(cal["delta"])
    mkw = {"method": cal["method"]} if cal.get("method") else {}  # the camera's method (check_method)
    pconf = getattr(pipeline, "conf", None)
    if isinstance(pconf, dict) and "eps" in pconf:
        if pconf["eps"] is not None and (conf["pipeline"] or {}).get("eps") is not None:
            cal["eps_source"] = f"given in the pipeline settings ({pconf['eps']:g} px)"
        elif cal.get("eps") is not None:
            pconf["eps"] = float(cal["eps"])  # one eps for every frame of this camera (the paper)

    scores: list[FrameScore] = []
    trivial: list[FrameScore] = []
    records: list[dict[str, Any]] = []
    timings: dict[str, list[float]] = defaultdict(list)
    reasons: Counter[str] = Counter()
    subset_ids = ({j.frame for j in _spread([j for j in jobs if j.ref_key is not None], conf["delta_subset"])}
                  if conf["delta_subset"] > 0 else set())
    subset: list[tuple[Job, GroundTruth, tuple[int, int], Any, Any, np.ndarray, np.ndarray]] = []
    for job in _progress(jobs, conf["progress"], ds.name):
        try:
            gt = job.load_gt()
            query = job.load_query()
        except DatasetError as e:
            problems.append(Problem(job.frame, f"frame not scored: {e}"))
            continue
        size = (query.shape[1], query.shape[0])
        masks = _gt_masks(gt, size, problems) if any(o.mask_path for o in gt.objects) or not gt.objects else None
        rec: dict[str, Any] = {"frame": job.frame, "group": job.group, **job.selection}
        report = None
        if job.ref_key is None:
            reasons[f"reference selection: {job.reason}"] += 1
            rec["status"], rec["reason"] = "cannot_compare", job.reason
        else:
            try:
                ref_img, ref_feats = cached(job.ref_key, job.load_ref)
            except DatasetError as e:
                problems.append(Problem(job.frame, f"frame not scored, its reference is unusable: {e}"))
                continue
            t = time.perf_counter()
            q_feats = timed_extract(query)
            report = pipeline.compare(ref_img, query, ref_feats=ref_feats, query_feats=q_feats, delta=delta, **mkw)
            def against(key: Any, load: Callable[[], np.ndarray], query: np.ndarray = query,
                        q_feats: Any = q_feats) -> Any:
                try:
                    img, feats = cached(key, load)
                except DatasetError:
                    return None
                return pipeline.compare(img, query, ref_feats=feats, query_feats=q_feats, delta=delta, **mkw)

            # as the service: when this reference cannot be compared, the next by pose that can
            report, used = first_that_compares(report, (lambda k=k, ld=ld: against(k, ld) for k, ld in job.others))
            if used:
                rec["compared_with"] = str(job.others[used - 1][0][1])
            others = list(job.others[used:])
            if conf["confirm"] and wants_confirmation(report) and others:
                report, rec["confirmed_by"] = _confirm(pipeline, report, others, query, q_feats, delta, cached,
                                                       float(conf["confirm_iou"]), mkw, int(conf["confirm_keypoints"]))
            timings["compare_total"].append((time.perf_counter() - t) * 1e3)
            for k, v in (report.timings_ms or {}).items():
                timings[k].append(float(v))
            rec["status"], rec["reason"] = report.status, report.reason
            if report.status != "ok":
                reasons[f"pipeline: {reason_class(report.reason)}"] += 1
            if job.frame in subset_ids:
                subset.append((job, gt, size, ref_feats, q_feats, ref_img, query))
        regions = list(report.regions) if report is not None and report.status == "ok" else []
        boxes = [r.bbox for r in regions]
        polys = [list(r.polygon) for r in regions]
        s = _score(job, gt, size, boxes, polys, masks, compared=report is not None and report.status == "ok",
                   kinds=[r.kind for r in regions])
        scores.append(s)
        trivial.append(_score(job, gt, size, [(0, 0, size[0], size[1])], [], masks, compared=True))
        rec.update({
            "tp": s.tp, "fp": s.fp, "fn": s.fn, "correct": s.correct, "change_free": s.change_free,
            "pred": [{"bbox": list(r.bbox), "kind": r.kind, "source": r.source, "score": r.score} for r in regions],
            "gt": [{"id": o.id, "kind": o.kind, "bbox": list(o.bbox)} for o in gt.objects],
            "paired": [[p, g, round(iou, 3)] for p, g, iou in s.pairs], "tags": s.tags,
        })
        if report is not None:
            rec["n_matches"], rec["n_inliers"] = report.n_matches, report.n_inliers
        records.append(rec)
    wall_s = time.perf_counter() - t_start

    summary = summarize(scores)
    compared_only = summarize([s for s in scores if s.compared], by_group=False)
    result: dict[str, Any] = {
        "dataset": str(ds.root), "name": ds.name, "mode": ds.mode, "preset": conf["preset"],
        "backend": getattr(getattr(pipeline, "backend", None), "name", conf["backend"]),
        "components": getattr(pipeline, "components", ""),
        "delta": delta, "delta_source": cal["source"], "calibration": cal,
        "selection_limits": {"max_distance_m": conf["max_distance"], "max_angle_deg": conf["max_angle_deg"]},
        "frames_listed_unlabelled": counts.get("unlabelled", 0),
        "frames_scored": len(scores),
        "cannot_compare": dict(reasons),
        "metrics": summary, "metrics_compared_only": compared_only,
        "trivial_full_frame": summarize(trivial, by_group=False),
        "timings_ms": {k: _stats(v) for k, v in sorted(timings.items())},
        "extract_ms": _stats(extract_ms),
        "wall_s": wall_s,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "problems": [{"path": p.path, "message": p.message} for p in problems],
        "definitions": DEFINITIONS,
        "_scores": scores,  # FrameScore lists (not written), so callers can pool several datasets
        "_trivial": trivial,
    }
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        sweep = delta_sweep(pipeline, subset, conf["delta_grid"], mkw) if subset else []
        result["delta_sweep"] = sweep
        with open(out / "frames.jsonl", "w") as f:
            for r in records:
                f.write(json.dumps(r) + "\n")
        _plots(out, result, sweep, delta)
        result["panels"] = _panels(out, jobs, records, conf["panels"], pipeline, delta, mkw)
        public = {k: v for k, v in result.items() if not k.startswith("_")}
        (out / "metrics.json").write_text(json.dumps(public, indent=2, default=str))
        (out / "report.md").write_text(render_report(result))
    return result


def _progress(items: Sequence[Any], enabled: bool, name: str):
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=f"eval {name}", unit="frame", file=sys.stderr)


def _stats(v: Sequence[float]) -> dict[str, float]:
    if not v:
        return {"n": 0}
    a = np.asarray(v, float)
    return {"n": int(len(a)), "mean": float(a.mean()), "median": float(np.median(a)),
            "p95": float(np.percentile(a, 95)), "total": float(a.sum())}


def kind_line(k: dict[str, Any]) -> str:
    """One line for ``metrics.kind_right``: what the operator is told about the objects that were found."""
    if not k["n"]:
        return "Kind right: no paired GT object has an added / removed kind."
    wrong = "; ".join(f"{w}: {n}" for w, n in k["wrong"].items()) or "none wrong"
    return f"Kind right (added → `added`, removed → `missing`): {k['right']} of {k['n']} ({k['share']:.1%}); {wrong}."


def delta_sweep(pipeline: Any, subset: list, grid: Sequence[float], mkw: dict[str, Any] | None = None
                ) -> list[dict[str, float]]:
    """Object-level F1 on ``subset`` for each Δ (features reused; only the comparison is re-run) by the
    camera's method (``mkw``: the ``method`` argument, when calibrated)."""
    rows = []
    for d in grid:
        scores = []
        for job, gt, size, ref_feats, q_feats, ref_img, query in subset:
            rep = pipeline.compare(ref_img, query, ref_feats=ref_feats, query_feats=q_feats, delta=float(d),
                                   **(mkw or {}))
            regions = list(rep.regions) if rep.status == "ok" else []
            scores.append(_score(job, gt, size, [r.bbox for r in regions], [], None, rep.status == "ok"))
        s = summarize(scores, by_group=False)
        rows.append({"delta": float(d), "f1": s["object"]["f1"], "precision": s["object"]["precision"],
                     "recall": s["object"]["recall"], "frame_accuracy": s["frame_accuracy"],
                     "frames": len(scores)})
    return rows


# ------------------------------------------------------------------------------------------------ outputs


def _plots(out: Path, result: dict[str, Any], sweep: list[dict[str, float]], delta: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if sweep:
        fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
        x = [r["delta"] for r in sweep]
        for key in ("f1", "precision", "recall"):
            ax.plot(x, [r[key] for r in sweep], "o-", label=key)
        ax.axvline(delta, color="r", ls="--", label=f"Δ used = {delta:.2f}")
        ax.set_xlabel("match threshold Δ")
        ax.set_ylabel("object-level score")
        ax.set_ylim(0, 1.02)
        ax.set_title(f"F1 vs Δ on {sweep[0]['frames']} frames")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "f1_vs_delta.png")
        plt.close(fig)
    for key, fname, title in (("recall_by_kind", "recall_by_kind.png", "recall by change kind"),
                              ("recall_by_size", "recall_by_size.png", "recall by GT box size")):
        data = result["metrics"][key]
        fig, ax = plt.subplots(figsize=(5, 3.5), dpi=100)
        names = list(data)
        ax.bar(names, [data[k]["recall"] for k in names], color="tab:blue")
        for i, k in enumerate(names):
            ax.text(i, data[k]["recall"] + 0.02, f"n={data[k]['n']}", ha="center", fontsize=8)
        ax.set_ylim(0, 1.1)
        ax.set_ylabel("recall")
        ax.set_title(title)
        fig.tight_layout()
        fig.savefig(out / fname)
        plt.close(fig)


def draw_panel(ref: np.ndarray | None, query: np.ndarray, gt_boxes: Sequence, pred_boxes: Sequence,
               title: str) -> np.ndarray:
    """Reference | query side by side; on the query GT boxes in green, predictions in red."""
    import cv2

    q = query.copy() if query.ndim == 3 else cv2.cvtColor(query, cv2.COLOR_GRAY2BGR)
    for b in gt_boxes:
        cv2.rectangle(q, (int(b[0]), int(b[1])), (int(b[2]) - 1, int(b[3]) - 1), (0, 200, 0), 2)
    for b in pred_boxes:
        cv2.rectangle(q, (int(b[0]), int(b[1])), (int(b[2]) - 1, int(b[3]) - 1), (0, 0, 255), 2)
    if ref is None:
        ref = np.zeros_like(q)
    r = ref if ref.ndim == 3 else cv2.cvtColor(ref, cv2.COLOR_GRAY2BGR)
    if r.shape[0] != q.shape[0]:
        r = cv2.resize(r, (int(r.shape[1] * q.shape[0] / r.shape[0]), q.shape[0]))
    img = np.concatenate([r, q], axis=1)
    bar = np.full((28, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, title[:150], (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, img], axis=0)


def _panels(out: Path, jobs: list[Job], records: list[dict[str, Any]], n: int, pipeline: Any,
            delta: float, mkw: dict[str, Any] | None = None) -> list[str]:
    """Panels of the ``n`` worst frames (most FP + FN): reference | query with GT and predictions.

    Where the pipeline can trace a comparison (``compare_traced``) and ``detector.panel`` exists, each
    frame also gets the pipeline's step-by-step panel (``*_steps.png``: keypoints, overlap, change map).
    """
    import cv2

    if n <= 0:
        return []
    by_frame = {j.frame: j for j in jobs}
    worst = sorted(records, key=lambda r: (-(r["fp"] + r["fn"]), r["frame"]))[:n]
    worst = [r for r in worst if r["fp"] + r["fn"] > 0]
    (out / "panels").mkdir(exist_ok=True)
    try:
        from detector.panel import save_panel
    except ImportError:
        save_panel = None
    names = []
    for k, r in enumerate(worst):
        job = by_frame[r["frame"]]
        load_ref = job.load_ref
        if r.get("compared_with"):  # the first reference could not be compared: the one that was
            load_ref = next((ld for k, ld in job.others if str(k[1]) == r["compared_with"]), load_ref)
        try:
            query = job.load_query()
            ref = load_ref() if load_ref is not None else None
        except DatasetError:
            continue
        title = (f"{r['frame']}  TP {r['tp']} FP {r['fp']} FN {r['fn']}  {r['status']}"
                 + (f": {r['reason']}" if r.get("reason") else ""))
        img = draw_panel(ref, query, [g["bbox"] for g in r["gt"]], [p["bbox"] for p in r["pred"]], title)
        stem = f"panels/{k:02d}_{r['frame'].replace('/', '_').replace(':', '_')}"
        stem = str(Path(stem).with_suffix(""))
        cv2.imwrite(str(out / f"{stem}.png"), img)
        names.append(f"{stem}.png")
        if save_panel is not None and ref is not None and hasattr(pipeline, "compare_traced"):
            try:
                report, trace = pipeline.compare_traced(ref, query, delta=delta, **(mkw or {}))
                save_panel(out / f"{stem}_steps.png", ref, query, report, trace)
                names.append(f"{stem}_steps.png")
            except Exception as e:  # a diagnostic picture must not sink the evaluation
                log.warning("step panel of %s failed: %s", r["frame"], e)
    return names


def fmt(v: Any, pct: bool = False) -> str:
    """A metric for a markdown table: 3 decimals, or a percentage; ``–`` when undefined."""
    if v is None:
        return "–"
    return f"{100 * v:.1f} %" if pct else f"{v:.3f}"


def group_table(m: dict[str, Any]) -> list[str]:
    """Markdown rows of the scores by query run and by frame tag (report.md and the sim benchmark)."""
    lines = ["| group | frames | cannot compare | P | R | F1 | frame acc. | false regions / frame "
             "| false alarms / change-free |",
             "|---|---|---|---|---|---|---|---|---|"]
    items = [(f"run {g}", v) for g, v in m.get("by_group", {}).items()]
    items += [(f"{k} = {val}", v) for k, vals in m.get("by_tag", {}).items() for val, v in vals.items()]
    for g, v in items:
        lines.append(f"| {g} | {v['frames']} | {v.get('cannot_compare_frames', '–')} | {fmt(v['precision'])} | "
                     f"{fmt(v['recall'])} | {fmt(v['f1'])} | {fmt(v['frame_accuracy'], True)} | "
                     f"{fmt(v.get('false_regions_per_frame'))} | {fmt(v['false_alarms_per_change_free_frame'])} |")
    return lines


def _calibration_lines(cal: dict[str, Any]) -> list[str]:
    """report.md lines saying which pairs calibrated Δ and what DBSCAN eps every frame used."""
    out = []
    if cal.get("pairs"):
        shown = ", ".join(cal["pairs"][:6]) + (f", … ({len(cal['pairs'])} in all)" if len(cal["pairs"]) > 6 else "")
        out.append(f"- calibration pairs: {shown}")
    if cal.get("knee_from"):
        out.append(f"- knee sought from Δ = {cal['knee_from']:.1f} (the curve falls steeply before it)")
    if cal.get("eps") is not None:
        out.append(f"- DBSCAN eps = {cal['eps']:.2f} px for every frame — {cal.get('eps_source', '')}")
    elif cal.get("eps_source"):
        out.append(f"- DBSCAN eps: {cal['eps_source']}")
    if cal.get("method_source"):
        name = cal.get("method") or "the preset's own"
        out.append(f"- method: **{name}** — {cal['method_source']}")
    return out


def render_report(r: dict[str, Any]) -> str:
    """``report.md``: the numbers, each with its definition, and everything that was not scored."""
    m, t, c = r["metrics"], r["trivial_full_frame"], r["metrics_compared_only"]
    L = [f"# fleetwatch eval — {r['name']}", "",
         f"- dataset: `{r['dataset']}` ({r['mode']} mode); preset **{r['preset']}**, backend **{r['backend']}**",
         *([f"- components that ran: {r['components']}"] if r.get("components") else []),
         f"- Δ = {r['delta']:.3f} — {r['delta_source']}",
         *_calibration_lines(r.get("calibration") or {}),
         f"- reference selection (runs mode): by camera pose, ≤ {r['selection_limits']['max_distance_m']} m and "
         f"≤ {r['selection_limits']['max_angle_deg']}° between optical axes",
         f"- frames scored: {r['frames_scored']} ({m['frames_with_changes']} with changes, "
         f"{m['change_free_frames']} change-free); unlabelled frames skipped: {r['frames_listed_unlabelled']}",
         f"- **frames that could not be compared: {m['cannot_compare_frames']}** "
         f"({m.get('cannot_compare_with_changes', 0)} with changes, {m.get('cannot_compare_change_free', 0)} "
         "change-free): they detect nothing (their objects are FN) and are never counted correct",
         f"- scoring wall time {r['wall_s']:.1f} s (without the Δ sweep and plots); "
         f"peak memory (ru_maxrss) {r['peak_rss_mb']:.0f} MB", "",
         "## Summary", "",
         "| metric | ours | compared frames only | trivial full-frame box |", "|---|---|---|---|"]
    rows = [
        ("object precision", m["object"]["precision"], c["object"]["precision"], t["object"]["precision"], False),
        ("object recall", m["object"]["recall"], c["object"]["recall"], t["object"]["recall"], False),
        ("object F1", m["object"]["f1"], c["object"]["f1"], t["object"]["f1"], False),
        ("false regions / frame (all frames)", m.get("false_regions_per_frame"),
         c.get("false_regions_per_frame"), t.get("false_regions_per_frame"), False),
        ("frame accuracy", m["frame_accuracy"], c["frame_accuracy"], t["frame_accuracy"], True),
        ("… on frames with changes", m["frame_accuracy_changed"], c["frame_accuracy_changed"],
         t["frame_accuracy_changed"], True),
        ("… on change-free frames", m["frame_accuracy_change_free"], c["frame_accuracy_change_free"],
         t["frame_accuracy_change_free"], True),
        ("strict frame accuracy", m.get("frame_accuracy_strict"), c.get("frame_accuracy_strict"),
         t.get("frame_accuracy_strict"), True),
        ("false alarms / change-free frame", m["false_alarms_per_change_free_frame"],
         c["false_alarms_per_change_free_frame"], t["false_alarms_per_change_free_frame"], False),
        ("change-free frames with any alarm", m["change_free_frames_with_alarm"],
         c["change_free_frames_with_alarm"], t["change_free_frames_with_alarm"], True),
        ("pixel IoU", m["pixel"]["iou"], c["pixel"]["iou"], t["pixel"]["iou"], False),
        ("pixel F1", m["pixel"]["f1"], c["pixel"]["f1"], t["pixel"]["f1"], False),
        ("tolerant P (covers ≥ 50 %, area ≤ 4×)", m["tolerant"]["precision"], c["tolerant"]["precision"],
         t["tolerant"]["precision"], False),
        ("tolerant R", m["tolerant"]["recall"], c["tolerant"]["recall"], t["tolerant"]["recall"], False),
        ("tolerant F1", m["tolerant"]["f1"], c["tolerant"]["f1"], t["tolerant"]["f1"], False),
    ]
    for name, a, b, triv, pct in rows:
        L.append(f"| {name} | {fmt(a, pct)} | {fmt(b, pct)} | {fmt(triv, pct)} |")
    o = m["object"]
    L += ["", f"Counts: TP {o['tp']}, FP {o['fp']}, FN {o['fn']}; pixel score over {m['pixel']['frames']} frames "
          "with masks.", ""]
    L += ["## Recall by change kind and object size", "", "| group | recall | GT objects |", "|---|---|---|"]
    for title, key in (("kind", "recall_by_kind"), ("size (box area)", "recall_by_size"),
                       ("size label", "recall_by_size_label")):
        for k, v in m[key].items():
            L.append(f"| {title}: {k} | {fmt(v['recall'])} | {v['n']} |")
    L += ["", kind_line(m["kind_right"])]
    if m.get("by_group") or m.get("by_tag"):
        L += ["", "## By query run and by frame tag", "", *group_table(m)]
    L += ["", "## Frames that could not be compared", ""]
    if r["cannot_compare"]:
        L += ["| reason | frames |", "|---|---|"] + [f"| {k} | {v} |" for k, v in
                                                    sorted(r["cannot_compare"].items(), key=lambda x: -x[1])]
    else:
        L.append("None.")
    L += ["", "## Per-stage timing (ms per frame)", "", "| stage | n | mean | median | p95 |", "|---|---|---|---|---|"]
    for k, v in [("extract (each image)", r["extract_ms"]), *r["timings_ms"].items()]:
        if v.get("n"):
            L.append(f"| {k} | {v['n']} | {v['mean']:.1f} | {v['median']:.1f} | {v['p95']:.1f} |")
    if r.get("delta_sweep"):
        L += ["", "## F1 vs Δ (subset, features reused)", "", "| Δ | P | R | F1 | frame acc. |",
              "|---|---|---|---|---|"]
        for row in r["delta_sweep"]:
            L.append(f"| {row['delta']:.2f} | {fmt(row['precision'])} | {fmt(row['recall'])} | {fmt(row['f1'])} | "
                     f"{fmt(row['frame_accuracy'], True)} |")
        L += ["", "![F1 vs Δ](f1_vs_delta.png)"]
    L += ["", "![recall by kind](recall_by_kind.png) ![recall by size](recall_by_size.png)", ""]
    if r.get("panels"):
        L += ["## Worst frames (GT green, predictions red; `_steps`: the pipeline's own step panel, the comparison "
              "with the first reference before the confirmation)", ""]
        L += [f"![{p}]({p})" for p in r["panels"]] + [""]
    L += ["## Input problems (not scored)", ""]
    if r["problems"]:
        L += [f"- `{p['path']}`: {p['message']}" for p in r["problems"][:200]]
        if len(r["problems"]) > 200:
            L.append(f"- … and {len(r['problems']) - 200} more (metrics.json lists all)")
    else:
        L.append("None.")
    L += ["", "## Definitions", ""] + [f"- **{k}**: {v}" for k, v in r["definitions"].items()]
    L += ["- **compared frames only**: the same metrics without the frames that could not be compared "
          "(shown so a reader sees what reference selection costs; the main column is the honest one).", ""]
    return "\n".join(L)


# -------------------------------------------------------------------------------------------------- CLI


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="dataset directory (docs/dataset.md)")
    parser.add_argument("--preset", choices=("default", "homography", "paper"), default="default",
                        help="default (parallax-tolerant), homography (the first default), paper")
    parser.add_argument("--backend", default=None, help="keypoint backend (default: the preset's)")
    parser.add_argument("--out", default=None, help="report directory (default: DATASET/eval-PRESET)")
    parser.add_argument("--limit", type=int, default=0, help="score at most N query frames, spread evenly")
    parser.add_argument("--max-distance", type=float, default=default_conf["max_distance"],
                        help="reference selection: metres between camera centres (the paper's d)")
    parser.add_argument("--max-angle", type=float, default=default_conf["max_angle_deg"],
                        help="reference selection: degrees between optical axes (the paper's o)")
    parser.add_argument("--delta", type=float, default=None, help="use this Δ instead of self-calibrating")
    parser.add_argument("--weights", metavar="DIR",
                        help="SuperPoint/SuperGlue weights folder (backend superpoint-superglue; with --preset "
                             "paper it selects the paper's matcher)")
    parser.add_argument("--maskrcnn-weights", metavar="FILE",
                        help="COCO Mask R-CNN state dict (segmenter maskrcnn: the paper's instances)")
    parser.add_argument("--segmenter", choices=("none", "regions", "maskrcnn"), default=None,
                        help="segmenter (default: the preset's)")
    parser.add_argument("--sweep", type=int, default=default_conf["delta_subset"],
                        help="frames re-compared over the Δ grid for the F1-vs-Δ plot (0 = no sweep)")
    parser.add_argument("--panels", type=int, default=default_conf["panels"], help="worst frames drawn")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch / OpenCV threads (0 = library default; 1 is fastest on a busy machine)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--no-method-check", action="store_true",
                        help="always the preset's method (no per-camera choice on the reference run)")


def paper_settings(backend: str | None, preset: str, weights: str | None, maskrcnn_weights: str | None,
                   segmenter: str | None) -> tuple[str | None, dict[str, Any]]:
    """Backend and pipeline settings from the weight files a user names: the paper's SuperPoint +
    SuperGlue and Mask R-CNN run when (and only when) their weights are given; ValueError on a mismatch."""
    pconf: dict[str, Any] = {}
    if segmenter is not None:
        pconf["segmenter"] = None if segmenter == "none" else segmenter
    if weights:
        if backend is None and preset == "paper":
            backend = "superpoint-superglue"
        if backend != "superpoint-superglue":
            raise ValueError(f"--weights is for backend superpoint-superglue, not {backend or 'the default'}")
        pconf["backend_conf"] = {"weights_dir": weights}
    if maskrcnn_weights:
        if pconf.get("segmenter", "maskrcnn") != "maskrcnn":
            raise ValueError(f"--maskrcnn-weights is for segmenter maskrcnn, not {segmenter}")
        pconf["segmenter"] = "maskrcnn"
        pconf["segmenter_conf"] = {"weights": maskrcnn_weights}
    return backend, pconf


def run(args: argparse.Namespace) -> int:
    from detector.features import FeatureError

    try:
        backend, pconf = paper_settings(args.backend, args.preset, args.weights, args.maskrcnn_weights,
                                        args.segmenter)
    except ValueError as e:
        print(f"fleetwatch eval: {e}", file=sys.stderr)
        return 2
    conf = {"preset": args.preset, "backend": backend, "limit": args.limit, "pipeline": pconf or None,
            "max_distance": args.max_distance, "max_angle_deg": args.max_angle, "delta": args.delta,
            "progress": not args.no_progress, "delta_subset": args.sweep, "panels": args.panels,
            "method_check": not args.no_method_check}
    out = Path(args.out) if args.out else Path(args.dataset) / f"eval-{args.preset}"
    if args.threads > 0:
        import cv2
        import torch

        torch.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)
    try:
        r = evaluate(args.dataset, out, conf)
    except (DatasetError, EvalError) as e:
        print(f"fleetwatch eval: {e}", file=sys.stderr)
        return 2
    except ConfigError as e:
        print(f"fleetwatch eval: configuration error: {e}", file=sys.stderr)
        return 2
    except FeatureError as e:  # e.g. weights named but not found: the message says where to get them
        print(f"fleetwatch eval: {e}", file=sys.stderr)
        return 2
    m = r["metrics"]
    if r.get("components"):
        print(f"components: {r['components']}")
    print(f"{r['name']}: preset {r['preset']}, backend {r['backend']}, Δ={r['delta']:.2f}: "
          f"object P/R/F1 {m['object']['precision']:.3f}/{m['object']['recall']:.3f}/{m['object']['f1']:.3f}, "
          f"frame accuracy {100 * m['frame_accuracy']:.1f} %, false regions/frame "
          f"{fmt(m['false_regions_per_frame'])}, false alarms/change-free frame "
          f"{fmt(m['false_alarms_per_change_free_frame'])}, cannot compare {m['cannot_compare_frames']}, "
          f"problems {len(r['problems'])} → {out / 'report.md'}")
    return 0
