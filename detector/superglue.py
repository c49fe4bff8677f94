"""SuperPoint + SuperGlue (Sarlin, DeTone, Malisiewicz, Rabinovich, CVPR 2020): the paper's feature stack.

SuperGlue, written from the paper, with module names and tensor shapes of Magic Leap's published
``superglue_indoor.pth`` / ``superglue_outdoor.pth`` (``SuperGlueNet.load_state_dict`` takes them as is):

1. keypoints normalised by the image size (centre → 0, ``0.7 · max(W, H)`` → 1);
2. ``kenc``: an MLP [3, 32, 64, 128, 256, 256] (1×1 Conv1d + BatchNorm1d + ReLU, the last layer a plain
   conv) embeds (x, y, score) and is added to the 256-d descriptor;
3. ``gnn``: 18 attentional message-passing layers, alternating self (within an image) and cross (between
   the images); each is ``x + mlp(cat(x, attention(x, source)))`` with 4-head attention and an MLP
   [512, 512, 256];
4. ``final_proj`` (1×1 conv), score matrix ``<f_i, f_j> / sqrt(256)``;
5. a dustbin row and column with the learnt score ``bin_score``, and log-space Sinkhorn iterations of an
   optimal-transport problem whose dustbins absorb the unmatched keypoints.

Weights: nothing downloads at run time. ``SuperPointSuperGlue`` reads ``superpoint_v1.pth`` and
``superglue_{indoor,outdoor}.pth`` from ``weights_dir``. ``save_random_weights`` writes randomly
initialised files in the same format for tests and speed benchmarks: compute time does not depend on the
weight values, but their matches mean nothing.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from detector import superpoint as sp
from detector.features import (
    BACKENDS,
    Backend,
    FeatureError,
    Features,
    Matches,
    WeightsError,
    WeightsNotFoundError,
    as_gray,
)
from fleet.conf import ConfigError

log = logging.getLogger(__name__)

DIM = 256
HEADS = 4
N_LAYERS = 18
KEYPOINT_ENCODER = (3, 32, 64, 128, 256, DIM)
SUPERPOINT_FILE = "superpoint_v1.pth"
SUPERGLUE_FILES = {"indoor": "superglue_indoor.pth", "outdoor": "superglue_outdoor.pth"}
WEIGHTS_SOURCE = (
    "Magic Leap's SuperGluePretrainedNetwork repository on GitHub (models/weights/; released under "
    "Magic Leap's non-commercial research licence)"
)


def _mlp(channels: tuple[int, ...] | list[int]) -> nn.Sequential:
    """1×1 Conv1d + BatchNorm1d + ReLU per layer, the last layer a plain conv with zero bias.

    Zero bias on the last layer makes a freshly initialised residual branch start near zero.
    """
    layers: list[nn.Module] = []
    for i in range(1, len(channels)):
        layers.append(nn.Conv1d(channels[i - 1], channels[i], kernel_size=1, bias=True))
        if i < len(channels) - 1:
            layers += [nn.BatchNorm1d(channels[i]), nn.ReLU()]
    nn.init.constant_(layers[-1].bias, 0.0)
    return nn.Sequential(*layers)


class KeypointEncoder(nn.Module):
    """Embeds normalised (x, y) and the detector score into the descriptor space."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = _mlp(KEYPOINT_ENCODER)

    def forward(self, xy: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        """``xy`` [B x N x 2] normalised, ``scores`` [B x N] → [B x 256 x N]."""
        return self.encoder(torch.cat([xy.transpose(1, 2), scores[:, None]], dim=1))


class MultiHeadAttention(nn.Module):
    """4-head scaled dot-product attention with 1×1-conv projections ``proj`` (q, k, v) and ``merge``.

    Channel ``c`` of a projection belongs to head ``c % 4`` at position ``c // 4`` (a ``view`` as
    [B x 64 x 4 x N], dimension-major): the layout the published weights were trained with.
    """

    def __init__(self) -> None:
        super().__init__()
        self.proj = nn.ModuleList([nn.Conv1d(DIM, DIM, kernel_size=1) for _ in range(3)])
        self.merge = nn.Conv1d(DIM, DIM, kernel_size=1)

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        b = x.shape[0]
        d = DIM // HEADS

        def heads(t: torch.Tensor) -> torch.Tensor:  # [B x 256 x N] → [B x heads x N x d]
            return t.reshape(b, d, HEADS, -1).permute(0, 2, 3, 1)

        q, k, v = (heads(p(t)) for p, t in zip(self.proj, (x, source, source), strict=True))
        out = F.scaled_dot_product_attention(q, k, v)  # softmax(q kᵀ / sqrt(d)) v
        return self.merge(out.permute(0, 3, 1, 2).reshape(b, DIM, -1))


class AttentionalPropagation(nn.Module):
    """One GNN layer's update ``mlp(cat(x, message))``; the caller adds it to ``x`` (residual)."""

    def __init__(self) -> None:
        super().__init__()
        self.attn = MultiHeadAttention()
        self.mlp = _mlp((2 * DIM, 2 * DIM, DIM))

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([x, self.attn(x, source)], dim=1))


