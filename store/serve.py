"""``fleetwatch store serve``: reference keyframes of clean runs, answered by camera pose over Zenoh.

What the store does, and why:

- **Keyframes**: every frame of the clean runs, with its *camera* pose = base pose interpolated at the
  frame's stamp (``geometry.interpolate``: lerp + slerp) ∘ the camera's extrinsics (from the run's
  ``camera_info``, else ``fleet.toml``). One ``KeyframeIndex`` per camera name: a reference taken by any
  robot's ``front`` camera serves every robot's ``front`` camera (same mounting and intrinsics assumed).
- **Features** per backend are extracted with the same ``Pipeline.extract`` the detector uses (same
  preprocessing) — eagerly for the configured backend at start, lazily (only the keyframes asked for) for
  any other — and cached next to the run as ``RUN.mcap.features-BACKEND-HASH.msgpack`` (``Features.to_bytes``
  per keyframe; HASH covers the backend settings and preset), so a restart costs a file read.
- **Δ** and DBSCAN's **eps** are self-calibrated per camera and backend from clean-run pairs chosen by
  ``detector.calibrate.choose_pairs`` (sideways / yaw by pose, else consecutive frames of one robot; a
  clean run has, by definition, no change between its frames), cached beside the features as JSON.
- **Queries** (``keys.store_reference``: ``ReferenceQuery`` → ``ReferenceReply``) and calibration requests
  (``keys.store_calibration``) are handed from the Zenoh callback to a worker pool, so several detectors
  are served at once and a slow first-time feature extraction never blocks the network thread. A query
  that does not decode gets an error reply naming the problem; nothing a client sends stops the store.
- **Recording**: with ``store.record_anomalies`` every ``AnomalyReport`` heard is written to
  ``store.root/anomalies-<time>.mcap`` (``store.record``'s recorder).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import os
import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec

from detector.factory import build_pipeline
from fleet import bus, images
from fleet.conf import ConfigError, merge_conf
from fleet.config import FleetConfig
from fleet.features import DenseFeatures, Features
from fleet.geometry import Pose, StampedPose, interpolate

log = logging.getLogger(__name__)

default_conf: dict[str, Any] = {
    "workers": 4,  # threads answering queries (feature extraction releases the GIL in OpenCV / torch)
    "calibration_pairs": 16,  # clean-run pairs per camera used to self-calibrate Δ and eps
    "calibration_stride": 1,  # frames between the two members of a calibration pair
    # choose each camera's comparison method on clean keyframes a revisit apart (detector.calibrate.check_method):
    # the homography method where it reports (almost) nothing on the clean run, else the preset's
    "method_check": True,
    "method_pairs": 12,  # pairs it compares, one per core at a time (a match and the homography method's regions)
    "max_pose_gap_s": 1.0,  # no keyframe where the bracketing poses are further apart than this
    "cache": True,  # cache features / calibration next to the run files
    "eager": True,  # extract + calibrate the configured backend before answering (else on first query)
    "status_s": 5.0,  # StoreStats (recorder health) published this often
    # reference dense maps kept in memory for the detectors (~1.2 MB each at 640×480 in fp32, half in bf16): computed
    # with the features (the same network pass), sent with a keyframe when a query asks (ReferenceQuery.dense)
    "dense_keep": 256,
    "prepare_threads": 0,  # keyframes extracted at once at the first start (one torch thread each); 0 = one per core
    # torch intra-op threads of the store process (0 = torch's default): its parallelism is its threads (queries,
    # first-start extraction), and two intra-op threads on a shared 2-core host made one XFeat extraction
    # 700-780 ms instead of ~45 ms CPU (BENCHMARKS.md, issue 10)
    "torch_threads": 1,
}


def _usable_cores() -> int:
    """Cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    """torch's intra-op threads set to ``n`` (0 = unchanged) for the block, when torch is loaded at all."""
    torch = sys.modules.get("torch")
    if not n or torch is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class StoreError(RuntimeError):
    """A clean run that cannot be served (missing file, no frames, no poses); the message says which."""


@dataclass(frozen=True)
class RefFrame:
    """One reference keyframe: a clean-run frame with its camera pose in the map frame."""

    keyframe_id: str
    robot_id: str
    camera: str
    stamp: float
    camera_pose: Pose
    jpeg: bytes
    run: str = ""  # the run file it came from (where its feature cache lives)


