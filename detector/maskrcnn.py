"""Mask R-CNN instance segmentation (the paper's segmenter): torchvision's ``maskrcnn_resnet50_fpn`` (v1).

The network is built with ``weights=None, weights_backbone=None``, so nothing downloads; the COCO state dict
comes from a file the user names in ``weights`` (e.g. torchvision's ``maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth``
copied by hand — no registry package ships COCO mask weights). torchvision is imported only when a
``MaskRCNNSegmenter`` is built: it is an optional dependency (``pip install fleetwatch[maskrcnn]``) that needs a
torch release it was built for (here ``torch==2.14.1 torchvision==0.29.1``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from detector.features import FeatureError, WeightsError
from detector.segment import Instance, roi_mask
from fleet.conf import ConfigError, merge_conf

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

# torchvision's 91 COCO category ids → names, "N/A" where COCO skips an id (index 0 is the background)
COCO_CATEGORIES: tuple[str, ...] = (
    "__background__", "person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat",
    "traffic light", "fire hydrant", "N/A", "stop sign", "parking meter", "bench", "bird", "cat", "dog", "horse",
    "sheep", "cow", "elephant", "bear", "zebra", "giraffe", "N/A", "backpack", "umbrella", "N/A", "N/A",
    "handbag", "tie", "suitcase", "frisbee", "skis", "snowboard", "sports ball", "kite", "baseball bat",
    "baseball glove", "skateboard", "surfboard", "tennis racket", "bottle", "N/A", "wine glass", "cup", "fork",
    "knife", "spoon", "bowl", "banana", "apple", "sandwich", "orange", "broccoli", "carrot", "hot dog", "pizza",
    "donut", "cake", "chair", "couch", "potted plant", "bed", "N/A", "dining table", "N/A", "N/A", "toilet",
    "N/A", "tv", "laptop", "mouse", "remote", "keyboard", "cell phone", "microwave", "oven", "toaster", "sink",
    "refrigerator", "N/A", "book", "clock", "vase", "scissors", "teddy bear", "hair drier", "toothbrush",
)  # fmt: skip


class SegmenterWeightsError(WeightsError):
    """A Mask R-CNN weights file that is missing, unreadable or does not fit the network."""


class MaskRCNNSegmenter:
    """Instance masks of a BGR image (optionally only inside a region of interest) from COCO Mask R-CNN.

    Built once (the network stays in memory), then ``segment`` per frame under ``torch.inference_mode``.
    """

    name: ClassVar[str] = "maskrcnn"
    default_conf: ClassVar[dict[str, Any]] = {
        "weights": None,  # path of a COCO state dict for maskrcnn_resnet50_fpn (v1); required
        "score_threshold": 0.5,  # keep detections scoring above this
        "mask_threshold": 0.5,  # mask probability above which a pixel belongs to the object
        "max_instances": 100,  # most detections per image (torchvision's box_detections_per_img)
        "min_size": 800,  # shorter side torchvision resizes the input to (its COCO training size)
        "threads": 0,  # torch intra-op threads (process-wide); 0 = torch's default
    }

    def __init__(self, conf: dict[str, Any] | None = None) -> None:
        self.conf = merge_conf(self.default_conf, conf, "segmenter 'maskrcnn'")
        c = self.conf
        for key in ("score_threshold", "mask_threshold"):
            v = c[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < 1:
                raise ConfigError(f"segmenter 'maskrcnn': {key} must be a number in [0, 1), got {v!r}")
        for key, low in (("threads", 0), ("min_size", 32), ("max_instances", 1)):
            v = c[key]
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ConfigError(f"segmenter 'maskrcnn': {key} must be an integer ≥ {low}, got {v!r}")
        # the file is checked before torchvision is imported, so a wrong path is reported even without it
        path = self._weights_path(c["weights"])
        self.model = self._build(path)
        log.info("Mask R-CNN ready from %s (score > %.2f, mask > %.2f)", path, c["score_threshold"],
                 c["mask_threshold"])

    @staticmethod
    def _weights_path(weights: Any) -> Path:
        if weights is None:
            raise SegmenterWeightsError(
                "segmenter 'maskrcnn' needs weights: the path of a COCO state dict for torchvision's "
                "maskrcnn_resnet50_fpn (v1), e.g. maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth; nothing is downloaded"
            )
        if not isinstance(weights, (str, Path)):
            raise ConfigError(f"segmenter 'maskrcnn': weights must be a path, got {weights!r}")
        path = Path(weights).expanduser()
        if not path.is_file():
            where = "" if path.parent.is_dir() else f" (folder {path.parent} does not exist)"
            raise SegmenterWeightsError(f"Mask R-CNN weights file not found: {path}{where}")
        return path

    def _build(self, path: Path) -> torch.nn.Module:
        try:
            import torch
            from torchvision.models.detection import maskrcnn_resnet50_fpn
        except ImportError as exc:  # torchvision missing, or built for another torch
            raise ImportError(
                f"segmenter 'maskrcnn' needs torchvision ({exc}); install a matching pair, e.g. "
                "pip install torch==2.14.1 torchvision==0.29.1"
            ) from exc
        if self.conf["threads"]:
            torch.set_num_threads(self.conf["threads"])
        # the score threshold goes into the network too, so the mask head runs only for detections we keep
        model = maskrcnn_resnet50_fpn(
            weights=None,
            weights_backbone=None,
            num_classes=len(COCO_CATEGORIES),
            min_size=self.conf["min_size"],
            box_score_thresh=float(self.conf["score_threshold"]),
            box_detections_per_img=self.conf["max_instances"],
        )
        try:
            state = torch.load(str(path), map_location="cpu", weights_only=True)
        except Exception as exc:
            raise SegmenterWeightsError(f"cannot read Mask R-CNN weights {path}: {exc}") from exc
        if not isinstance(state, dict):
            raise SegmenterWeightsError(f"Mask R-CNN weights {path} hold a {type(state).__name__}, not a state dict")
        expected = model.state_dict()
        problems = [f"missing {k}" for k in expected if k not in state]
        problems += [f"unexpected {k}" for k in state if k not in expected]
        problems += [
            f"{k}: shape {tuple(state[k].shape)}, expected {tuple(v.shape)}"
            for k, v in expected.items()
            if k in state and hasattr(state[k], "shape") and state[k].shape != v.shape
        ]
        if problems:
            shown = "; ".join(problems[:5]) + (f"; … {len(problems) - 5} more" if len(problems) > 5 else "")
            raise SegmenterWeightsError(
                f"Mask R-CNN weights {path} do not fit maskrcnn_resnet50_fpn v1 with 91 COCO classes "
                f"({len(problems)} problems): {shown}"
            )
        model.load_state_dict(state, strict=True)
        return model.eval()

    def segment(
        self, image_bgr: np.ndarray, roi: np.ndarray | tuple[int, int, int, int] | None = None
    ) -> list[Instance]:
        """Instances in ``image_bgr`` (H×W×3 uint8 BGR) inside ``roi``, best score first.

        ``roi`` is a bool H×W mask, a box (x0, y0, x1, y1) exclusive, or None (whole image), as in
        :class:`detector.segment.Segmenter`. Only the bounding box of the roi goes through the network (faster,
        and the region the change detector flagged); masks come back as bool H×W of the full image, cut to the
        roi, and an instance with nothing left inside it is dropped.
        """
        import torch

        if not isinstance(image_bgr, np.ndarray) or image_bgr.dtype != np.uint8:
            raise FeatureError("image must be a uint8 numpy array")
        if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or min(image_bgr.shape[:2]) < 8:
            raise FeatureError(f"image must be H×W×3 BGR with H, W ≥ 8, got shape {image_bgr.shape}")
        h, w = image_bgr.shape[:2]
        region = roi_mask(roi, (h, w))
        ys, xs = np.nonzero(region)
        if len(xs) == 0:
            return []
        x0, x1, y0, y1 = int(xs.min()), int(xs.max()) + 1, int(ys.min()), int(ys.max()) + 1
        if x1 - x0 < 8 or y1 - y0 < 8:
            return []  # too small for the network's stride-32 backbone to say anything
        crop = np.ascontiguousarray(image_bgr[y0:y1, x0:x1, ::-1])  # → RGB
        tensor = torch.from_numpy(crop).permute(2, 0, 1).float().div_(255.0)
        with torch.inference_mode():
            out = self.model([tensor])[0]
        scores = out["scores"].numpy()
        labels = out["labels"].numpy()
        probs = out["masks"][:, 0].numpy()  # [K x h x w] in [0, 1]
        instances = []
        for k in np.argsort(-scores, kind="stable"):
            if scores[k] <= self.conf["score_threshold"]:
                continue
            mask = np.zeros((h, w), bool)
            mask[y0:y1, x0:x1] = probs[k] > self.conf["mask_threshold"]
            mask &= region
            if not mask.any():
                continue
            lab = int(labels[k])
            label = COCO_CATEGORIES[lab] if 0 < lab < len(COCO_CATEGORIES) else "N/A"
            label = None if label == "N/A" else label  # an id COCO leaves unused: no class name
            instances.append(Instance(mask=mask, label=label, score=float(scores[k])))
        return instances
