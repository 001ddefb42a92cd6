"""Segment Anything (SAM) proposals, as the official SAM-6D ISM makes them.

The model and the automatic mask generator (AMG) come from the ``segment-anything`` package
(``pip install sam6d[sam]``), used through its public API only: ``sam_model_registry[model_type]``
builds the network, the official checkpoint (a raw state_dict, ``sam_vit_{h,l,b}_*.pth``) is
loaded strictly, and ``SamAutomaticMaskGenerator.generate`` produces the masks.

Per observation (Official: ISM/model/sam.py:CustomSamAutomaticMaskGenerator.generate_masks, soft masks fixed):

1. the RGB image is resized to ``resize_width`` (640) pixels wide, height
   ``int(640 * H / W)`` (truncated, as the official code), with cv2 bilinear interpolation;
2. the AMG runs on it with the official settings: a ``points_per_side``² point grid, 3 masks per
   point, predicted-IoU and stability filters, box NMS, no crop layers, no small-region cleanup;
3. each mask is brought back to the observation's size (bilinear when enlarging, area average
   when shrinking) and **re-binarised at 0.5**. The official code keeps the bilinear soft masks
   and later thresholds them at 0, which dilates every mask by up to a pixel of the 640-wide
   image; here masks are boolean at full size and boxes are recomputed from them;
4. masks with fewer than ``min_mask_area`` pixels at full size (empty or nearly so after the
   resize) are dropped; proposals are sorted by score.

Scores are SAM's predicted IoU clipped to [0, 1] (the IoU head is unbounded), or the stability
score with ``score="stability_score"``. The ISM never uses them except for ordering.

``stability_score_thresh`` defaults to 0.97, the official custom demo's value
(``run_inference_custom.py``'s CLI default overrides the yaml); the paper's table and the BOP runs
use 0.85 (``SamSegmenterConfig(stability_score_thresh=0.85)``), which keeps more, looser masks.

``precision="bfloat16"`` (or ``"float16"``) runs the image encoder, which is nearly all of the
time, under autocast; the prompt encoder, mask decoder and the AMG's thresholds stay float32.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, name_list
from ..precision import check_precision
from ..stages import Segmenter, StageContext, register_segmenter
from ..state_dict import compare_state_dict, read_checkpoint
from ..types import Observation, Proposals
from ..weights import resolve_weights

__all__ = ["SamSegmenterConfig", "SamSegmenter", "load_sam", "check_sam_state_dict", "MODEL_TYPES"]

MODEL_TYPES = ("vit_h", "vit_l", "vit_b")
_EMBED_TO_TYPE = {1280: "vit_h", 1024: "vit_l", 768: "vit_b"}
_INSTALL = "pip install sam6d[sam]"


def _import_segment_anything():
    try:
        from segment_anything import SamAutomaticMaskGenerator, sam_model_registry
    except ImportError as e:  # segment_anything itself, or torchvision which its AMG imports
        raise InputError(
            f"the SAM segmenter needs the 'segment-anything' package ({e}); install it with `{_INSTALL}`"
        ) from e
    return sam_model_registry, SamAutomaticMaskGenerator


@dataclass(frozen=True)
class SamSegmenterConfig:
    """SAM model, checkpoint and the official AMG settings (Official: ISM/configs/model/segmentor_model/sam.yaml)."""

    model_type: str = "vit_h"  # "vit_h" (official ISM) | "vit_l" | "vit_b"
    weights: str | Path | None = None  # checkpoint file; None: registry "sam-vit-*" in weights_dir
    weights_dir: str | Path | None = None
    # AMG (SamAutomaticMaskGenerator arguments), official ISM values
    points_per_side: int = 32
    points_per_batch: int = 64
    pred_iou_thresh: float = 0.88
    stability_score_thresh: float = 0.97  # official custom demo; 0.85 in the paper / BOP runs
    stability_score_offset: float = 1.0
    box_nms_thresh: float = 0.7
    crop_n_layers: int = 0
    crop_nms_thresh: float = 0.7
    crop_overlap_ratio: float = 512 / 1500  # yaml leaves it empty; unused with crop_n_layers=0
    crop_n_points_downscale_factor: int = 1
    min_mask_region_area: int = 0  # AMG hole/island cleanup (off, as official)
    # sam6d
    resize_width: int | None = 640  # SAM input width (None: the observation as is)
    min_mask_area: int = 4  # drop masks with fewer full-size pixels
    score: str = "predicted_iou"  # or "stability_score"
    precision: str = "float32"  # "bfloat16" | "float16": autocast of the image encoder
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.model_type not in MODEL_TYPES:
            raise InputError(
                f"SamSegmenterConfig.model_type must be one of {', '.join(MODEL_TYPES)}; got {self.model_type!r}"
            )
        check_precision(self.precision, "SamSegmenterConfig.precision")
        if self.score not in ("predicted_iou", "stability_score"):
            raise InputError(
                f"SamSegmenterConfig.score must be 'predicted_iou' or 'stability_score'; got {self.score!r}"
            )
        if self.points_per_side < 1 or self.points_per_batch < 1:
            raise InputError(
                "SamSegmenterConfig needs points_per_side >= 1 and points_per_batch >= 1; "
                f"got {self.points_per_side}, {self.points_per_batch}"
            )
        for f in ("pred_iou_thresh", "stability_score_thresh", "box_nms_thresh", "crop_nms_thresh"):
            v = getattr(self, f)
            if not 0.0 <= v <= 1.0:
                raise InputError(f"SamSegmenterConfig.{f} must be in [0, 1]; got {v}")
        if self.crop_n_layers < 0 or self.min_mask_region_area < 0 or self.min_mask_area < 1:
            raise InputError(
                "SamSegmenterConfig needs crop_n_layers >= 0, min_mask_region_area >= 0 and min_mask_area >= 1"
            )
        if self.resize_width is not None and self.resize_width < 16:
            raise InputError(f"SamSegmenterConfig.resize_width must be >= 16 or None; got {self.resize_width}")

    @property
    def registry_name(self) -> str:
        """Weights registry entry of the official checkpoint, e.g. ``sam-vit-h``."""
        return "sam-" + self.model_type.replace("_", "-")

    def resolve_weights(self) -> Path:
        """The checkpoint file; raises WeightsMissing naming it when it is not there."""
        return resolve_weights(self.registry_name, self.weights, self.weights_dir)


# ----------------------------------------------------------------------------------------- loading


def check_sam_state_dict(expected: dict, state_dict, model_type: str, source: str = "checkpoint") -> None:
    """Raise InputError naming every missing, unexpected or wrongly shaped key (up to 10 of each).

    ``expected`` maps key -> shape (the model's state_dict), ``state_dict`` is what the file holds.
    """
    if not isinstance(state_dict, dict):
        raise InputError(
            f"SAM {source} holds a {type(state_dict).__name__}, not a state_dict; the official "
            "sam_vit_*.pth files are raw state_dicts"
        )
    report = compare_state_dict(expected, state_dict)
    if report.ok:
        return
    hint = ""
    w: Any = state_dict.get("image_encoder.patch_embed.proj.weight")
    other = _EMBED_TO_TYPE.get(int(w.shape[0])) if hasattr(w, "shape") and w.ndim == 4 else None
    if other is not None and other != model_type:
        hint = f"; the file looks like a SAM {other} checkpoint: use model_type={other!r}"
    elif len(state_dict) <= 4 and any(k in state_dict for k in ("model", "state_dict")):
        hint = "; the file wraps its weights in a dict: save the raw state_dict as the official files do"
    raise InputError(f"SAM {model_type} {source} does not match the official layout: {report.summary()}{hint}")


def _pixel_stats() -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Sam's non-persistent buffers (not in the checkpoint, build_sam.py): ImageNet mean and std in
    0..255, i.e. 255 x ``IMAGENET_MEAN`` / ``IMAGENET_STD`` (equal to SAM's constants in float32)."""
    from ..description.crops import IMAGENET_MEAN, IMAGENET_STD

    return tuple(255 * v for v in IMAGENET_MEAN), tuple(255 * v for v in IMAGENET_STD)


def load_sam(model_type: str, path: str | Path, device="cpu"):
    """Build ``sam_model_registry[model_type]`` and load the official raw state_dict at ``path`` strictly.

    The network is built on the meta device (no random initialisation, no second copy of the
    weights) and takes the file's tensors (memory-mapped) directly; bad keys raise InputError.
    Returns the ``Sam`` module in eval mode, float32, on ``device``.
    """
    import torch

    if model_type not in MODEL_TYPES:
        raise InputError(f"SAM model_type must be one of {', '.join(MODEL_TYPES)}; got {model_type!r}")
    sam_model_registry, _ = _import_segment_anything()
    path = Path(path)
    state_dict = read_checkpoint(path, "SAM")
    with torch.device("meta"):
        model = sam_model_registry[model_type](checkpoint=None)
    check_sam_state_dict(
        {k: v.shape for k, v in model.state_dict().items()}, state_dict, model_type, f"checkpoint '{path}'"
    )
    model.load_state_dict(state_dict, strict=True, assign=True)
    mean, std = _pixel_stats()
    model.register_buffer("pixel_mean", torch.tensor(mean).view(-1, 1, 1), persistent=False)
    model.register_buffer("pixel_std", torch.tensor(std).view(-1, 1, 1), persistent=False)
    left = [n for n, t in list(model.named_parameters()) + list(model.named_buffers()) if t.is_meta]
    if left:  # a segment-anything version with tensors the checkpoint does not carry
        raise InputError(
            f"SAM {model_type}: tensors not set by the checkpoint: {name_list(left)}; this "
            "segment-anything version is not supported"
        )
    return model.to(device=device, dtype=torch.float32).eval()


def _autocast_encoder(encoder, precision: str):
    """Wrap a SAM image encoder so that it runs under autocast (``precision``) and returns float32."""
    import torch

    from ..precision import autocast

    class AutocastImageEncoder(torch.nn.Module):
        sam6d_autocast = True

        def __init__(self):
            super().__init__()
            self.encoder = encoder
            self.img_size = encoder.img_size  # read by Sam.preprocess and the predictor

        def forward(self, x):
            with autocast(x.device.type, precision):
                return self.encoder(x).float()

    return AutocastImageEncoder()


# ----------------------------------------------------------------------------------------- masks
def resize_for_sam(rgb: np.ndarray, width: int | None) -> np.ndarray:
    """Official ISM pre-resize: ``width`` wide, height ``int(width * H / W)``, cv2 bilinear."""
    import cv2

    H, W = rgb.shape[:2]
    if width is None or width == W:
        return rgb
    h = max(1, int(width * H / W))
    return cv2.resize(rgb, (width, h), interpolation=cv2.INTER_LINEAR)


def masks_to_size(masks: np.ndarray, height: int, width: int) -> np.ndarray:
    """(N, h, w) bool -> (N, height, width) bool: bilinear (enlarging) or area (shrinking), then >= 0.5."""
    import cv2

    masks = np.asarray(masks, bool)
    n, h, w = masks.shape
    if (h, w) == (height, width):
        return masks
    interp = cv2.INTER_AREA if width * height < w * h else cv2.INTER_LINEAR
    out = np.empty((n, height, width), bool)
    for i in range(n):
        out[i] = cv2.resize(masks[i].astype(np.float32), (width, height), interpolation=interp) >= 0.5
    return out


# ----------------------------------------------------------------------------------------- segmenter
class SamSegmenter(Segmenter):
    """Observation -> Proposals with Segment Anything's automatic mask generator."""

    name = "sam"

    def __init__(self, config: SamSegmenterConfig = SamSegmenterConfig(), model=None):
        """Load the checkpoint named by ``config``, or use ``model``, an already built ``Sam`` (its
        device is then the module's own, and its image encoder is wrapped in place by an autocast
        wrapper for reduced precision, or unwrapped for float32)."""
        self.config = config
        if model is None:
            model = load_sam(config.model_type, config.resolve_weights(), config.device)
        self.model = model
        _, SamAutomaticMaskGenerator = _import_segment_anything()
        encoder = model.image_encoder
        if getattr(encoder, "sam6d_autocast", False):  # wrapped by an earlier segmenter
            encoder = encoder.encoder
        if config.precision != "float32":
            encoder = _autocast_encoder(encoder, config.precision)
        model.image_encoder = encoder
        c = config
        self.generator = SamAutomaticMaskGenerator(
            model,
            points_per_side=c.points_per_side,
            points_per_batch=c.points_per_batch,
            pred_iou_thresh=c.pred_iou_thresh,
            stability_score_thresh=c.stability_score_thresh,
            stability_score_offset=c.stability_score_offset,
            box_nms_thresh=c.box_nms_thresh,
            crop_n_layers=c.crop_n_layers,
            crop_nms_thresh=c.crop_nms_thresh,
            crop_overlap_ratio=c.crop_overlap_ratio,
            crop_n_points_downscale_factor=c.crop_n_points_downscale_factor,
            min_mask_region_area=c.min_mask_region_area,
            output_mode="binary_mask",
        )

    @property
    def device(self):
        return next(self.model.parameters()).device

    def generate(self, rgb: np.ndarray) -> list[dict]:
        """The AMG's raw records for an (h, w, 3) uint8 RGB image (already resized)."""
        import torch

        with torch.inference_mode():
            return self.generator.generate(np.ascontiguousarray(rgb))

    def __call__(self, observation: Observation) -> Proposals:
        """Proposals: masks (N, H, W) bool at the observation's size, boxes (N, 4) xyxy float32 with
        exclusive max, tight around the masks, scores (N,) in [0, 1], best first."""
        from ..geometry.boxes import mask_boxes

        cfg = self.config
        rgb = observation.rgb
        H, W = rgb.shape[:2]
        records = self.generate(resize_for_sam(rgb, cfg.resize_width))
        if not records:
            return Proposals.empty(H, W)
        masks = masks_to_size(np.stack([r["segmentation"] for r in records]), H, W)
        scores = np.clip(np.array([r[cfg.score] for r in records], np.float64), 0.0, 1.0)
        keep = masks.reshape(len(masks), -1).sum(1) >= cfg.min_mask_area
        if not keep.any():
            return Proposals.empty(H, W)
        masks, scores = masks[keep], scores[keep]
        order = np.argsort(-scores, kind="stable")
        masks = masks[order]
        return Proposals(masks, mask_boxes(masks), scores[order].astype(np.float32))


@register_segmenter(
    "sam",
    variants=("vit-h", "vit-l", "vit-b"),
    config=SamSegmenterConfig,
    requires="sam6d[sam] + SAM checkpoint",
    summary="Segment Anything automatic masks with the official ISM settings",
)
def _build(context: StageContext, variant: str | None, config: SamSegmenterConfig) -> SamSegmenter:
    return SamSegmenter(
        replace(
            config,
            model_type=str(variant).replace("-", "_"),
            weights_dir=context.weights_dir,
            precision=context.precision,
            device=context.device,
        )
    )
