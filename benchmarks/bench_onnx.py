"""XFeat's backbone in ONNX Runtime (and OpenVINO) against torch eager, fp32 and bf16 (a benchmark, not a test).

    pip install -e ".[onnx]"      # the optional extra (onnxruntime, onnx); `make test` installs it
    python benchmarks/bench_onnx.py [--rounds 3] [--openvino] [--lighterglue]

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

``--openvino`` (needs ``pip install openvino``, ~250 MB, not a dependency of fleetwatch): the same ONNX file
compiled by OpenVINO's CPU plugin (fp32 precision hint, one inference thread, latency hint), one more column.
``--lighterglue``: the other network, LighterGlue (the registry weights, as the backend builds it), on the
same frames' XFeat features (query against reference): kornia eager as the backend runs it (point pruning,
``width_confidence`` 0.95), eager without pruning, and — with ``--openvino`` — its six layers without pruning
(a fixed graph: an export cannot follow pruning's data-dependent point counts) converted by OpenVINO's PyTorch
frontend with dynamic point counts, CPU ms per match (median per round), and how many matches above Δ = 0.6
it shares with the default's. ONNX Runtime has no LighterGlue column: torch 2.13's TorchScript ONNX exporter
(opset 17) stopped on this graph with dynamic point counts (an IndexError in its ``transpose`` symbolic).
"""

from __future__ import annotations

import argparse
import copy
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--openvino", action="store_true", help="add OpenVINO's CPU plugin (pip install openvino)")
    ap.add_argument("--lighterglue", action="store_true", help="also time LighterGlue (eager, and in OpenVINO)")
    args = ap.parse_args(argv)
    import cv2
    import numpy as np
    import torch

    try:
        import onnxruntime as ort
    except ImportError:
        print("onnxruntime is not installed (pip install onnxruntime onnx)", file=sys.stderr)
        return 2
    ov = None
    if args.openvino:
        try:
            import openvino as ov
        except ImportError:
            print("--openvino: openvino is not installed (pip install openvino)", file=sys.stderr)
            return 2
    ov_conf = {"INFERENCE_NUM_THREADS": 1, "INFERENCE_PRECISION_HINT": "f32", "NUM_STREAMS": 1,
               "PERFORMANCE_HINT": "LATENCY"}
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
        ov_req = ov.Core().compile_model(path, "CPU", ov_conf).create_infer_request() if ov is not None else None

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

    def ov_ms() -> float:
        out = []
        for t in tensors:
            c = time.process_time()  # the plugin's own threads included
            ov_req.infer({0: t.numpy()})
            out.append((time.process_time() - c) * 1e3)
        return float(np.median(out))

    rows = [(torch_ms(flat), torch_ms(cl), torch_ms(net), batched_ms(net), torch_ms(flat, True), ort_ms())
            + ((ov_ms(),) if ov_req is not None else ()) for _ in range(max(1, args.rounds))]
    with torch.inference_mode():
        ref = flat(tensors[-1])[0].numpy()
        diff_cl = float(np.abs(cl(tensors[-1])[0].numpy() - ref).max())
        diff_net = float(np.abs(net(tensors[-1])[0].numpy() - ref).max())
    diff = float(np.abs(sess.run(None, {"x": tensors[-1].numpy()})[0] - ref).max())
    diff_ov = (float(np.abs(ov_req.infer({0: tensors[-1].numpy()})[0] - ref).max()) if ov_req is not None
               else None)
    import os

    flags = " ".join(a for a, on in (("--openvino", ov is not None), ("--lighterglue", args.lighterglue)) if on)
    print(f"`python benchmarks/bench_onnx.py --rounds {args.rounds}{' ' + flags if flags else ''}`: onnxruntime "
          f"{ort.__version__}{f', openvino {ov.__version__}' if ov is not None else ''}, torch {torch.__version__}, "
          f"one thread, load average {os.getloadavg()[0]:.2f}; CPU ms per 640×480 frame\n")
    cols = ["torch fp32 as loaded", "channels_last", "channels_last, BatchNorm folded (default)",
            "the default, two frames in one pass (per frame)", "torch bf16 autocast", "ONNX Runtime fp32"]
    cols += ["OpenVINO fp32"] if ov_req is not None else []
    print("| round | " + " | ".join(cols) + " |\n" + "|---" * (len(cols) + 1) + "|")
    for i, r in enumerate(rows, 1):
        print("| " + " | ".join([str(i)] + [f"{v:.1f}" for v in r]) + " |")
    print(f"\nlargest difference of the dense descriptors from the network as loaded: channels_last {diff_cl:.2e}, "
          f"the default {diff_net:.2e}, ONNX Runtime {diff:.2e}"
          + (f", OpenVINO {diff_ov:.2e}" if diff_ov is not None else ""))
    if args.lighterglue:
        lighterglue(be, ov, ov_conf, max(1, args.rounds))
    return 0