def _extrinsics(conf: FleetConfig | None, robot_id: str, camera: str) -> Pose | None:
    if conf is None:
        return None
    for r in conf.robots:
        if r.robot_id == robot_id:
            for c in r.cameras:
                if c.name == camera:
                    return c.extrinsics
    return None


def _to_jpeg(frame: Any) -> bytes:
    """References travel as JPEG; a png/raw clean-run frame is re-encoded once at load."""
    try:
        return images.frame_jpeg(frame, jpeg_quality=92)
    except images.ImageError as e:
        raise StoreError(f"frame {frame.robot_id}/{frame.camera}#{frame.seq}: {e}") from e


def load_run(path: str | Path, conf: FleetConfig | None = None, max_pose_gap_s: float = 1.0) -> list[RefFrame]:
    """Keyframes of one clean-run MCAP (frames whose stamp has an interpolable base pose)."""
    from fleet.messages import Frame, PoseMsg
    from store.mcap_io import read_camera_info, read_messages

    path = Path(path)
    from fleet.ros import is_bag

    if is_bag(path):
        raise StoreError(f"clean run {path} is a ROS bag: convert it first with "
                         f"`fleetwatch store import {path} --robot ROBOT --out RUN.mcap` and serve RUN.mcap")
    if not path.is_file():
        raise StoreError(f"clean run {path} does not exist")
    from store.mcap_io import McapFormatError

    poses: dict[str, list[StampedPose]] = {}
    frames: list[Frame] = []
    try:  # empty, garbage or damaged: one clear error naming the file and the byte offset
        infos = read_camera_info(path)
        for msg in read_messages(path):
            if isinstance(msg, PoseMsg):
                poses.setdefault(msg.robot_id, []).append(StampedPose(msg.stamp, msg.pose))
            elif isinstance(msg, Frame):
                frames.append(msg)
    except McapFormatError as e:
        raise StoreError(f"clean run {e}") from e
    for buf in poses.values():
        buf.sort(key=lambda p: p.stamp)
    out: list[RefFrame] = []
    skipped = bad = 0
    for f in frames:
        ext = infos[(f.robot_id, f.camera)][1] if (f.robot_id, f.camera) in infos else \
            _extrinsics(conf, f.robot_id, f.camera)
        if ext is None:
            raise StoreError(f"{path}: no camera_info for {f.robot_id}/{f.camera} and it is not in fleet.toml; "
                             "cannot place its frames")
        base = interpolate(poses.get(f.robot_id, []), f.stamp, max_gap=max_pose_gap_s)
        if base is None:
            skipped += 1
            continue
        try:
            jpeg = _to_jpeg(f)
        except StoreError as e:  # one bad frame (a bomb, a mislabelled image) costs that frame only
            bad += 1
            log.warning("%s: skipping %s", path, e)
            continue
        out.append(RefFrame(f"{path.stem}/{f.robot_id}/{f.camera}/{f.seq}", f.robot_id, f.camera, f.stamp,
                            base.compose(ext), jpeg, str(path)))
    if bad:
        log.warning("%s: %d frames refused (image header: over the pixel cap, mislabelled or corrupt)", path, bad)
    if skipped:
        log.warning("%s: %d frames have no base pose within %.1f s; not used as references", path, skipped,
                    max_pose_gap_s)
    if not out:
        raise StoreError(f"{path}: no frame with a pose ({len(frames)} frames, "
                         f"{sum(map(len, poses.values()))} poses); is this a clean run?")
    log.info("%s: %d keyframes", path, len(out))
    return out


