"""Comparison workers in processes of their own: one per core, one torch thread each, in one detector service.

Why processes and not threads: the pipeline's Python and NumPy glue between the network calls holds the GIL,
so two comparison threads in one process wait for each other, and torch's own two intra-op threads parallelise
only the network layers (at 640×480 one thread per process beat two threads in one process on this 2-core
machine, NOTES.md / BENCHMARKS.md). A user still runs one detector process per host: the service spawns its
workers and talks to each over a pipe; the bus, the pose buffer, the store queries and publishing stay in the
service process.

``WorkerPipeline`` is a ``PipelineLike`` (``extract``, ``compare``, ``backend``): the service's worker thread
that owns it calls it as it would call an in-process ``Pipeline``, and gets the same results — the child
builds its pipeline with the same ``build_pipeline`` from the same ``FleetConfig`` (only its thread count
differs, which changes no result). Images and features travel pickled (~1 ms per 640×480 frame).

Failure: an exception in the child comes back and is raised in the caller (the service turns it into that
frame's ``cannot_compare``); a child that dies (killed, out of memory) fails the call in flight with a
``WorkerError`` and is started again on the next call, so one bad frame never stops the service.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import pickle
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from detector.features import Backend, FeatureError, Features, Matches
from fleet.conf import ConfigError
from fleet.features import DenseFeatures

if TYPE_CHECKING:
    from fleet.config import FleetConfig
    from fleet.report import Report

log = logging.getLogger(__name__)

_SPAWN = mp.get_context("spawn")  # a Zenoh session must never be forked (NOTES.md); workers open none anyway
_OPS = frozenset({"extract", "match", "compare", "compare_traced"})


class WorkerError(RuntimeError):
    """A worker process that could not start or that died during a call; the message says which and why."""


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, e.g. a container's share), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def resolve_workers(setting: Any) -> int:
    """``workers`` setting (``"auto"`` or an integer ≥ 1) → number of comparison workers."""
    if setting == "auto":
        return usable_cores()
    if isinstance(setting, bool) or not isinstance(setting, int) or setting < 1:
        raise ConfigError(f"detector workers = {setting!r}: expected \"auto\" or an integer ≥ 1")
    return setting


@dataclass
class LightTrace:
    """What a comparison's ``Trace`` tells the service (confirmation): the query keypoints and which of them
    were statically matched; the trace's image-sized maps stay in the worker."""

    query_kp: np.ndarray
    query_matched: np.ndarray


class RemoteBackend(Backend):
    """The worker's backend as the service sees it: its name and settings (Δ defaults, logs, queries);
    the work itself happens in the worker process."""

    def __init__(self, name: str, settings: dict[str, Any]) -> None:
        super().__init__(None)
        self.name = name  # type: ignore[misc]  # the instance names the remote backend
        self._settings = dict(settings)

    def extract(self, image: Any) -> Features:
        raise FeatureError(f"backend {self.name!r} runs in a worker process: call the WorkerPipeline")

    def match(self, ref: Features, query: Features) -> Matches:
        raise FeatureError(f"backend {self.name!r} runs in a worker process: call the WorkerPipeline")

    def settings(self) -> dict[str, Any]:
        return dict(self._settings)


