"""The official ISM descriptor: DINOv2 ViT/14 (Official: ISM/model/dinov2.py:CustomDINOv2) in timm, official weights.

The network is timm's ``vit_{small,base,large,giant}_patch14_dinov2`` (patch 14, LayerScale, ViT-g
with the packed SwiGLU MLP) made through ``timm.create_model`` for 224-px input (16x16 = 256 patch
tokens). The official files ``dinov2_vit{s,b,l,g}14_pretrain.pth`` are raw state_dicts in the
facebookresearch/dinov2 layout; :func:`convert_official_state_dict` maps them to timm's names
(``mask_token`` dropped, ViT-g ``mlp.w12/w3`` -> ``mlp.fc1/fc2``; ``ls{1,2}.gamma``,
``attn.qkv`` and the rest keep their names) and resamples the 518-px ``pos_embed`` (37x37 + cls)
to the 16x16 grid exactly as the official ``interpolate_pos_encoding`` does at every forward pass
for a 224-px input: bicubic, no antialias, scale factor (16 + 0.1) / 37 (the scale factor, not the
output size, drives PyTorch's sampling positions, so this differs slightly from a plain resize
to 16x16). The file is loaded strictly: missing, unexpected or mis-shaped keys raise InputError.

Per crop (``__call__(crops, masks)``, the sam6d descriptor interface):

* ImageNet normalisation of the RGB crop with the background (mask < 0.5) set to 0 **in normalised
  space**, which is what the official query path produces (normalise the image, multiply by the
  mask, crop). Queries and templates go through this same call (``sam6d.description.describe``), so
  both are normalised identically; the official custom demo fed un-normalised templates with a
  black background (Official: ISM/run_inference_custom.py:run_inference), which is fixed here.
* ``x_norm_clstoken`` (the class token after the final LayerNorm) -> ``global_`` (L2-normalised);
  ``x_norm_patchtokens`` (the 256 patch tokens after the final LayerNorm) -> ``patches``.
* Patch validity as the official code: ``AvgPool2d(14)`` of the 224x224 crop mask > 0.5; invalid
  patch tokens are zeroed, then every row is L2-normalised (invalid rows stay zero).
* Crops go through the network ``chunk`` (16) at a time; ``precision`` "bfloat16"/"float16" runs
  the network under autocast (outputs are float32).

timm is imported only when a descriptor is built (``pip install sam6d[dinov2]``).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from ..errors import InputError
from ..precision import autocast, check_precision
from ..stages import Descriptor, StageContext, register_descriptor
from ..state_dict import compare_state_dict, read_checkpoint, state_hash
from ..types import Descriptors
from .crops import IMAGENET_MEAN, IMAGENET_STD
from .patches import normalize_patches, patch_validity

__all__ = [
    "ARCHS",
    "Dinov2Arch",
    "Dinov2Config",
    "Dinov2Descriptor",
    "official_layout",
    "convert_official_state_dict",
    "interpolate_pos_embed",
    "load_official_state_dict",
    "build_dinov2",
]

PATCH = 14
OFFICIAL_GRID = 37  # the released checkpoints: img_size 518 -> 37x37 patch positions
INTERPOLATE_OFFSET = 0.1  # official ``interpolate_offset``


@dataclass(frozen=True)
class Dinov2Arch:
    timm_name: str
    embed_dim: int
    depth: int
    num_heads: int
    swiglu: bool = False  # ViT-g: SwiGLU FFN (official ``mlp.w12``/``mlp.w3``)

    @property
    def ffn_hidden(self) -> int:
        """Hidden width of the FFN (for SwiGLU: of each of the two packed halves)."""
        h = 4 * self.embed_dim
        return (int(h * 2 / 3) + 7) // 8 * 8 if self.swiglu else h


ARCHS: dict[str, Dinov2Arch] = {
    "vits14": Dinov2Arch("vit_small_patch14_dinov2", 384, 12, 6),
    "vitb14": Dinov2Arch("vit_base_patch14_dinov2", 768, 12, 12),
    "vitl14": Dinov2Arch("vit_large_patch14_dinov2", 1024, 24, 16),
    "vitg14": Dinov2Arch("vit_giant_patch14_dinov2", 1536, 40, 24, swiglu=True),
}


@dataclass(frozen=True)
class Dinov2Config:
    arch: str = "vitl14"  # vits14 | vitb14 | vitl14 (SAM-6D's) | vitg14
    weights: str | None = None  # checkpoint path; None = dinov2_<arch>_pretrain.pth in weights_dir
    weights_dir: str | None = None  # see sam6d.weights.weights_dir
    precision: str = "float32"  # network autocast dtype: float32 | bfloat16 | float16
    chunk: int = 16  # crops per forward pass (official: 16)
    device: str = "cpu"
    img_size: int = 224  # crop side (multiple of 14); pos_embed resampled to img_size/14
    valid_thresh: float = 0.5  # patch valid when its mean crop-mask value is above this
    soft_masks: bool = False  # True: normalised crop x soft mask (official, for soft masks);
    #                                   False: background = crop mask < 0.5 (sam6d's binary masks)


def _arch(name: str) -> Dinov2Arch:
    if name not in ARCHS:
        raise InputError(f"unknown DINOv2 arch '{name}'; use one of {', '.join(ARCHS)}")
    return ARCHS[name]


def official_layout(arch: str, grid: int = OFFICIAL_GRID) -> dict[str, tuple[int, ...]]:
    """Key -> shape of ``dinov2_<arch>_pretrain.pth`` (facebookresearch/dinov2, block_chunks=0,
    no registers, head = Identity), in the files' order."""
    a = _arch(arch)
    d, h = a.embed_dim, a.ffn_hidden
    out: dict[str, tuple[int, ...]] = {
        "cls_token": (1, 1, d),
        "pos_embed": (1, grid * grid + 1, d),
        "mask_token": (1, d),
        "patch_embed.proj.weight": (d, 3, PATCH, PATCH),
        "patch_embed.proj.bias": (d,),
    }
    for i in range(a.depth):
        b = f"blocks.{i}."
        out.update(
            {
                b + "norm1.weight": (d,),
                b + "norm1.bias": (d,),
                b + "attn.qkv.weight": (3 * d, d),
                b + "attn.qkv.bias": (3 * d,),
                b + "attn.proj.weight": (d, d),
                b + "attn.proj.bias": (d,),
                b + "ls1.gamma": (d,),
                b + "norm2.weight": (d,),
                b + "norm2.bias": (d,),
            }
        )
        if a.swiglu:
            out.update(
                {
                    b + "mlp.w12.weight": (2 * h, d),
                    b + "mlp.w12.bias": (2 * h,),
                    b + "mlp.w3.weight": (d, h),
                    b + "mlp.w3.bias": (d,),
                }
            )
        else:
            out.update(
                {
                    b + "mlp.fc1.weight": (h, d),
                    b + "mlp.fc1.bias": (h,),
                    b + "mlp.fc2.weight": (d, h),
                    b + "mlp.fc2.bias": (d,),
                }
            )
        out[b + "ls2.gamma"] = (d,)
    out.update({"norm.weight": (d,), "norm.bias": (d,)})
    return out