def _fingerprint(pipeline: Any, preset: str, pipeline_conf: dict) -> str:
    be = pipeline.backend
    blob = json.dumps({"backend": be.name, "settings": be.settings(), "preset": preset,
                       "pipeline": pipeline_conf}, sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()[:10]


class _BackendState:
    """Features and calibrations of one backend (guarded by its lock)."""

    def __init__(self, pipeline: Any, fingerprint: str) -> None:
        self.pipeline = pipeline
        self.fingerprint = fingerprint
        self.lock = threading.Lock()
        self.features: dict[str, Any] = {}  # keyframe id -> Features
        self.dense: OrderedDict[str, Any] = OrderedDict()  # keyframe id -> DenseFeatures (the last dense_keep)
        self.calibration: dict[str, Any] = {}  # camera -> Calibration
        self.loaded_runs: set[str] = set()
        self.dirty_runs: set[str] = set()



def _write_cache(path: Path, blobs: dict[str, bytes], what: str) -> None:
    """Write a cache file atomically (temporary file, then rename); a failure is a warning, not fatal."""
    tmp = path.with_suffix(".tmp")
    try:
        tmp.write_bytes(msgspec.msgpack.encode(blobs))
        tmp.replace(path)
    except OSError as e:
        log.warning("cannot write %s cache %s: %s", what, path, e)


class ReferenceStore:
    """Keyframes by camera, features and Δ per backend; thread-safe answers to ``ReferenceQuery``."""

    def __init__(self, frames: Sequence[RefFrame], conf: FleetConfig, serve_conf: dict[str, Any] | None = None,
                 pipeline_factory: Any = None) -> None:
        from fleet.index import KeyframeIndex

        self.conf = conf
        self.serve_conf = merge_conf(default_conf, serve_conf, "store serve")
        self._factory = pipeline_factory or functools.partial(build_pipeline, conf)
        self.by_camera: dict[str, list[RefFrame]] = {}
        for f in frames:
            self.by_camera.setdefault(f.camera, []).append(f)
        for v in self.by_camera.values():
            v.sort(key=lambda f: (f.robot_id, f.stamp))
        self.index = {cam: KeyframeIndex([f.camera_pose for f in v]) for cam, v in self.by_camera.items()}
        self._backends: dict[str, _BackendState] = {}
        self._lock = threading.Lock()
        self.n_queries = 0
        self.n_errors = 0
        self._last_save = 0.0

    def __len__(self) -> int:
        return sum(len(v) for v in self.by_camera.values())

    # -- backends, features, calibration
    def backend(self, name: str) -> _BackendState:
        with self._lock:
            st = self._backends.get(name)
            if st is None:
                pipe = self._factory(name)
                n = int(self.serve_conf["torch_threads"])
                torch = sys.modules.get("torch")
                if n > 0 and torch is not None:  # after the backend's own setting: the store's wins
                    torch.set_num_threads(n)
                st = self._backends[name] = _BackendState(
                    pipe, _fingerprint(pipe, self.conf.detector.preset, self.conf.detector.pipeline))
            return st

    def _cache_path(self, run: str, st: _BackendState, what: str, runs: list[str] | None = None) -> Path:
        """Cache file beside ``run``, named by backend settings *and* the runs' identity (size, mtime), so a
        re-recorded run or an added run never serves stale features or a stale Δ."""
        ext = "json" if what == "calib" else "msgpack"
        h = hashlib.sha1()
        for r in sorted(runs or [run]):
            try:
                stat = os.stat(r)
                h.update(f"{r}:{stat.st_size}:{stat.st_mtime_ns};".encode())
            except OSError:
                h.update(f"{r}:missing;".encode())
        return Path(f"{run}.{what}-{st.pipeline.backend.name}-{st.fingerprint}-{h.hexdigest()[:8]}.{ext}")

    def _load_cache(self, st: _BackendState, run: str) -> None:
        if run in st.loaded_runs or not run or not self.serve_conf["cache"]:
            return
        st.loaded_runs.add(run)
        p = self._cache_path(run, st, "features")
        if p.is_file():
            try:
                blobs = msgspec.msgpack.decode(p.read_bytes(), type=dict[str, bytes])
                st.features.update({k: Features.from_bytes(v) for k, v in blobs.items()})
                log.info("%s: %d cached feature sets", p, len(blobs))
            except (msgspec.DecodeError, msgspec.ValidationError, ValueError) as e:
                log.warning("%s: unreadable feature cache (%s); re-extracting", p, e)
        p = self._cache_path(run, st, "dense")
        if p.is_file() and int(self.serve_conf["dense_keep"]) > 0:
            try:
                blobs = msgspec.msgpack.decode(p.read_bytes(), type=dict[str, bytes])
                for k, v in blobs.items():
                    self._keep_dense(st, k, DenseFeatures.from_bytes(v))
                log.info("%s: %d cached dense maps", p, len(blobs))
            except (msgspec.DecodeError, msgspec.ValidationError, ValueError) as e:
                log.warning("%s: unreadable dense-map cache (%s); recomputing on use", p, e)

    def save_cache(self, min_interval_s: float = 0.0) -> None:
        """Write the feature caches of runs that gained features (at most every ``min_interval_s``)."""
        if not self.serve_conf["cache"]:
            return
        now = time.monotonic()
        if min_interval_s and now - self._last_save < min_interval_s:
            return
        self._last_save = now
        for st in list(self._backends.values()):
            with st.lock:
                runs, st.dirty_runs = st.dirty_runs, set()
                for run in runs:
                    ids = {f.keyframe_id for v in self.by_camera.values() for f in v if f.run == run}
                    _write_cache(self._cache_path(run, st, "features"),
                                 {k: st.features[k].to_bytes() for k in ids if k in st.features}, "feature")
                    dense = {k: st.dense[k].to_bytes() for k in ids if k in st.dense}
                    if dense:
                        _write_cache(self._cache_path(run, st, "dense"), dense, "dense-map")

    def features(self, name: str, frames: Iterable[RefFrame]) -> list[Any]:
        """Features of ``frames`` for backend ``name``, extracted on first use and cached."""
        st = self.backend(name)
        out = []
        for f in frames:
            with st.lock:
                self._load_cache(st, f.run)
                feats = st.features.get(f.keyframe_id)
                if feats is None:
                    feats = self._extract(st, f)
            out.append(feats)
        return out

    def _extract(self, st: _BackendState, f: RefFrame) -> Any:
        """Features of one keyframe (and, where the pipeline has one, its dense map from the same pass)."""
        return self._put(st, f, *self._compute(st, f))

    @staticmethod
    def _compute(st: _BackendState, f: RefFrame) -> tuple[Any, Any]:
        try:
            img = images.decode(f.jpeg, "jpeg")
        except images.ImageError as e:
            raise StoreError(f"keyframe {f.keyframe_id}: {e}") from e
        both = getattr(st.pipeline, "extract_with_dense", None)
        return both(img) if both is not None else (st.pipeline.extract(img), None)

    def _put(self, st: _BackendState, f: RefFrame, feats: Any, dense: Any) -> Any:
        st.features[f.keyframe_id] = feats
        if dense is not None:
            self._keep_dense(st, f.keyframe_id, dense)
        if f.run:
            st.dirty_runs.add(f.run)
        return feats

    def _keep_dense(self, st: _BackendState, kid: str, dense: Any) -> None:
        st.dense[kid] = dense
        st.dense.move_to_end(kid)
        while len(st.dense) > max(0, int(self.serve_conf["dense_keep"])):
            st.dense.popitem(last=False)

    def dense_maps(self, name: str, frames: Iterable[RefFrame]) -> list[Any]:
        """Dense maps of ``frames`` for backend ``name`` (None where its pipeline has none); a map no longer
        (or never) in memory is computed again with the features (the same result as the cached ones)."""
        st = self.backend(name)
        if not getattr(st.pipeline, "wants_dense", False):
            return [None for _ in frames]
        out = []
        for f in frames:
            with st.lock:
                self._load_cache(st, f.run)
                d = st.dense.get(f.keyframe_id)
                if d is None:
                    self._extract(st, f)
                    d = st.dense.get(f.keyframe_id)
                else:
                    st.dense.move_to_end(f.keyframe_id)
            out.append(d)
        return out

    def calibration(self, camera: str, name: str) -> Any | None:
        """Δ calibration of ``camera`` for backend ``name`` from consecutive clean-run frames (cached)."""
        st = self.backend(name)
        with st.lock:
            if camera in st.calibration:
                return st.calibration[camera]
        frames = self.by_camera.get(camera)
        if not frames:
            return None
        runs = sorted({f.run for f in frames if f.run})
        cpath = self._cache_path(runs[0], st, "calib", runs) if runs and self.serve_conf["cache"] else None
        if cpath is not None and cpath.is_file():
            try:
                from detector.calibrate import CALIBRATION_VERSION, Calibration

                cal = msgspec.json.decode(cpath.read_bytes(), type=dict[str, Calibration]).get(camera)
                if cal is not None and cal.version >= CALIBRATION_VERSION:  # older caches lack eps: redo
                    with st.lock:
                        st.calibration[camera] = cal
                    return cal
            except (msgspec.DecodeError, msgspec.ValidationError, ValueError, ImportError) as e:
                log.warning("%s: unreadable calibration cache (%s); recalibrating", cpath, e)
        pairs, rule = self._calibration_pairs(frames)
        if not pairs:
            log.warning("camera %s: no pair of clean-run frames to calibrate Δ from", camera)
            return None
        from detector.calibrate import calibrate, switches_method

        feats = self.features(name, [f for pair in pairs for f in pair])  # the pipeline's features, cached
        t0 = time.perf_counter()
        cal = calibrate(st.pipeline.backend, list(zip(feats[0::2], feats[1::2], strict=True)), camera=camera,
                        pair_names=[f"{a.keyframe_id} → {b.keyframe_id}" for a, b in pairs], pair_rule=rule,
                        min_pts=int(getattr(st.pipeline, "conf", {}).get("min_pts", 5)))
        if self.serve_conf["method_check"] and switches_method(st.pipeline):
            cal = self._check_method(name, cal, frames)
        log.info("camera %s, backend %s: Δ = %.3f, DBSCAN eps = %.1f px, method %s from %d clean pairs (%s; %.1f s)",
                 camera, name, cal.delta, cal.eps or 0.0, cal.method or "of the preset", len(pairs), rule,
                 time.perf_counter() - t0)
        with st.lock:
            st.calibration[camera] = cal
            all_cal = dict(st.calibration)
        if cpath is not None:
            try:
                cpath.write_bytes(msgspec.json.encode(all_cal))
            except OSError as e:
                log.warning("cannot write calibration cache %s: %s", cpath, e)
        return cal

    def _check_method(self, name: str, cal: Any, frames: list[RefFrame]) -> Any:
        """``cal`` with the camera's method chosen on clean-run keyframes of one robot a revisit's baseline apart
        (``detector.calibrate.method_pairs`` / ``check_method``: the homography method where it stays quiet,
        else the preset's)."""
        from detector.calibrate import check_camera_method, method_pairs, with_method

        st = self.backend(name)
        idx, rule = method_pairs([f.camera_pose for f in frames], int(self.serve_conf["method_pairs"]),
                                 groups=[f.robot_id for f in frames])
        chosen = [(frames[i], frames[j]) for i, j in idx if frames[j].stamp > frames[i].stamp]
        threads = int(self.serve_conf["prepare_threads"]) or _usable_cores()  # as the first start's extraction
        chk = check_camera_method(st.pipeline, chosen, rule,
                                  lambda f: (images.decode(f.jpeg, "jpeg"), self.features(name, [f])[0]),
                                  cal.delta, cal.eps, workers=max(1, min(threads, len(chosen))))
        log.info("camera %s: %s", cal.camera, chk.why)
        return with_method(cal, chk)

    def _calibration_pairs(self, frames: list[RefFrame]) -> tuple[list[tuple[RefFrame, RefFrame]], str]:
        """Clean pairs of one camera by ``detector.calibrate.choose_pairs`` (sideways / yaw by pose, else
        frames i, i + stride of one robot's run), and the rule that chose them."""
        from detector.calibrate import choose_pairs

        stride = max(1, int(self.serve_conf["calibration_stride"]))
        n = int(self.serve_conf["calibration_pairs"])
        chosen, rule = choose_pairs([f.camera_pose for f in frames], n, stride,
                                    groups=[f.robot_id for f in frames])
        pairs = [(frames[i], frames[j]) for i, j in chosen if frames[j].stamp > frames[i].stamp]
        return pairs, rule

    def prepare(self, name: str, stop_event: Any = None, progress: Any = None) -> bool:
        """Extract every keyframe's features and calibrate every camera for ``name`` (then cache).

        ``progress(step, done, total)`` is told after every keyframe and calibration (the first start of
        ``fleetwatch up`` shows it). Returns False when ``stop_event`` interrupted it (what was extracted is
        cached all the same).
        """
        t0 = time.perf_counter()
        last_log = t0
        total = len(self)
        done = 0

        def tell(step: str, i: int, n: int) -> None:
            if progress is not None:
                try:
                    progress(step, i, n)
                except Exception:  # noqa: BLE001 - a broken progress sink must not stop the store
                    log.debug("progress sink failed", exc_info=True)

        st = self.backend(name)
        frames = [f for v in self.by_camera.values() for f in v]
        with st.lock:
            for run in sorted({f.run for f in frames}):
                self._load_cache(st, run)  # cached features first: a file read
            missing = [f for f in frames if f.keyframe_id not in st.features]
        done = total - len(missing)
        step = f"reference features ({name})"
        tell(step, done, total)
        n_par = int(self.serve_conf["prepare_threads"]) or _usable_cores()
        with _torch_threads(1 if n_par > 1 else 0), ThreadPoolExecutor(max(1, n_par), "store-prepare") as ex:
            # one keyframe per core at a time, one torch thread each (2.4-3.1× faster than one keyframe at a
            # time with two torch threads, measured on the 2-core machine under load: BENCHMARKS.md)
            pending = {ex.submit(self._compute, st, f): f for f in missing}
            try:
                for fut in as_completed(pending):
                    with st.lock:
                        self._put(st, pending[fut], *fut.result())
                    done += 1
                    tell(step, done, total)
                    if stop_event is not None and stop_event.is_set():
                        return False
                    self.save_cache(min_interval_s=30.0)  # an interrupted first start keeps what it extracted
                    if time.perf_counter() - last_log > 3.0:
                        last_log = time.perf_counter()
                        log.info("%s: %d/%d keyframes, %.0f s", step, done, total, last_log - t0)
            finally:
                for fut in pending:
                    fut.cancel()
                self.save_cache()
        for i, cam in enumerate(self.by_camera):
            tell(f"self-calibrating Δ, eps and the method ({name})", i, len(self.by_camera))
            self.calibration(cam, name)
            tell(f"self-calibrating Δ, eps and the method ({name})", i + 1, len(self.by_camera))
        log.info("backend %s ready for %d keyframes in %.1f s", name, len(self), time.perf_counter() - t0)
        return True

    # -- queries
    def answer(self, q: Any) -> Any:
        """``ReferenceQuery`` → ``ReferenceReply``: top-k admissible keyframes with features and Δ."""
        from fleet.messages import Keyframe, ReferenceReply

        self.n_queries += 1
        frames = self.by_camera.get(q.camera)
        if not frames:
            return ReferenceReply([], reason=f"the store has no reference keyframes for camera {q.camera!r} "
                                             f"(cameras: {sorted(self.by_camera)})")
        if q.top_k < 1 or not q.max_distance > 0 or not q.max_angle_deg > 0:
            return ReferenceReply([], reason=f"invalid limits top_k={q.top_k} max_distance={q.max_distance} "
                                             f"max_angle_deg={q.max_angle_deg}")
        cands = self.index[q.camera].query(q.camera_pose, q.max_distance, q.max_angle_deg, min(q.top_k, 16))
        if not cands:
            near = self.index[q.camera].query(q.camera_pose, 1e9, 180.0, 1)
            detail = (f"; nearest is {near[0].distance:.2f} m / {near[0].angle_deg:.0f}° away" if near else "")
            return ReferenceReply([], reason=f"no reference within {q.max_distance} m and {q.max_angle_deg}° "
                                             f"of the camera pose{detail}")
        chosen = [frames[c.index] for c in cands]
        feats: list[Any] = [None] * len(chosen)
        delta = eps = None
        method = ""
        if q.backend:
            feats = self.features(q.backend, chosen)
            cal = self.calibration(q.camera, q.backend)
            delta = None if cal is None else float(cal.delta)
            eps = None if cal is None or cal.eps is None else float(cal.eps)
            method = "" if cal is None else cal.method
            self.save_cache(min_interval_s=30.0)  # lazily extracted features: persisted now and then, and at exit
        dense: list[Any] = [None] * len(chosen)
        n_dense = min(max(0, int(getattr(q, "dense", 0))), len(chosen))
        if q.backend and n_dense:
            dense[:n_dense] = self.dense_maps(q.backend, chosen[:n_dense])
        kfs = [Keyframe(f.keyframe_id, f.camera, f.stamp, f.camera_pose, c.distance, c.angle_deg, f.jpeg, ft, dm)
               for f, c, ft, dm in zip(chosen, cands, feats, dense, strict=True)]
        return ReferenceReply(kfs, delta=delta, eps=eps, method=method)

    def calibrations(self, name: str, camera: str | None = None) -> dict[str, Any]:
        cams = [camera] if camera else sorted(self.by_camera)
        out = {}
        for cam in cams:
            cal = self.calibration(cam, name)
            if cal is not None:
                out[cam] = cal
        return out


# --- the service -------------------------------------------------------------------------------------------
def _reply_reference(store: ReferenceStore, query: Any) -> None:
    from fleet import messages

    try:
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            q = messages.decode(payload, messages.ReferenceQuery)
        except messages.MessageError as e:
            store.n_errors += 1
            log.warning("malformed reference query: %s", e)
            query.reply_err(f"malformed ReferenceQuery: {e}".encode())
            return
        try:
            reply = store.answer(q)
        except Exception as e:  # noqa: BLE001 - a failing query must never stop the store
            store.n_errors += 1
            log.exception("reference query for %s/%s failed", q.robot_id, q.camera)
            query.reply_err(f"store failed on this query: {type(e).__name__}: {e}".encode())
            return
        query.reply(query.key_expr, messages.encode(reply))
    finally:
        query.drop()


def _reply_calibration(store: ReferenceStore, query: Any, default_backend: str) -> None:
    from fleet.features import ENCODER

    try:
        params: dict[str, str] = {}
        try:
            if query.payload is not None and query.payload.to_bytes():
                params = msgspec.msgpack.decode(query.payload.to_bytes(), type=dict[str, str])
            cals = store.calibrations(params.get("backend") or default_backend, params.get("camera"))
            query.reply(query.key_expr, ENCODER.encode({k: msgspec.to_builtins(v) for k, v in cals.items()}))
        except (msgspec.DecodeError, msgspec.ValidationError) as e:
            query.reply_err(f"malformed calibration request (expected msgpack {{camera, backend}}): {e}".encode())
        except Exception as e:  # noqa: BLE001
            log.exception("calibration request failed")
            query.reply_err(f"store failed on this request: {type(e).__name__}: {e}".encode())
    finally:
        query.drop()


def main(conf: FleetConfig, runs: Sequence[str | Path] | None = None, stop_event: Any = None, *,
         serve_conf: dict[str, Any] | None = None, ready_event: Any = None, session: Any = None,
         connect: Sequence[str] | None = None, listen: Sequence[str] | None = None,
         store: ReferenceStore | None = None, pipeline_factory: Any = None, progress_out: Any = None) -> int:
    """Serve the clean runs until ``stop_event``; ``ready_event`` is set once queries are answered.

    ``progress_out`` (anything with ``put_nowait``, e.g. a multiprocessing queue) gets ``(step, done,
    total)`` tuples while the runs load and the features and calibration are prepared; a full queue drops
    them (progress is advice, never a reason to wait).

    ``runs`` default to ``store.runs`` of the config (relative to ``store.root``). A given ``session`` is
    used as is (not closed); otherwise the bus is joined (``bus.join`` with ``connect`` / ``listen``) once
    the runs are loaded and prepared, and left at the end.
    ``pipeline_factory(backend_name)`` replaces ``build_pipeline`` (tests, benchmarks).
    """
    from fleet import keys

    stop_event = stop_event or threading.Event()
    sconf = merge_conf(default_conf, serve_conf, "store serve")

    def progress(step: str, done: int, total: int) -> None:
        if progress_out is not None:
            try:
                progress_out.put_nowait((step, int(done), int(total)))
            except Exception:  # noqa: BLE001 - queue.Full and friends: drop this update
                pass

    if store is None:
        paths = [Path(p) for p in runs] if runs else [conf.path(conf.store.root) / r for r in conf.store.runs]
        if not paths:
            raise ConfigError("store serve: no clean run given (--run FILE.mcap or store.runs in fleet.toml)")
        frames: list[RefFrame] = []
        for i, p in enumerate(paths):
            progress("loading the clean runs", i, len(paths))
            frames += load_run(p, conf, sconf["max_pose_gap_s"])
        progress("loading the clean runs", len(paths), len(paths))
        store = ReferenceStore(frames, conf, sconf, pipeline_factory)
        if sconf["eager"]:
            progress(f"loading the {conf.detector.backend} models", 0, 0)
            store.backend(conf.detector.backend)  # the models load now, under their own progress step
    if sconf["eager"] and not store.prepare(conf.detector.backend, stop_event, progress):
        log.info("store stopped while preparing features")
        return 0
    pool = ThreadPoolExecutor(max_workers=int(sconf["workers"]), thread_name_prefix="store-query")
    recorder = None
    with bus.joined(conf.bus, session, connect=connect, listen=listen) as sess:
        try:
            site = conf.site
            qa = sess.declare_queryable(keys.store_reference(site),
                                        lambda q: pool.submit(_reply_reference, store, q))
            qc = sess.declare_queryable(keys.store_calibration(site),
                                        lambda q: pool.submit(_reply_calibration, store, q, conf.detector.backend))
            if conf.store.record_anomalies:
                recorder = _start_recorder(conf, sess)
            log.info("store serving %d keyframes (%s) on %s", len(store),
                     ", ".join(f"{c}: {len(v)}" for c, v in store.by_camera.items()), keys.store_reference(site))
            if ready_event is not None:
                ready_event.set()
            status_pub = sess.declare_publisher(keys.store_status(site))
            last_status = 0.0
            while not stop_event.wait(0.2):
                if time.monotonic() - last_status >= float(sconf["status_s"]):
                    last_status = time.monotonic()
                    _publish_status(status_pub, store, recorder)
            status_pub.undeclare()
            qa.undeclare()
            qc.undeclare()
        finally:
            if recorder is not None:
                _stop_recorder(recorder)
            pool.shutdown(wait=True, cancel_futures=True)
            store.save_cache()
    log.info("store stopped (%d queries, %d errors)", store.n_queries, store.n_errors)
    return 0


def _publish_status(pub: Any, store: ReferenceStore, recorder: _Recorder | None) -> None:
    """``StoreStats`` on the bus: the monitor shows the recorder's alarm (a full disk) to operators."""
    from fleet import messages

    rec = recorder.writer.status() if recorder is not None else {}
    msg = messages.StoreStats(time.time(), len(store), store.n_queries, store.n_errors, **rec)
    try:
        pub.put(messages.encode(msg))
    except Exception:  # noqa: BLE001 — health reporting never stops the store
        log.debug("cannot publish store status", exc_info=True)


class _Recorder:
    """``store.record.record_anomalies`` in a thread with its own writer and stop event."""

    def __init__(self, conf: FleetConfig, session: Any) -> None:
        from store.record import ResilientRecording

        self.path = conf.path(conf.store.root) / (time.strftime("anomalies-%Y%m%d-%H%M%S") + f"-{os.getpid()}.mcap")
        # a full disk is an alarm (StoreStats.alarm, shown by the monitor) and recording resumes with space
        self.writer = ResilientRecording(self.path, metadata={"kind": "anomalies", "site": conf.site})
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, args=(session, conf.site), name="store-recorder",
                                       daemon=True)
        self.thread.start()
        log.info("recording anomaly reports to %s", self.path)

    def _run(self, session: Any, site: str) -> None:
        from store import record

        try:
            record.record_anomalies(session, self.writer, site, self.stop)
        except Exception:  # noqa: BLE001 - a failing recorder must not stop the store
            log.exception("the anomaly recorder failed")

    def close(self) -> None:
        self.stop.set()
        self.thread.join(10.0)
        self.writer.close()


def _start_recorder(conf: FleetConfig, session: Any) -> _Recorder:
    return _Recorder(conf, session)


def _stop_recorder(handle: _Recorder) -> None:
    try:
        handle.close()
    except Exception:  # noqa: BLE001 - shutting down: log, keep closing the rest
        log.exception("closing the anomaly recorder failed")
