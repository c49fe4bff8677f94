"""A network's forward pass in ONNX Runtime instead of torch eager, for CPUs (the optional ``[onnx]`` extra).

Why: on a CPU without bfloat16 units (most robot computers, and hosts of this project's machine kind
without AMX), XFeat's backbone as loaded costs about a third less in ONNX Runtime's CPU execution provider
than in torch eager in fp32 (``benchmarks/bench_onnx.py``: 83–86 against 55–57 ms a 640×480 frame, one
thread). Since the backend runs torch's backbone in channels_last with its BatchNorms folded (its defaults,
``detector.learned``), torch costs about the same here, so this stays an option for CPUs where it measures
faster. LighterGlue stays in torch: its point pruning changes the graph with the data.

``OrtModule`` wraps the torch module: its ``forward`` takes and returns torch tensors, so kornia's
``detectAndCompute`` and the forward hook that keeps the dense map (``detector.learned``) run unchanged.
The weights are the registry package's, already loaded into the torch module: it is exported with torch's
ONNX exporter on the first call of each input shape and the file cached (``cache_dir``), keyed by a digest of
the weights, the shape and the exporter, so a later process loads it in well under a second.
"""

from __future__ import annotations

import hashlib
import importlib.util
import logging
import os
import tempfile
import threading
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fleet.conf import ConfigError

log = logging.getLogger(__name__)

OPSET = 17
INSTALL = 'pip install -e ".[onnx]" in the fleetwatch checkout (onnxruntime and onnx)'


def available() -> bool:
    """Whether ONNX Runtime and the exporter's ``onnx`` package can be imported here."""
    return all(importlib.util.find_spec(m) is not None for m in ("onnxruntime", "onnx"))


def resolve_runtime(setting: Any, device: str, bf16: bool) -> str:
    """``runtime`` setting (``"auto"``, ``"torch"``, ``"onnxruntime"``) → the runtime of the extractor.

    ``"auto"``: ONNX Runtime where it can run the same computation (CPU, fp32) and is installed, else torch."""
    if setting not in ("auto", "torch", "onnxruntime"):
        raise ConfigError(f"runtime = {setting!r} must be \"auto\", \"torch\" or \"onnxruntime\"")
    fits = device == "cpu" and not bf16
    if setting == "onnxruntime":
        if not fits:
            raise ConfigError(f"runtime = \"onnxruntime\" runs on the CPU in float32 only (device {device!r}, "
                              f"bf16 {bf16}): use runtime = \"torch\" or \"auto\"")
        if not available():
            raise ConfigError(f"runtime = \"onnxruntime\" needs onnxruntime and onnx: {INSTALL}")
        return "onnxruntime"
    return "onnxruntime" if setting == "auto" and fits and available() else "torch"


def cache_dir() -> Path:
    """Where exported networks are kept: ``$FLEETWATCH_CACHE``, else ``$XDG_CACHE_HOME/fleetwatch``,
    else ``~/.cache/fleetwatch``."""
    if os.environ.get("FLEETWATCH_CACHE"):
        return Path(os.environ["FLEETWATCH_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "fleetwatch"


def _weights_digest(module: torch.nn.Module) -> str:
    h = hashlib.blake2b(digest_size=8)
    for name, t in module.state_dict().items():
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


class OrtModule(torch.nn.Module):
    """Runs ``module`` (a torch module taking one float32 tensor, returning a tensor or a tuple of them) in
    ONNX Runtime, one session per input shape; takes and returns torch tensors like the module. ``threads``:
    ONNX Runtime's intra-op threads (0: torch's current number)."""

    def __init__(self, module: torch.nn.Module, name: str, outputs: tuple[str, ...], threads: int = 0) -> None:
        super().__init__()
        self.torch_module = module.eval()
        self.onnx_name, self.outputs, self.threads = name, outputs, threads
        self.digest = _weights_digest(module)
        self._sessions: dict[tuple[int, ...], Any] = {}
        self._lock = threading.Lock()

    def forward(self, x: torch.Tensor) -> Any:
        sess = self._session(tuple(x.shape))
        out = sess.run(None, {"x": np.ascontiguousarray(x.detach().cpu().numpy(), np.float32)})
        res = tuple(torch.from_numpy(o) for o in out)
        return res if len(res) > 1 else res[0]

    def _session(self, shape: tuple[int, ...]) -> Any:
        with self._lock:  # threads may extract at once (the store's first start): one export per shape
            if shape not in self._sessions:
                self._sessions[shape] = self._load(shape)
            return self._sessions[shape]

    def _load(self, shape: tuple[int, ...]) -> Any:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads, so.inter_op_num_threads = int(self.threads or torch.get_num_threads()), 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        path = self._export(shape)
        try:
            return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001 - a damaged cache file: export it again, once
            log.warning("%s: cannot load %s (%s); exporting it again", self.onnx_name, path, e)
            path.unlink(missing_ok=True)
            return ort.InferenceSession(str(self._export(shape)), so, providers=["CPUExecutionProvider"])

    def _export(self, shape: tuple[int, ...]) -> Path:
        key = f"{self.onnx_name}-{self.digest}-{'x'.join(map(str, shape))}-opset{OPSET}-torch{torch.__version__}"
        path = cache_dir() / "onnx" / f"{key.replace('+', '_')}.onnx"
        if path.is_file():
            return path
        path.parent.mkdir(parents=True, exist_ok=True)
        log.info("%s: exporting to ONNX for input %s (once; cached in %s)", self.onnx_name, shape, path.parent)
        fd, tmp = tempfile.mkstemp(suffix=".onnx", dir=path.parent)
        os.close(fd)
        try:
            with warnings.catch_warnings(), torch.no_grad():
                warnings.simplefilter("ignore")  # the tracer's notes on Python control flow; the graph is fixed
                torch.onnx.export(self.torch_module, (torch.zeros(shape),), tmp, input_names=["x"],
                                  output_names=list(self.outputs), opset_version=OPSET, dynamo=False)
            os.replace(tmp, path)  # atomic: another process reading the cache never sees half a file
        finally:
            Path(tmp).unlink(missing_ok=True)
        return path