def interpolate_pos_embed(pos_embed: torch.Tensor, grid: int, offset: float = INTERPOLATE_OFFSET) -> torch.Tensor:
    """(1, 1 + M², D) position embedding (cls first) -> (1, 1 + grid², D), as the official
    ``interpolate_pos_encoding``: bicubic, no antialias, scale factor (grid + offset) / M, computed
    in float32. Returned unchanged when M == grid."""
    if pos_embed.ndim != 3 or pos_embed.shape[0] != 1:
        raise InputError(f"pos_embed must be (1, 1 + M*M, D), got {tuple(pos_embed.shape)}")
    n = pos_embed.shape[1] - 1
    m = math.isqrt(max(n, 0))
    if n < 1 or m * m != n:
        raise InputError(f"pos_embed has {n} patch positions, not a square grid; is this a DINOv2 checkpoint?")
    if m == grid:
        return pos_embed
    dim, dtype = pos_embed.shape[-1], pos_embed.dtype
    pe = pos_embed.float()
    patch = pe[:, 1:].reshape(1, m, m, dim).permute(0, 3, 1, 2)
    s = float(grid + offset) / m
    patch = F.interpolate(patch, scale_factor=(s, s), mode="bicubic", antialias=False)
    if patch.shape[-2:] != (grid, grid):
        raise InputError(f"pos_embed interpolation from {m}x{m} gave {tuple(patch.shape[-2:])}, not {grid}x{grid}")
    patch = patch.permute(0, 2, 3, 1).reshape(1, grid * grid, dim)
    return torch.cat([pe[:, :1], patch], 1).to(dtype)


_SWIGLU = re.compile(r"^(blocks\.\d+\.mlp\.)(w12|w3)\.(weight|bias)$")