def lighterglue(be: Any, ov: Any, ov_conf: dict[str, Any], rounds: int) -> None:
    """LighterGlue per match: eager with the backend's pruning, eager without, OpenVINO without (when given)."""
    import numpy as np
    import torch
    from kornia.feature.lightglue import filter_matches, normalize_keypoints

    from detector.features import get_backend
    from detector.synth import make_pair

    unpruned = get_backend("xfeat-lighterglue", {"threads": 1, "device": "cpu", "width_confidence": -1})
    lg = unpruned._matcher.eval()

    class Layers(torch.nn.Module):
        """LightGlue's forward without pruning or early exit: projection, positional encoding, every layer,
        the last layer's log assignment (kornia's own submodules)."""

        def __init__(self) -> None:
            super().__init__()
            self.lg = lg  # a submodule: its weights are the traced graph's parameters

        def forward(self, k0: torch.Tensor, k1: torch.Tensor, d0: torch.Tensor, d1: torch.Tensor) -> torch.Tensor:
            lg = self.lg
            d0, d1 = lg.input_proj(d0), lg.input_proj(d1)
            e0, e1 = lg.posenc(k0), lg.posenc(k1)
            for layer in lg.transformers:
                d0, d1 = layer(d0, d1, e0, e1)
            return lg.log_assignment[-1](d0, d1)[0]

    scenes = ("astronaut", "coffee", "chelsea", "procedural")
    pairs = []
    for i, sc in enumerate(scenes):
        p = make_pair("added", scene=sc, seed=i, size=(640, 480))
        pairs.append((be.extract(p.ref), be.extract(p.query)))

    def inputs(rf: Any, qf: Any) -> tuple[torch.Tensor, ...]:
        def kp(f: Any) -> torch.Tensor:
            return normalize_keypoints(torch.from_numpy(np.asarray(f.keypoints, np.float32))[None],
                                       torch.tensor([f.image_size], dtype=torch.float32))

        return kp(rf), kp(qf), torch.from_numpy(rf.descriptors)[None], torch.from_numpy(qf.descriptors)[None]

    req = None
    if ov is not None:
        dim = pairs[0][0].descriptors.shape[1]
        dyn = [ov.PartialShape([1, -1, 2])] * 2 + [ov.PartialShape([1, -1, dim])] * 2
        with torch.no_grad():
            model = ov.convert_model(Layers().eval(), example_input=inputs(*pairs[0]), input=dyn)
        req = ov.Core().compile_model(model, "CPU", ov_conf).create_infer_request()

    def above(ms: np.ndarray, m0: np.ndarray, th: float = 0.6) -> set[tuple[int, int]]:
        return {(i, int(j)) for i, j in enumerate(m0) if j > -1 and ms[i] > th}

    names = ["eager, pruning 0.95 (the backend)", "eager, no pruning"] + (["OpenVINO, no pruning"] if req else [])
    table, shared = [], []
    for _ in range(rounds):
        t: dict[str, list[float]] = {n: [] for n in names}
        for rf, qf in pairs:
            c = time.process_time()
            m = be.match(rf, qf)
            t[names[0]].append((time.process_time() - c) * 1e3)
            c = time.process_time()
            unpruned.match(rf, qf)
            t[names[1]].append((time.process_time() - c) * 1e3)
            if req is not None:
                c = time.process_time()
                scores = req.infer({i: x.numpy() for i, x in enumerate(inputs(rf, qf))})[0]
                m0, _, ms0, _ = filter_matches(torch.from_numpy(scores), 0.0)
                t[names[2]].append((time.process_time() - c) * 1e3)
                mine = {(int(r), int(q)) for r, q, cf in zip(m.ref, m.query, m.confidence, strict=True) if cf > 0.6}
                theirs = above(ms0[0].numpy(), m0[0].numpy())
                shared.append(f"{len(mine & theirs)} of {len(mine)} / {len(theirs)}")
        table.append([float(np.median(t[n])) for n in names])
    print("\nLighterGlue, CPU ms per match of a frame's XFeat keypoints (up to 512) with its reference's (median of "
          f"{len(pairs)} pairs)\n\n| round | " + " | ".join(names) + " |\n" + "|---" * (len(names) + 1) + "|")
    for i, r in enumerate(table, 1):
        print("| " + " | ".join([str(i)] + [f"{v:.1f}" for v in r]) + " |")
    if shared:
        print(f"\nmatches above Δ 0.6 shared with the backend's (shared of the backend's / OpenVINO's), first round: "
              f"{', '.join(shared[:len(pairs)])}")


if __name__ == "__main__":
    sys.exit(main())
