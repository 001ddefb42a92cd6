"""FastSAM proposals (SAM-6D's fast ISM segmenter): a class-agnostic YOLOv8-seg through ultralytics.

Loads the authors' ``FastSAM-x.pt`` (YOLOv8x-seg) or ``FastSAM-s.pt`` (YOLOv8s-seg), ultralytics
checkpoints, with ``ultralytics.YOLO`` and runs its segmentation predictor on every frame, as the
official ``ISM/model/fast_sam.py`` does, with the settings of its config: ``iou`` 0.9, ``conf``
0.05, ``max_det`` 200, ``imgsz`` 640, low-resolution masks (``retina_masks`` off).

Fixed against the official wrapper (Official: ISM/model/fast_sam.py:CustomYOLO.__init__, FastSAM.postprocess_resize):

* ``conf`` is the configured 0.05; the official code overwrites it with 0.25 after reading the
  config, so it keeps fewer proposals than its config says. ``FastSamConfig(conf=0.25)`` gives the
  official behaviour.
* Masks come back at the letterboxed network input (the image scaled so its long side is
  ``imgsz``, the short side padded to a multiple of 32). The official code resizes that padded
  mask straight to the image size, so masks slide away from their objects whenever the padding is
  not zero (e.g. a 640x480 image at ``imgsz`` 320, a 640x360 one at 640). Here the padding is cut
  off first (the letterbox ultralytics applied: gain and centred, rounded padding), then the mask
  is resized bilinearly and thresholded at 0.5, so masks are binary and lie on their boxes.
* ultralytics reads numpy images as BGR. The official detector hands it an RGB array, so the
  network sees red and blue swapped; here the image is converted to BGR first
  (``official_channel_swap=True`` reproduces the official input).

Importing this module does not import ultralytics; it is imported when a segmenter is built, with
``YOLO_OFFLINE=1`` and ``YOLO_AUTOINSTALL=false`` set unless the environment already sets them,
so it never goes online (no update check, no analytics, no asset downloads) and never installs
packages. The process-wide thread settings ultralytics changes (``OMP_NUM_THREADS``, OpenCV's and
torch's thread counts) are put back after its import and after every prediction.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..precision import autocast, check_precision
from ..stages import Segmenter, StageContext, register_segmenter
from ..types import Observation, Proposals

__all__ = ["FastSamConfig", "FastSamSegmenter", "unletterbox_masks", "EXTRA"]

EXTRA = "fastsam"
_MODELS = ("fastsam-x", "fastsam-s")  # lower-cased config model names = their weights registry names


@dataclass(frozen=True)
class FastSamConfig:
    """Settings of :class:`FastSamSegmenter` (defaults: SAM-6D's ``fast_sam.yaml``, conf as configured)."""

    model: str = "FastSAM-x"  # "FastSAM-x" (YOLOv8x-seg) | "FastSAM-s" (YOLOv8s-seg)
    weights: str | None = None  # checkpoint path; None = the model's file in the weights directory
    weights_dir: str | None = None  # see sam6d.weights.weights_dir
    imgsz: int = 640  # long side of the network input (SAM-6D: 640; FastSAM demo: 1024)
    iou: float = 0.9  # NMS IoU threshold
    conf: float = 0.05  # confidence threshold (official code: hard-coded 0.25)
    max_det: int = 200  # at most this many proposals
    retina_masks: bool = False  # True: ultralytics builds masks at full resolution (slower)
    precision: str = "float32"  # autocast dtype of the network: float32 | bfloat16 | float16
    device: str | None = None  # None = "cpu"
    official_channel_swap: bool = False  # True: feed RGB where ultralytics expects BGR, as the official code
    mask_chunk: int = 32  # masks resized to full size per step (bounds the float buffer)

    def __post_init__(self) -> None:
        if self.model.lower() not in _MODELS:
            raise InputError(f"unknown FastSAM model '{self.model}'; use 'FastSAM-x' or 'FastSAM-s'")
        check_precision(self.precision)
        if self.imgsz < 32:
            raise InputError(f"FastSAM imgsz must be at least 32 (a multiple of the stride 32), got {self.imgsz}")
        if not 0 <= self.conf <= 1 or not 0 < self.iou <= 1:
            raise InputError(f"FastSAM needs 0 <= conf <= 1 and 0 < iou <= 1; got conf={self.conf}, iou={self.iou}")
        if self.max_det < 1 or self.mask_chunk < 1:
            raise InputError("FastSamConfig needs max_det >= 1 and mask_chunk >= 1")


@contextlib.contextmanager
def _keep_thread_settings():
    """ultralytics sets process-wide thread counts (OMP_NUM_THREADS=1 and cv2 single-threaded on
    import, torch.set_num_threads(min(8, cores - 1)) when a predictor picks the CPU): undo them."""
    import cv2
    import torch

    omp, n_cv, n_torch = os.environ.get("OMP_NUM_THREADS"), cv2.getNumThreads(), torch.get_num_threads()
    try:
        yield
    finally:
        if omp is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = omp
        if cv2.getNumThreads() != n_cv:
            cv2.setNumThreads(n_cv)
        if torch.get_num_threads() != n_torch:
            torch.set_num_threads(n_torch)


def _import_ultralytics():
    os.environ.setdefault("YOLO_OFFLINE", "1")
    os.environ.setdefault("YOLO_AUTOINSTALL", "false")
    try:
        with _keep_thread_settings():
            import ultralytics
    except ImportError as e:
        raise InputError(
            f"the FastSAM segmenter needs ultralytics ({e}); install it with `pip install sam6d[{EXTRA}]`"
        ) from None
    return ultralytics


def unletterbox_masks(masks, height: int, width: int, chunk: int = 32):
    """Masks (N, h, w) on an ultralytics letterboxed input -> (N, height, width) bool torch tensor.

    The letterbox scaled the image by ``gain = min(h / height, w / width)`` to
    ``round(height * gain) x round(width * gain)`` and padded it centred (top/left
    ``round(pad / 2 - 0.1)``), as ``ultralytics.data.augment.LetterBox`` and its box rescaling do.
    The padding is cut off, the content resized bilinearly (``align_corners=False``) and thresholded
    at 0.5. Masks already at (height, width) (ultralytics ``retina_masks``) are only thresholded.
    """
    import torch
    import torch.nn.functional as F

    n, h, w = masks.shape
    if (h, w) == (height, width):  # gain 1, no padding: nothing to cut or resize
        return masks >= 0.5
    out = torch.zeros((n, height, width), dtype=torch.bool, device=masks.device)
    if n == 0:
        return out
    gain = min(h / height, w / width)
    new_h, new_w = max(round(height * gain), 1), max(round(width * gain), 1)
    top, left = round((h - new_h) / 2 - 0.1), round((w - new_w) / 2 - 0.1)
    content = masks[:, top : top + new_h, left : left + new_w]
    for i in range(0, n, chunk):
        part = content[i : i + chunk, None].float()
        if part.shape[-2:] != (height, width):
            part = F.interpolate(part, size=(height, width), mode="bilinear", align_corners=False)
        out[i : i + chunk] = part[:, 0] >= 0.5
    return out


class FastSamSegmenter(Segmenter):
    """Observation -> Proposals with FastSAM; the checkpoint is loaded on construction.

    Proposals: masks (N, H, W) bool at the image size, boxes (N, 4) xyxy float32 (exclusive max,
    clipped to the image, as ultralytics returns them), scores (N,) the detection confidence.
    Proposals whose mask has no pixel at full size (boxes under a pixel) are dropped.
    """

    name = "fastsam"

    def __init__(self, config: FastSamConfig = FastSamConfig()):
        """Load ``config``'s checkpoint onto ``config.device``."""
        import torch

        self.config = config
        self.device = torch.device(config.device or "cpu")
        self.weights = self._resolve_weights(config)
        ultralytics = _import_ultralytics()
        try:
            self.model = ultralytics.YOLO(str(self.weights), task="segment")
        except Exception as e:  # unpickling errors, wrong file type, ...
            raise InputError(
                f"cannot load FastSAM checkpoint '{self.weights}': {type(e).__name__}: {e}. "
                "Expected an ultralytics YOLOv8-seg checkpoint such as FastSAM-x.pt"
            ) from e
        if getattr(self.model, "task", None) != "segment":
            raise InputError(
                f"'{self.weights}' holds an ultralytics '{self.model.task}' model; FastSAM needs a "
                "segmentation model (YOLOv8-seg)"
            )
        self.model.model.to(self.device).eval()
        self.predict(np.zeros((64, 64, 3), np.uint8))  # set up ultralytics' predictor (fuses Conv+BN) now

    @staticmethod
    def _resolve_weights(config: FastSamConfig) -> Path:
        from ..weights import resolve_weights

        path = resolve_weights(config.model.lower(), config.weights, config.weights_dir)
        if config.weights is not None and path.suffix.lower() != ".pt":
            raise InputError(f"FastSAM checkpoint '{path}' must be an ultralytics .pt file")
        return path

    def predict(self, rgb: np.ndarray):
        """The raw ultralytics ``Results`` of one RGB uint8 image (H, W, 3)."""
        cfg = self.config
        image = rgb if cfg.official_channel_swap else rgb[..., ::-1]
        with autocast(self.device.type, cfg.precision), _keep_thread_settings():
            results = self.model.predict(
                np.ascontiguousarray(image),
                imgsz=cfg.imgsz,
                conf=cfg.conf,
                iou=cfg.iou,
                max_det=cfg.max_det,
                retina_masks=cfg.retina_masks,
                device=str(self.device),
                verbose=False,
                save=False,
                stream=False,
            )
        return results[0]

    def __call__(self, observation: Observation) -> Proposals:
        """Proposals for one frame: masks (N, H, W) bool, boxes (N, 4) xyxy float32, scores (N,)."""
        import torch

        rgb = observation.rgb
        H, W = rgb.shape[:2]
        res = self.predict(rgb)
        if res.masks is None or res.boxes is None or len(res.boxes) == 0:
            return Proposals.empty(H, W)
        data = res.masks.data
        with torch.inference_mode():
            masks = unletterbox_masks(data, H, W, self.config.mask_chunk)
            boxes = res.boxes.xyxy.float().clone()
            boxes[:, [0, 2]] = boxes[:, [0, 2]].clamp(0, W)
            boxes[:, [1, 3]] = boxes[:, [1, 3]].clamp(0, H)
            scores = res.boxes.conf.float().clamp(0, 1)
            keep = masks.flatten(1).any(1)
            masks, boxes, scores = masks[keep], boxes[keep], scores[keep]
        if len(scores) == 0:
            return Proposals.empty(H, W)
        return Proposals(
            masks.cpu().numpy(), boxes.cpu().numpy().astype(np.float32), scores.cpu().numpy().astype(np.float32)
        )


@register_segmenter(
    "fastsam",
    variants=("x", "s"),
    config=FastSamConfig,
    requires="sam6d[fastsam] + FastSAM checkpoint",
    summary="FastSAM (ultralytics YOLOv8-seg) proposals with the official settings",
)
def _build(context: StageContext, variant: str | None, config: FastSamConfig) -> FastSamSegmenter:
    return FastSamSegmenter(
        replace(
            config,
            model=f"FastSAM-{variant}",
            weights_dir=context.weights_dir,
            precision=context.precision,
            device=context.device,
        )
    )