class AttentionalGNN(nn.Module):
    """18 layers, even ones self-attention, odd ones cross-attention; both images updated in step."""

    def __init__(self) -> None:
        super().__init__()
        self.layers = nn.ModuleList([AttentionalPropagation() for _ in range(N_LAYERS)])

    def forward(self, d0: torch.Tensor, d1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        for i, layer in enumerate(self.layers):
            s0, s1 = (d0, d1) if i % 2 == 0 else (d1, d0)
            d0, d1 = d0 + layer(d0, s0), d1 + layer(d1, s1)  # both from the previous layer's state
        return d0, d1


def normalize_keypoints(xy: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Pixel positions [B x N x 2] of an image of ``size`` (w, h) → centred, ``0.7 · max(w, h)`` = 1."""
    w, h = size
    centre = xy.new_tensor([w / 2, h / 2])
    return (xy - centre) / (0.7 * max(w, h))


def log_optimal_transport(scores: torch.Tensor, alpha: torch.Tensor, iters: int) -> torch.Tensor:
    """Log assignment matrix [B x (M+1) x (N+1)] of scores [B x M x N] with dustbins of score ``alpha``.

    Entropic optimal transport between M + 1 and N + 1 bins: each keypoint has mass 1, the dustbin of
    image 0 has mass N (it can take every keypoint of image 1) and that of image 1 has mass M. Solved by
    ``iters`` Sinkhorn iterations in log space (stable for any score range), each ending with the column
    update, so columns match their marginals exactly and rows approximately. The result is the log of the
    transport plan scaled so that a keypoint's row or column sums to 1 (probabilities of its matches plus
    its dustbin), hence ``exp`` of an entry is a match probability in [0, 1].
    """
    b, m, n = scores.shape
    ms, ns = float(m), float(n)
    couplings = torch.cat(
        [
            torch.cat([scores, alpha.expand(b, m, 1)], dim=2),
            torch.cat([alpha.expand(b, 1, n), alpha.expand(b, 1, 1)], dim=2),
        ],
        dim=1,
    )
    norm = -math.log(ms + ns)  # the total mass M + N normalised to 1
    log_mu = torch.cat([couplings.new_full((m,), norm), couplings.new_full((1,), math.log(ns) + norm)])
    log_nu = torch.cat([couplings.new_full((n,), norm), couplings.new_full((1,), math.log(ms) + norm)])
    u = torch.zeros_like(log_mu).expand(b, -1)
    v = torch.zeros_like(log_nu).expand(b, -1)
    for _ in range(iters):
        u = log_mu - torch.logsumexp(couplings + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(couplings + u[:, :, None], dim=1)
    return couplings + u[:, :, None] + v[:, None, :] - norm


def mutual_matches(log_assign: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mutual best pairs of a log assignment [(M+1) x (N+1)] (dustbins ignored) → (i, j, exp score).

    Pair (i, j) is kept when j is i's best column and i is j's best row among the real keypoints.
    """
    z = log_assign[:-1, :-1]
    best0 = z.argmax(dim=1)
    best1 = z.argmax(dim=0)
    i = torch.nonzero(best1[best0] == torch.arange(z.shape[0], device=z.device))[:, 0]
    j = best0[i]
    return i, j, z[i, j].exp()


class SuperGlueNet(nn.Module):
    """SuperGlue: descriptors and keypoints of two images → log assignment matrix with dustbins."""

    def __init__(self) -> None:
        super().__init__()
        self.kenc = KeypointEncoder()
        self.gnn = AttentionalGNN()
        self.final_proj = nn.Conv1d(DIM, DIM, kernel_size=1, bias=True)
        self.bin_score = nn.Parameter(torch.tensor(1.0))

    def forward(
        self,
        xy0: torch.Tensor,
        scores0: torch.Tensor,
        desc0: torch.Tensor,
        xy1: torch.Tensor,
        scores1: torch.Tensor,
        desc1: torch.Tensor,
        iters: int,
    ) -> torch.Tensor:
        """``xy`` [B x N x 2] normalised, ``scores`` [B x N], ``desc`` [B x 256 x N] → [B x (M+1) x (N+1)]."""
        d0 = desc0 + self.kenc(xy0, scores0)
        d1 = desc1 + self.kenc(xy1, scores1)
        d0, d1 = self.gnn(d0, d1)
        m0, m1 = self.final_proj(d0), self.final_proj(d1)
        scores = torch.einsum("bdm,bdn->bmn", m0, m1).float() / DIM**0.5
        with torch.autocast(scores.device.type, enabled=False):  # Sinkhorn stays in float32 under bf16
            return log_optimal_transport(scores, self.bin_score.float(), iters)


# --------------------------------------------------------------------------------------------- weights


def weight_paths(weights_dir: str | Path, superglue: str) -> tuple[Path, Path]:
    """(SuperPoint file, SuperGlue file) inside ``weights_dir``; an unknown ``superglue`` is a ConfigError."""
    if superglue not in SUPERGLUE_FILES:
        raise ConfigError(f"superglue must be one of {sorted(SUPERGLUE_FILES)}, got {superglue!r}")
    d = Path(weights_dir).expanduser()
    return d / SUPERPOINT_FILE, d / SUPERGLUE_FILES[superglue]


def _missing(path: Path) -> WeightsNotFoundError:
    where = "" if path.parent.is_dir() else f" (folder {path.parent} does not exist)"
    return WeightsNotFoundError(
        f"weights file not found: {path}{where}. Get superpoint_v1.pth, superglue_indoor.pth and "
        f"superglue_outdoor.pth from {WEIGHTS_SOURCE}, put them in one folder and pass it as weights_dir "
        "in fleet.toml [detector.backend_conf] or with --weights DIR on the command line"
    )


def load_weights(module: nn.Module, path: Path) -> None:
    """Load a state dict file into ``module`` after checking every key and shape; errors name the file."""
    if not path.is_file():
        raise _missing(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle errors, truncated zip, …: one clear message whatever the cause
        raise WeightsError(f"cannot read weights file {path}: {e}") from e
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsError(f"weights file {path} does not hold a state dict of tensors")
    expected = module.state_dict()
    problems = [f"missing {k}" for k in expected if k not in state]
    problems += [f"unexpected {k}" for k in state if k not in expected]
    problems += [
        f"{k}: shape {tuple(state[k].shape)}, expected {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and state[k].shape != v.shape
    ]
    if problems:
        shown = "; ".join(problems[:5]) + (f"; … {len(problems) - 5} more" if len(problems) > 5 else "")
        raise WeightsError(
            f"weights file {path} does not fit {type(module).__name__} ({len(problems)} problems): {shown}"
        )
    module.load_state_dict(state, strict=True)


def save_random_weights(weights_dir: str | Path, seed: int = 0) -> dict[str, Path]:
    """Write randomly initialised ``superpoint_v1.pth``, ``superglue_indoor.pth`` and ``..._outdoor.pth``.

    Same keys, shapes and dtypes as the published files. For tests and speed benchmarks only: compute
    cost does not depend on the values, but matches made with these weights are meaningless.
    """
    out = Path(weights_dir)
    out.mkdir(parents=True, exist_ok=True)
    gen_state = torch.random.get_rng_state()
    try:
        torch.manual_seed(seed)
        files = {SUPERPOINT_FILE: sp.SuperPointNet().state_dict()}
        for name in SUPERGLUE_FILES.values():
            files[name] = SuperGlueNet().state_dict()
    finally:
        torch.random.set_rng_state(gen_state)  # leave the caller's random stream untouched
    paths = {}
    for name, state in files.items():
        paths[name] = out / name
        torch.save(state, paths[name])
    return paths


# --------------------------------------------------------------------------------------------- backend


def _check_int(conf: dict[str, Any], key: str, low: int) -> int:
    v = conf[key]
    if not isinstance(v, int) or isinstance(v, bool) or v < low:
        raise ConfigError(f"backend 'superpoint-superglue': {key} must be an integer ≥ {low}, got {v!r}")
    return v


class SuperPointSuperGlue(Backend):
    """The paper's matcher: SuperPoint keypoints, SuperGlue matching; needs Magic Leap's weight files.

    Thresholds: ``match`` returns every mutual pair of the assignment (dustbins excluded) with confidence
    ``exp(score)``. SuperGlue keeps pair (i, j) with threshold t iff i and j are mutual best and
    ``exp(score_ij) > t`` — the same strict comparison ``Matches.above(t)`` makes on the same numbers, so
    ``match(...).above(t)`` is exactly SuperGlue's output at ``match_threshold = t`` (default 0.2) for
    every t in [0, 1). Confidences are clipped to 1: Sinkhorn's rows are only approximately normalised, so
    an entry can exceed 1 by rounding, which matters only for t ≥ 1, where SuperGlue keeps such entries
    and we keep none.
    """

    name = "superpoint-superglue"
    default_conf: ClassVar[dict[str, Any]] = {
        "weights_dir": None,  # folder with superpoint_v1.pth + superglue_{indoor,outdoor}.pth (required)
        "superglue": "indoor",  # which SuperGlue weights: "indoor" (ScanNet) or "outdoor" (MegaDepth)
        "max_keypoints": 1024,  # keep the strongest N after NMS (0 = all)
        "keypoint_threshold": 0.005,  # minimum SuperPoint score of a keypoint
        "nms_radius": 4,  # px; kept keypoints are more than this apart (Chebyshev), 0 = no NMS
        "remove_borders": 4,  # px at each image edge where keypoints are dropped
        "resize": BACKENDS[name].input_size,  # longest side in px the network sees, images are only shrunk (0 = native)
        "sinkhorn_iterations": 100,  # optimal-transport iterations (the paper uses 100)
        "bf16": False,  # bfloat16 autocast for the networks (Sinkhorn stays float32); needs CPU bf16 units
        "threads": 0,  # torch intra-op threads (0 = library default); process-wide
        "device": "cpu",  # torch device, e.g. "cpu" or "cuda"
    }

    def __init__(self, conf: dict[str, Any] | None = None) -> None:
        super().__init__(conf)
        c = self.conf
        for key, low in (("max_keypoints", 0), ("nms_radius", 0), ("remove_borders", 0), ("resize", 0),
                         ("sinkhorn_iterations", 1), ("threads", 0)):
            _check_int(c, key, low)
        if c["resize"] and c["resize"] < 2 * sp.STRIDE:
            raise ConfigError(f"backend {self.name!r}: resize must be 0 or ≥ {2 * sp.STRIDE}, got {c['resize']}")
        t = c["keypoint_threshold"]
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not 0 <= t < 1:
            raise ConfigError(f"backend {self.name!r}: keypoint_threshold must be in [0, 1), got {t!r}")
        if not isinstance(c["bf16"], bool):
            raise ConfigError(f"backend {self.name!r}: bf16 must be true or false, got {c['bf16']!r}")
        try:
            self.device = torch.device(c["device"])
        except (RuntimeError, TypeError) as e:
            raise ConfigError(f"backend {self.name!r}: unusable device {c['device']!r}: {e}") from e
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError(f"backend {self.name!r}: device {c['device']!r} asked for, but torch sees no CUDA GPU")
        if c["weights_dir"] is None:
            raise WeightsNotFoundError(
                f"backend {self.name!r} needs weights_dir: a folder with superpoint_v1.pth and "
                f"superglue_{c['superglue']}.pth from {WEIGHTS_SOURCE}; pass it in fleet.toml "
                "[detector.backend_conf] weights_dir = \"DIR\" or with --weights DIR on the command line"
            )
        if not isinstance(c["weights_dir"], (str, Path)):
            raise ConfigError(f"backend {self.name!r}: weights_dir must be a path, got {c['weights_dir']!r}")
        sp_path, sg_path = weight_paths(c["weights_dir"], c["superglue"])
        if not sp_path.parent.is_dir():
            raise _missing(sp_path)
        if c["threads"]:
            torch.set_num_threads(c["threads"])
        self.superpoint = sp.SuperPointNet()
        self.superglue = SuperGlueNet()
        load_weights(self.superpoint, sp_path)
        load_weights(self.superglue, sg_path)
        # channels_last: oneDNN's fast convolution layout (same results; 640×480 on this CPU: 1.5× fp32, 4× bf16)
        self.superpoint.eval().to(self.device, memory_format=torch.channels_last)
        self.superglue.eval().to(self.device)
        log.info("loaded %s and %s", sp_path, sg_path)

    def _autocast(self) -> torch.autocast:
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.conf["bf16"])

    def extract(self, image: np.ndarray) -> Features:
        """SuperPoint keypoints of a BGR or grey uint8 image, in pixels of the original image."""
        import cv2

        gray = as_gray(image)
        h, w = gray.shape
        c = self.conf
        sx = sy = 1.0
        if c["resize"] and max(h, w) > c["resize"]:
            scale = c["resize"] / max(h, w)
            nw, nh = max(sp.STRIDE, round(w * scale)), max(sp.STRIDE, round(h * scale))
            gray = cv2.resize(gray, (nw, nh), interpolation=cv2.INTER_AREA)
            sx, sy = w / nw, h / nh
        x = (torch.from_numpy(gray).to(self.device, torch.float32)[None, None] / 255.0).contiguous(
            memory_format=torch.channels_last
        )
        with torch.inference_mode(), self._autocast():
            scores, dense = self.superpoint(x)
        with torch.inference_mode():
            (xy, kp_scores), = sp.detect(
                scores, c["nms_radius"], float(c["keypoint_threshold"]), c["remove_borders"], c["max_keypoints"]
            )
            desc = sp.sample_descriptors(dense[0], xy)
        xy_np = xy.cpu().numpy().astype(np.float64)
        if (sx, sy) != (1.0, 1.0):  # pixel centres map to pixel centres
            xy_np = (xy_np + 0.5) * np.array([sx, sy]) - 0.5
        return Features(
            keypoints=xy_np.astype(np.float32),
            scores=kp_scores.cpu().numpy().astype(np.float32),
            descriptors=np.ascontiguousarray(desc.cpu().numpy().astype(np.float32)),
            image_size=(w, h),
            backend=self.name,
        )

    def _tensors(self, f: Features, role: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if f.descriptors.ndim != 2 or f.descriptors.shape[1] != DIM:
            raise FeatureError(f"{role} descriptors have shape {f.descriptors.shape}, expected [N x {DIM}]")
        if f.keypoints.shape != (len(f.descriptors), 2) or f.scores.shape != (len(f.descriptors),):
            raise FeatureError(
                f"{role} features are inconsistent: keypoints {f.keypoints.shape}, scores {f.scores.shape}, "
                f"descriptors {f.descriptors.shape}"
            )
        # torch.tensor copies: feature arrays may be read-only views of a received message
        xy = torch.tensor(f.keypoints, dtype=torch.float32, device=self.device)[None]
        s = torch.tensor(f.scores, dtype=torch.float32, device=self.device)[None]
        d = torch.tensor(f.descriptors, dtype=torch.float32, device=self.device).t()[None]
        return normalize_keypoints(xy, f.image_size), s, d

    def match(self, ref: Features, query: Features) -> Matches:
        """Every mutual SuperGlue pair ``ref → query`` with confidence exp(assignment score) in [0, 1]."""
        self.check_pair(ref, query)
        a, b = self._tensors(ref, "reference"), self._tensors(query, "query")
        if len(ref) == 0 or len(query) == 0:
            return Matches.empty()
        with torch.inference_mode():
            with self._autocast():
                z = self.superglue(*a, *b, iters=self.conf["sinkhorn_iterations"])
            i, j, conf = mutual_matches(z[0].float())
        return Matches(
            i.cpu().numpy().astype(np.int64),
            j.cpu().numpy().astype(np.int64),
            conf.clamp(0.0, 1.0).cpu().numpy().astype(np.float32),
        )