def convert_official_state_dict(state_dict: Mapping[str, torch.Tensor], grid: int = 16) -> dict[str, torch.Tensor]:
    """Official DINOv2 keys -> timm ``VisionTransformer`` keys for a ``grid`` x ``grid`` input.

    ``mask_token`` (used only for masked-image training) is dropped; ViT-g ``mlp.w12`` / ``mlp.w3``
    become timm's packed SwiGLU ``mlp.fc1`` / ``mlp.fc2`` (same packing: first half SiLU-gated);
    ``pos_embed`` is resampled to ``grid`` (:func:`interpolate_pos_embed`); all other names
    (``cls_token``, ``patch_embed.proj``, ``blocks.N.{norm1,attn.qkv,attn.proj,ls1.gamma,norm2,
    mlp.fc1,mlp.fc2,ls2.gamma}``, ``norm``) are the same in both.
    """
    out: dict[str, torch.Tensor] = {}
    for k, v in state_dict.items():
        if k == "mask_token":
            continue
        m = _SWIGLU.match(k)
        if m:
            k = f"{m.group(1)}{'fc1' if m.group(2) == 'w12' else 'fc2'}.{m.group(3)}"
        elif k == "pos_embed":
            v = interpolate_pos_embed(v, grid)
        out[k] = v
    return out