def _serve(conn: Any, conf: FleetConfig, threads: int) -> None:
    """The worker process: build the pipeline, then answer (op, args) until the pipe closes."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the service stops us
    try:
        import cv2

        cv2.setNumThreads(threads)
        from detector.factory import build_pipeline

        pipe = build_pipeline(conf, threads=threads)
        conn.send(("ready", pipe.backend.name, {"settings": pipe.backend.settings(),
                                                "wants_dense": bool(getattr(pipe, "wants_dense", False))}))
    except Exception as e:  # noqa: BLE001 - report why, the parent raises it
        conn.send(("error", f"{type(e).__name__}: {e}", None))
        return
    while True:
        try:
            op, args = conn.recv()
        except (EOFError, OSError):
            return
        if op == "close":
            return
        t = time.process_time()
        try:
            if op not in _OPS:
                raise ValueError(f"unknown worker operation {op!r}")
            kind, value = "ok", getattr(pipe.backend if op == "match" else pipe, op)(*args)
            if op == "compare_traced":  # the trace's keypoint status travels, not its full-size images
                value = (value[0], LightTrace(value[1].query_kp, value[1].query_matched))
        except Exception as e:  # noqa: BLE001 - one bad frame must never stop the worker
            kind, value = "err", e
            try:
                pickle.dumps(e)
            except Exception:  # noqa: BLE001 - an exception that does not pickle travels as text
                value = RuntimeError(f"{type(e).__name__}: {e}")
        conn.send((kind, value, (time.process_time() - t) * 1e3))


class WorkerPipeline:
    """A ``PipelineLike`` whose work runs in a child process (see the module docstring). Calls from several
    threads take turns (the service gives each worker thread its own, and lends an idle one for a matching
    ahead: ``detector.compare.Spares``); ``cpu_ms`` counts the calling thread's calls only."""

    def __init__(self, conf: FleetConfig, name: str = "worker", threads: int = 1, start: bool = True,
                 start_timeout_s: float = 600.0) -> None:
        self.conf, self.name, self.threads, self.start_timeout_s = conf, name, int(threads), start_timeout_s
        self._lock = threading.Lock()
        self._proc: Any = None
        self._conn: Any = None
        self.backend: Backend | None = None
        self.wants_dense = False  # the worker's pipeline uses dense maps (the store then sends the references')
        self.cpu_total_ms = 0.0  # CPU time of the worker process spent in calls (its one thread)
        self._cpu = threading.local()  # … per calling thread: a frame's cost excludes another thread's calls
        self.restarts = 0
        if start:
            self.begin()
            self.wait_ready()

    # -- lifecycle
    def begin(self) -> None:
        """Start the child (returns at once; ``wait_ready`` waits for its models)."""
        parent, child = _SPAWN.Pipe()
        self._proc = _SPAWN.Process(target=_serve, args=(child, self.conf, self.threads), name=self.name,
                                    daemon=True)
        self._proc.start()
        child.close()
        self._conn = parent

    def wait_ready(self) -> None:
        """Block until the child has built its pipeline; a child that fails raises ``WorkerError``."""
        deadline = time.monotonic() + self.start_timeout_s
        while not self._conn.poll(0.2):
            if not self._proc.is_alive():
                raise WorkerError(f"{self.name} exited with code {self._proc.exitcode} while starting")
            if time.monotonic() > deadline:
                self.close()
                raise WorkerError(f"{self.name} not ready after {self.start_timeout_s:.0f} s")
        try:
            kind, name, info = self._conn.recv()
        except (EOFError, OSError) as e:
            raise WorkerError(f"{self.name} died while starting ({e})") from e
        if kind != "ready":
            self.close()
            if name.startswith("ConfigError: "):
                raise ConfigError(name[len("ConfigError: "):])
            raise WorkerError(f"{self.name} could not build its pipeline: {name}")
        self.backend = RemoteBackend(name, info["settings"])
        self.wants_dense = bool(info["wants_dense"])

    def close(self) -> None:
        """Stop the child (it finishes the call in flight first), then reap it."""
        conn, proc = self._conn, self._proc
        self._conn = self._proc = None
        if conn is not None:
            try:
                conn.send(("close", ()))
            except (OSError, ValueError):
                pass
            conn.close()
        if proc is not None:
            proc.join(10.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(5.0)

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    # -- calls
    def _call(self, op: str, *args: Any) -> Any:
        with self._lock:
            if not self.alive:
                self.restarts += 1
                log.warning("%s is not running (exit code %s); starting it again", self.name,
                            None if self._proc is None else self._proc.exitcode)
                self.close()
                self.begin()
                self.wait_ready()
            try:
                self._conn.send((op, args))
                kind, value, cpu_ms = self._conn.recv()
            except (EOFError, OSError) as e:
                code = self._proc.exitcode if self._proc is not None else None
                self.close()
                raise WorkerError(f"{self.name} died during {op} (exit code {code}); it restarts for the next "
                                  "frame") from e
            self.cpu_total_ms += cpu_ms
            self._cpu.ms = getattr(self._cpu, "ms", 0.0) + cpu_ms
        if kind == "err":
            raise value
        return value

    def extract(self, image: Any) -> Features:
        return self._call("extract", image)

    def match(self, ref: Features, query: Features) -> Matches:
        """The worker backend's ``match`` (the matching ahead of a confirmation runs on an idle worker)."""
        return self._call("match", ref, query)

    def compare(self, ref_image: Any, query_image: Any, ref_feats: Features | None = None,
                query_feats: Features | None = None, delta: float | None = None, eps: float | None = None,
                ref_dense: DenseFeatures | None = None, method: str | None = None,
                regions_needed: Any = None) -> Report:
        return self._call("compare", ref_image, query_image, ref_feats, query_feats, delta, eps, ref_dense, method,
                          regions_needed)

    def compare_traced(self, ref_image: Any, query_image: Any, ref_feats: Features | None = None,
                       query_feats: Features | None = None, delta: float | None = None, eps: float | None = None,
                       ref_dense: DenseFeatures | None = None, method: str | None = None,
                       regions_needed: Any = None, matches: Matches | None = None) -> tuple[Report, LightTrace]:
        """``Pipeline.compare_traced`` in the worker; the trace comes back as a ``LightTrace``.
        ``regions_needed`` travels pickled (``detector.compare.NeedsRegions`` is a plain object)."""
        return self._call("compare_traced", ref_image, query_image, ref_feats, query_feats, delta, eps, ref_dense,
                          method, regions_needed, matches)

    def cpu_ms(self) -> float:
        """CPU ms the worker process has spent in this thread's calls so far (differences give one frame's
        cost; ``cpu_total_ms``: all threads')."""
        return getattr(self._cpu, "ms", 0.0)


def start_pool(conf: FleetConfig, n: int, prefix: str = "worker") -> list[WorkerPipeline]:
    """``n`` workers with one thread each, started together (their models load in parallel)."""
    pool = [WorkerPipeline(conf, f"{prefix}{i}", threads=1, start=False) for i in range(n)]
    try:
        for w in pool:
            w.begin()
        for w in pool:
            w.wait_ready()
    except BaseException:
        for w in pool:
            w.close()
        raise
    return pool
