"""SuperPoint (DeTone, Malisiewicz, Rabinovich, CVPRW 2018): keypoints and 256-d descriptors in one pass.

Written from the paper. Layer names and tensor shapes follow Magic Leap's published ``superpoint_v1.pth``
so that file loads unchanged (``SuperPointNet.load_state_dict``):

- a VGG-style encoder of eight 3×3 convolutions with ReLU (``conv1a`` … ``conv4b``: 64, 64, 64, 64, 128,
  128, 128, 128 channels) and a 2×2 max-pool after the 2nd, 4th and 6th, so the shared map has stride 8;
- a detector head ``convPa`` (3×3, 256) → ``convPb`` (1×1, 65): per 8×8 cell a softmax over the 64 pixel
  positions plus one "no keypoint" dustbin;
- a descriptor head ``convDa`` (3×3, 256) → ``convDb`` (1×1, 256), L2-normalised per cell.

No batch norm in the published file. Shapes (B images, H×W pixels, h = H // 8, w = W // 8):
``image`` float [B x 1 x H x W] in [0, 1] → ``scores`` [B x 8h x 8w], ``dense`` [B x 256 x h x w].
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

STRIDE = 8
DESCRIPTOR_DIM = 256

# (name, in, out, kernel) of every convolution, in forward order; also the layout of superpoint_v1.pth.
ENCODER_LAYERS: tuple[tuple[str, int, int, int], ...] = (
    ("conv1a", 1, 64, 3),
    ("conv1b", 64, 64, 3),
    ("conv2a", 64, 64, 3),
    ("conv2b", 64, 64, 3),
    ("conv3a", 64, 128, 3),
    ("conv3b", 128, 128, 3),
    ("conv4a", 128, 128, 3),
    ("conv4b", 128, 128, 3),
)
HEAD_LAYERS: tuple[tuple[str, int, int, int], ...] = (
    ("convPa", 128, 256, 3),
    ("convPb", 256, STRIDE * STRIDE + 1, 1),
    ("convDa", 128, 256, 3),
    ("convDb", 256, DESCRIPTOR_DIM, 1),
)


class SuperPointNet(nn.Module):
    """The SuperPoint network: encoder plus detector and descriptor heads (no post-processing)."""

    def __init__(self) -> None:
        super().__init__()
        for name, cin, cout, k in ENCODER_LAYERS + HEAD_LAYERS:
            setattr(self, name, nn.Conv2d(cin, cout, kernel_size=k, stride=1, padding=k // 2))

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``image`` [B x 1 x H x W] → (keypoint probability [B x 8h x 8w], unit descriptors [B x 256 x h x w])."""
        x = image
        for i, (name, *_ignored) in enumerate(ENCODER_LAYERS):
            x = F.relu(getattr(self, name)(x))
            if i in (1, 3, 5):  # after conv1b, conv2b, conv3b: three halvings → stride 8
                x = F.max_pool2d(x, kernel_size=2, stride=2)
        logits = self.convPb(F.relu(self.convPa(x))).float()
        prob = torch.softmax(logits, dim=1)[:, :-1]  # drop the dustbin: [B x 64 x h x w]
        # channel c of a cell is the pixel (row c // 8, col c % 8) inside it: exactly pixel_shuffle's order
        scores = F.pixel_shuffle(prob, STRIDE)[:, 0]
        dense = self.convDb(F.relu(self.convDa(x))).float()
        return scores, F.normalize(dense, p=2, dim=1)


def _tie_break_keys(scores: torch.Tensor) -> torch.Tensor:
    """float64 copy of ``scores`` where equal values become distinct, later pixels slightly larger.

    Max-pool NMS keeps every pixel equal to its window maximum, so two equal scores closer than the radius
    (flat image regions repeat the same cell pattern) would both survive. Scaling by ``1 + 2⁻²⁵ · rank``
    (rank in [0, 1)) moves a score by less than half a float32 step, so distinct scores keep their order,
    while every positive key becomes unique (up to 2²⁶ pixels): NMS and the top-k cut are exact and
    deterministic.
    """
    h, w = scores.shape[-2:]
    rank = torch.arange(h * w, dtype=torch.float64, device=scores.device).reshape(h, w) / (h * w)
    return scores.double() * (1.0 + 2.0**-25 * rank)