def load_official_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Read ``dinov2_<arch>_pretrain.pth`` (a raw state_dict; a ``{'model': ...}`` /
    ``{'state_dict': ...}`` wrapper is unwrapped) on the CPU, memory-mapped, tensors only."""
    path = Path(path)
    if not path.is_file():
        raise InputError(
            f"DINOv2 checkpoint '{path}' not found; pass an existing file or put "
            "dinov2_<arch>_pretrain.pth in the weights directory"
        )
    sd = read_checkpoint(path, "DINOv2")
    for wrapper in ("model", "state_dict"):
        if isinstance(sd, dict) and isinstance(sd.get(wrapper), dict) and "cls_token" not in sd:
            sd = sd[wrapper]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise InputError(
            f"'{path}' is not a DINOv2 state_dict (expected a dict of tensors such as "
            "'cls_token', 'pos_embed', 'blocks.0.attn.qkv.weight')"
        )
    return sd


def _guess_arch(sd: Mapping[str, torch.Tensor]) -> str | None:
    cls = sd.get("cls_token")
    if cls is None:
        return None
    depth = len({k.split(".")[1] for k in sd if k.startswith("blocks.")})
    for name, a in ARCHS.items():
        if a.embed_dim == cls.shape[-1] and a.depth == depth:
            return name
    return None


def _timm():
    try:
        import timm
    except ImportError as exc:
        raise InputError("the DINOv2 descriptor needs timm >= 1.0: pip install 'sam6d[dinov2]'") from exc
    return timm


def build_dinov2(
    arch: str, state_dict: Mapping[str, torch.Tensor], img_size: int = 224, source: str = "state_dict"
) -> torch.nn.Module:
    """timm DINOv2 ViT for ``img_size`` input with the official ``state_dict`` loaded strictly (CPU,
    float32, eval mode). ``source`` names the file in error messages."""
    a = _arch(arch)
    if img_size % PATCH or img_size < PATCH:
        raise InputError(f"img_size must be a positive multiple of {PATCH}, got {img_size}")
    timm = _timm()
    grid = img_size // PATCH
    sd = convert_official_state_dict(state_dict, grid)
    with torch.device("meta"):  # no random init: every tensor comes from the checkpoint
        model = timm.create_model(a.timm_name, pretrained=False, img_size=img_size, num_classes=0)
    want = model.state_dict()
    report = compare_state_dict(want, sd)
    if not report.ok:
        guess = _guess_arch(state_dict)
        hint = (
            f"; it looks like a DINOv2 {guess} checkpoint: use arch='{guess}'"
            if guess and guess != arch
            else "; pass an official dinov2_<arch>_pretrain.pth (facebookresearch/dinov2, without registers)"
        )
        raise InputError(f"{source} does not match DINOv2 {arch} ({report.summary()}){hint}")
    sd = {k: v.to(torch.float32) for k, v in sd.items()}
    model.load_state_dict(sd, strict=True, assign=True)
    for name, buf in model.named_buffers():
        if buf.is_meta:
            raise InputError(f"timm DINOv2 model has an unexpected buffer '{name}'; this timm version is not supported")
    return model.eval().requires_grad_(False)


class Dinov2Descriptor(Descriptor):
    """Callable ``(crops (N,3,S,S) RGB [0,1] background 0, masks (N,S,S) [0,1]) -> Descriptors``
    with DINOv2: global_ (N, D) unit class tokens, patches (N, (S/14)², D) unit patch tokens (zero
    where invalid), patch_valid (N, (S/14)²). D = 384 / 768 / 1024 / 1536 for s / b / l / g.

    ``state_dict`` (official layout) may be given instead of a file (e.g. random weights for speed
    tests); otherwise ``config.weights`` or the registry file ``dinov2-<arch>`` in the weights
    directory is loaded on construction, so a missing file fails (WeightsMissing) before any work
    is done.
    """

    def __init__(self, config: Dinov2Config = Dinov2Config(), state_dict: Mapping[str, torch.Tensor] | None = None):
        _arch(config.arch)
        check_precision(config.precision)
        if config.chunk < 1:
            raise InputError(f"chunk must be >= 1, got {config.chunk}")
        self.config = config
        self.name = f"dinov2-{config.arch}"
        self.device = torch.device(config.device)
        if state_dict is None:
            from ..weights import file_key, resolve_weights

            path = resolve_weights(self.name, config.weights, config.weights_dir)
            state_dict = load_official_state_dict(path)
            self._weights_key: str | None = file_key(path)
            source = f"'{path}'"
        else:
            self._weights_key = None  # content hash of the loaded model, on first use
            source = "the given state_dict"
        # a timm VisionTransformer (timm is imported lazily, so not named in the types here)
        self.model: Any = build_dinov2(config.arch, state_dict, config.img_size, source).to(self.device)
        self.dim = ARCHS[config.arch].embed_dim
        self.n_patches = (config.img_size // PATCH) ** 2
        self._mean = torch.tensor(IMAGENET_MEAN, device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD, device=self.device).view(1, 3, 1, 1)

    @property
    def cache_key(self) -> str:
        """Template descriptors depend on the weights (file path, size, mtime; or the content hash of
        weights given as a state_dict) and the settings that change outputs (not device, chunk or
        where the weights were looked up)."""
        if self._weights_key is None:
            self._weights_key = f"state_dict:{state_hash(self.model)}"
        c = self.config
        return (
            f"{self.name}:{self._weights_key}:precision={c.precision}:img_size={c.img_size}:"
            f"valid_thresh={c.valid_thresh!r}:soft_masks={c.soft_masks}"
        )

    def normalize(self, crops: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
        """Network input: ImageNet-normalised crops, background exactly 0 in normalised space.

        Equals ``((image - mean) / std) * keep`` of the uncropped image where the crop is
        ``image * keep``; keep = (mask >= 0.5), or the soft mask itself with ``soft_masks``.
        """
        keep = masks if self.config.soft_masks else (masks >= 0.5).to(crops.dtype)
        return (crops - self._mean * keep[:, None]) / self._std

    def tokens(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised (n, 3, S, S) -> x_norm_clstoken (n, D), x_norm_patchtokens (n, P, D), float32."""
        with torch.inference_mode(), autocast(self.device.type, self.config.precision):
            t = self.model.forward_features(x)
        return t[:, 0].float(), t[:, 1:].float()

    def __call__(self, crops: torch.Tensor, masks: torch.Tensor) -> Descriptors:
        S = self.config.img_size
        if crops.ndim != 4 or crops.shape[1:] != (3, S, S) or masks.shape != (crops.shape[0], S, S):
            raise InputError(
                f"crops must be (N, 3, {S}, {S}) RGB in [0, 1] and masks (N, {S}, {S}); got "
                f"{tuple(crops.shape)} and {tuple(masks.shape)}; crop with "
                "sam6d.description.describe.prepare_crops (size=img_size)"
            )
        crops = crops.to(self.device, torch.float32)
        masks = masks.to(self.device, torch.float32)
        n = crops.shape[0]
        if n == 0:
            z = torch.zeros
            return Descriptors(
                z((0, self.dim), device=self.device),
                z((0, self.n_patches, self.dim), device=self.device),
                torch.zeros((0, self.n_patches), dtype=torch.bool, device=self.device),
            )
        g, p = [], []
        for i in range(0, n, self.config.chunk):
            gi, pi = self.tokens(self.normalize(crops[i : i + self.config.chunk], masks[i : i + self.config.chunk]))
            g.append(gi)
            p.append(pi)
        valid = patch_validity(masks, PATCH, self.config.valid_thresh)
        return Descriptors(F.normalize(torch.cat(g), dim=-1), normalize_patches(torch.cat(p), valid), valid)

    def __repr__(self) -> str:
        return f"Dinov2Descriptor({self.config!r})"


@register_descriptor(
    "dinov2",
    variants=("vitl14", "vits14", "vitb14", "vitg14"),
    config=Dinov2Config,
    requires="sam6d[dinov2] + DINOv2 checkpoint",
    summary="DINOv2 class token and patch tokens through timm (official ISM: ViT-L/14)",
)
def _build(context: StageContext, variant: str | None, config: Dinov2Config) -> Dinov2Descriptor:
    return Dinov2Descriptor(
        replace(
            config,
            arch=str(variant),
            weights_dir=context.weights_dir,
            precision=context.precision,
            device=context.device,
        )
    )
