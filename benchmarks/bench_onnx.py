"""XFeat's backbone in ONNX Runtime against torch eager, fp32 and bf16 (a benchmark, not a test).

    pip install -e ".[onnx]"      # the optional extra (onnxruntime, onnx); `make test` installs it
    python benchmarks/bench_onnx.py [--rounds 3]

The backbone (``kornia.feature.XFeat.net``, the registry weights) is exported once with torch's TorchScript
ONNX exporter (opset 17, fixed 640×480 input) and run by ONNX Runtime's CPU execution provider with one
intra-op thread, beside torch eager in fp32 — the network as loaded (contiguous weights), in channels_last,
and as the backend builds it by default (``channels_last = true``, ``fold_batchnorm = true``: channels_last
with each BatchNorm folded into its convolution), the default with two frames batched into one forward pass
(as several robots' frames could be; per frame), and under bfloat16 autocast, one thread, on four generated
640×480 frames; CPU time of the call (median per round). The largest differences of the dense descriptor
output against the network as loaded are printed. The backend's ``runtime = "onnxruntime"``
(``detector.ort``) runs the same export inside ``extract``; its cost in the service's own call is
``bench_frame_cost.py --onnx``.
"""

from __future__ import annotations

import argparse
import copy
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    import cv2
    import numpy as np
    import torch

    try:
        import onnxruntime as ort
    except ImportError:
        print("onnxruntime is not installed (pip install onnxruntime onnx)", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    from detector.features import get_backend
    from detector.synth import make_pair

    be = get_backend("xfeat-lighterglue", {"threads": 1, "device": "cpu"})
    net = be._extractor.net.eval()  # the default: channels_last, BatchNorm folded
    flat = get_backend("xfeat-lighterglue", {"threads": 1, "device": "cpu", "channels_last": False,
                                             "fold_batchnorm": False})._extractor.net.eval()  # as loaded
    cl = copy.deepcopy(flat).to(memory_format=torch.channels_last)
    scenes = ("astronaut", "coffee", "chelsea", "procedural")
    tensors = [be._prepare(make_pair("added", scene=s, seed=i, size=(640, 480)).query, rgb=False)[0]
               for i, s in enumerate(scenes)]
    with tempfile.TemporaryDirectory() as d:
        path = str(Path(d) / "xfeat_backbone.onnx")
        torch.onnx.export(flat, (tensors[0],), path, input_names=["x"], output_names=["feats", "kpts", "heat"],
                          opset_version=17, dynamo=False)
        so = ort.SessionOptions()
        so.intra_op_num_threads = so.inter_op_num_threads = 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])

    def torch_ms(model: torch.nn.Module, bf16: bool = False) -> float:
        out = []
        for t in tensors:
            c = time.thread_time()
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                model(t)
            out.append((time.thread_time() - c) * 1e3)
        return float(np.median(out))

    def batched_ms(model: torch.nn.Module) -> float:  # two frames in one forward pass, per frame
        out = []
        for a, b in zip(tensors[0::2], tensors[1::2], strict=True):
            x = torch.cat([a, b]).contiguous(memory_format=torch.channels_last)
            c = time.thread_time()
            with torch.inference_mode():
                model(x)
            out.append((time.thread_time() - c) * 1e3 / 2)
        return float(np.median(out))

    def ort_ms() -> float:
        out = []
        for t in tensors:
            c = time.process_time()
            sess.run(None, {"x": t.numpy()})
            out.append((time.process_time() - c) * 1e3)
        return float(np.median(out))

    rows = [(torch_ms(flat), torch_ms(cl), torch_ms(net), batched_ms(net), torch_ms(flat, True), ort_ms())
            for _ in range(max(1, args.rounds))]
    with torch.inference_mode():
        ref = flat(tensors[-1])[0].numpy()
        diff_cl = float(np.abs(cl(tensors[-1])[0].numpy() - ref).max())
        diff_net = float(np.abs(net(tensors[-1])[0].numpy() - ref).max())
    diff = float(np.abs(sess.run(None, {"x": tensors[-1].numpy()})[0] - ref).max())
    import os

    print(f"`python benchmarks/bench_onnx.py --rounds {args.rounds}`: onnxruntime {ort.__version__}, torch "
          f"{torch.__version__}, one thread, load average {os.getloadavg()[0]:.2f}; CPU ms per 640×480 frame\n")
    print("| round | torch fp32 as loaded | channels_last | channels_last, BatchNorm folded (default) | the default, "
          "two frames in one pass (per frame) | torch bf16 autocast | ONNX Runtime fp32 |\n" + "|---" * 7 + "|")
    for i, r in enumerate(rows, 1):
        print("| " + " | ".join([str(i)] + [f"{v:.1f}" for v in r]) + " |")
    print(f"\nlargest difference of the dense descriptors from the network as loaded: channels_last {diff_cl:.2e}, "
          f"the default {diff_net:.2e}, ONNX Runtime {diff:.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