def _window_max(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Maximum over the (2r+1)² window of each pixel of ``x`` [B x H x W]; separable, 2·(2r+1) per pixel."""
    k = 2 * radius + 1
    y = F.max_pool2d(x[:, None], kernel_size=(1, k), stride=1, padding=(0, radius))
    return F.max_pool2d(y, kernel_size=(k, 1), stride=1, padding=(radius, 0))[:, 0]


def nms(keys: torch.Tensor, radius: int) -> torch.Tensor:
    """Boolean mask of the pixels kept by non-maximum suppression with Chebyshev radius ``radius``.

    ``keys`` [B x H x W] must hold unique values (``_tie_break_keys``). A pixel is kept when it is the
    maximum of its (2r+1)² window; then, twice more, pixels outside the windows of kept ones are re-tested
    against only the not-yet-suppressed pixels, so a strong keypoint does not hide a weaker one that only a
    suppressed neighbour dominated. No two kept pixels lie within ``radius`` of each other.
    """
    if radius <= 0:
        return torch.ones_like(keys, dtype=torch.bool)
    floor = torch.full_like(keys, -1.0)  # below every probability: a suppressed pixel never wins a window
    keep = keys == _window_max(keys, radius)
    for _ in range(2):
        covered = _window_max(keep.float(), radius) > 0
        free = torch.where(covered, floor, keys)
        keep = keep | ((free == _window_max(free, radius)) & ~covered)
    return keep


def detect(
    scores: torch.Tensor,
    nms_radius: int,
    threshold: float,
    remove_borders: int,
    max_keypoints: int,
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Keypoints of each image in ``scores`` [B x H x W] as (xy float [N x 2] in pixels, score [N]).

    Order: NMS, then threshold (score > ``threshold``), border removal (``remove_borders`` px on each
    side), then the ``max_keypoints`` strongest (0 = all), sorted by decreasing score.
    """
    keys = _tie_break_keys(scores)
    keep = nms(keys, nms_radius) & (scores > threshold)
    if remove_borders > 0:
        b = remove_borders
        border = torch.ones_like(keep)
        border[:, b:-b, b:-b] = False
        keep &= ~border
    out = []
    for i in range(scores.shape[0]):
        yx = torch.nonzero(keep[i])
        k = keys[i][yx[:, 0], yx[:, 1]]
        order = torch.argsort(k, descending=True)
        if max_keypoints > 0:
            order = order[:max_keypoints]
        yx = yx[order]
        out.append((yx.flip(1).float(), scores[i][yx[:, 0], yx[:, 1]].float()))
    return out


def sample_descriptors(dense: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Bilinearly sample ``dense`` [256 x h x w] at pixel positions ``xy`` [N x 2] → unit rows [N x 256].

    Pixel x maps to the coarse coordinate ``(x − 8/2 + 0.5) / (8w − 8/2 − 0.5)`` in [0, 1] (same for y):
    the offset convention of Magic Leap's published SuperPoint, which their SuperGlue weights were trained
    on, so descriptors here match what those weights expect.
    """
    c, h, w = dense.shape
    if len(xy) == 0:
        return dense.new_zeros((0, c))
    s = STRIDE
    denom = torch.tensor([w * s - s / 2 - 0.5, h * s - s / 2 - 0.5], dtype=xy.dtype, device=xy.device)
    grid = ((xy - s / 2 + 0.5) / denom) * 2 - 1
    d = F.grid_sample(dense[None], grid[None, None].to(dense.dtype), mode="bilinear", align_corners=True)
    return F.normalize(d[0, :, 0].t(), p=2, dim=1)
