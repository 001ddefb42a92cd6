"""Hand-crafted descriptor: the built-in (no weights) stand-in for DINOv2 with the same interface.

Per pixel (at half resolution) it builds soft-binned colour weights (hue x saturation for
chromatic pixels, brightness for grey ones), a lighting-normalised edge strength (gradient
magnitude over local mean luminance) and the gradient orientation; the silhouette edge is
excluded from the gradient terms. These are pooled:

* per 14x14 patch (16x16 grid at 224 px): colour histogram (20 bins), edge-strength histogram and
  a rotation-invariant orientation signature (|DFT| of the 12-bin orientation histogram);
* per crop: the colour histogram, colour histograms in 3 soft rings around the mask centroid
  (radius in units of the mask's RMS radius: a coarse layout that survives in-plane rotation and
  scale), and a texture histogram (how many patches are flat / weakly / strongly textured).

Histograms are square-rooted (Hellinger) and centred (the mean over bins is subtracted) so that
the cosine of unrelated histograms is near 0 rather than always positive. Each block is L2
normalised and weighted by sqrt(weight), so a cosine is the weighted mean of block cosines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..errors import InputError
from ..stages import Descriptor, StageContext, register_descriptor
from ..types import Descriptors
from .patches import patch_validity

__all__ = ["HandcraftedDescriptorConfig", "HandcraftedDescriptor"]


@dataclass(frozen=True)
class HandcraftedDescriptorConfig:
    """Bins and block weights of ``HandcraftedDescriptor`` (weights are relative)."""

    hue_bins: int = 8
    sat_bins: int = 2
    grey_bins: int = 4
    orient_bins: int = 12
    strength_bins: int = 3
    texture_bins: int = 4
    rings: int = 3
    patch: int = 14
    work_scale: int = 2  # per-pixel maps are computed at 1/work_scale resolution
    valid_thresh: float = 0.5
    chroma_lo: float = 0.12  # saturation below which a pixel counts as grey
    chroma_hi: float = 0.30  # saturation above which it is fully chromatic
    dark: float = 0.08  # value below which hue is unreliable (pixel counts as grey)
    w_colour: float = 1.0  # global blocks
    w_rings: float = 0.6
    w_texture: float = 0.3
    wp_colour: float = 1.0  # patch blocks
    wp_gradient: float = 0.4
    chunk: int = 16


def _soft_bins(x: torch.Tensor, n: int, circular: bool) -> torch.Tensor:
    """x (...) in [0, 1] -> (..., n) triangular soft-bin weights summing to 1."""
    k = torch.arange(n, device=x.device, dtype=x.dtype)
    if circular:
        d = torch.remainder(x[..., None] * n - 0.5 - k, n)
        d = torch.minimum(d, n - d)
    else:
        d = (x.clamp(0, 1)[..., None] * (n - 1) - k).abs()
    return (1 - d).clamp(min=0)


def _rot_invariant_orient(hist: torch.Tensor, n_coef: int) -> torch.Tensor:
    """Orientation histogram (..., B) -> (..., n_coef) |DFT| coefficients 1..n_coef over the DC
    (invariant to in-plane rotation, which only shifts the histogram circularly)."""
    f = torch.fft.rfft(hist, dim=-1).abs()
    return f[..., 1 : 1 + n_coef] / f[..., :1].clamp(min=1e-12)


def _hellinger_centred(h: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Histogram (unnormalised, >= 0) -> L2-unit centred sqrt of the normalised histogram."""
    h = h / h.sum(dim, keepdim=True).clamp(min=1e-12)
    s = h.clamp(min=0).sqrt()
    s = s - s.mean(dim, keepdim=True)
    return F.normalize(s, dim=dim)


class HandcraftedDescriptor(Descriptor):
    """Callable ``(crops (N,3,S,S) RGB [0,1], masks (N,S,S) [0,1]) -> Descriptors``; S = 16 x 14."""

    name = "handcrafted"

    def __init__(self, config: HandcraftedDescriptorConfig = HandcraftedDescriptorConfig()):
        if config.patch % config.work_scale:
            raise InputError(
                f"patch {config.patch} is not divisible by work_scale {config.work_scale}; "
                "use work_scale 1, 2 or 7 with 14-px patches"
            )
        self.config = config
        c = config
        self.colour_dim = c.hue_bins * c.sat_bins + c.grey_bins
        self.patch_dim = self.colour_dim + c.strength_bins + 4
        self.global_dim = self.colour_dim * (1 + c.rings) + c.texture_bins

    # ---- per-pixel maps -------------------------------------------------------------------
    def _colour_map(self, rgb: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) -> (N, colour_dim, S, S) soft colour-bin weights (sum 1 per pixel)."""
        c = self.config
        r, g, b = rgb.unbind(1)
        a = r - 0.5 * (g + b)
        bb = (math.sqrt(3) / 2) * (g - b)
        hue = torch.remainder(torch.atan2(bb, a) / (2 * math.pi), 1.0)
        val = rgb.max(1).values
        sat = torch.sqrt(a * a + bb * bb) / val.clamp(min=1e-6)
        chroma = ((sat - c.chroma_lo) / (c.chroma_hi - c.chroma_lo)).clamp(0, 1)
        chroma = chroma * ((val - c.dark) / c.dark).clamp(0, 1)
        hs = (
            _soft_bins(hue, c.hue_bins, True)[..., :, None]
            * _soft_bins(sat.clamp(0, 1), c.sat_bins, False)[..., None, :]
        )
        hs = hs.flatten(-2) * chroma[..., None]
        grey = _soft_bins(val, c.grey_bins, False) * (1 - chroma)[..., None]
        return torch.cat([hs, grey], -1).permute(0, 3, 1, 2)

    def _gradient_maps(self, rgb: torch.Tensor, mask: torch.Tensor):
        """(N, 3, S, S), (N, S, S) -> orientation weights (N, orient_bins, S, S) weighted by the
        lighting-normalised edge strength, strength soft bins (N, strength_bins, S, S), and the
        interior weight (N, 1, S, S) that drops the silhouette edge."""
        c = self.config
        lum = (0.299 * rgb[:, 0] + 0.587 * rgb[:, 1] + 0.114 * rgb[:, 2])[:, None]
        kx = torch.tensor([[-1.0, 0, 1], [-2, 0, 2], [-1, 0, 1]], device=rgb.device, dtype=rgb.dtype) / 8
        g = F.conv2d(F.pad(lum, (1, 1, 1, 1), mode="replicate"), torch.stack([kx, kx.T])[:, None])
        local = F.avg_pool2d(lum, 5, 1, 2, count_include_pad=False)
        contrast = g.norm(dim=1, keepdim=True) / (local + 0.05)
        theta = torch.remainder(torch.atan2(g[:, 1], g[:, 0]) / (2 * math.pi), 1.0)
        interior = (-F.max_pool2d(-mask[:, None], 3, 1, 1) > 0.98).to(rgb.dtype)
        orient = _soft_bins(theta, c.orient_bins, True).permute(0, 3, 1, 2) * (contrast * interior)
        s = (torch.log2(contrast.clamp(min=1e-3) / 0.02) / 4).clamp(0, 1)  # 0.02 .. 0.32
        strength = _soft_bins(s[:, 0], c.strength_bins, False).permute(0, 3, 1, 2) * interior
        return orient, strength, interior, s * interior

    # ---- descriptors ----------------------------------------------------------------------
    def _describe(self, rgb: torch.Tensor, mask: torch.Tensor):
        """(n, 3, S, S), (n, S, S) -> global (n, global_dim), patches (n, P, patch_dim) (not masked)."""
        c = self.config
        f = c.work_scale
        if f > 1:
            rgb, mask = F.avg_pool2d(rgb, f), F.avg_pool2d(mask[:, None], f)[:, 0]
        N, _, S, _ = rgb.shape
        w = ((mask - 0.5) * 2).clamp(0, 1)[:, None]  # colour weight: solidly inside
        colour = self._colour_map(rgb) * w
        orient, strength, interior, level = self._gradient_maps(rgb, mask)
        p = c.patch // f
        pc = _hellinger_centred(F.avg_pool2d(colour, p), 1)
        ps = _hellinger_centred(F.avg_pool2d(strength, p), 1)
        po = _rot_invariant_orient(F.avg_pool2d(orient, p).permute(0, 2, 3, 1), 4).permute(0, 3, 1, 2)
        po = po * F.avg_pool2d(interior, p)  # no orientation signal on the silhouette edge
        pg = F.normalize(torch.cat([ps, po - 0.25], 1), dim=1)
        patches = torch.cat([math.sqrt(c.wp_colour) * pc, math.sqrt(c.wp_gradient) * pg], 1)
        patches = F.normalize(patches.flatten(2).transpose(1, 2), dim=-1)
        # global colour, and colour in rings around the mask centroid (radius in RMS units)
        ys, xs = torch.meshgrid(
            torch.arange(S, device=rgb.device, dtype=rgb.dtype),
            torch.arange(S, device=rgb.device, dtype=rgb.dtype),
            indexing="ij",
        )
        m = mask.clamp(0, 1)
        area = m.sum((1, 2)).clamp(min=1e-6)
        dx = xs - ((m * xs).sum((1, 2)) / area)[:, None, None]
        dy = ys - ((m * ys).sum((1, 2)) / area)[:, None, None]
        d2 = dx * dx + dy * dy
        rms = torch.sqrt((m * d2).sum((1, 2)) / area).clamp(min=1e-6)
        ring_w = _soft_bins(torch.sqrt(d2) / rms[:, None, None] / 1.6, c.rings, False).permute(0, 3, 1, 2)
        rings = torch.einsum("nkhw,nchw->nkc", ring_w, colour)
        g_col = _hellinger_centred(colour.sum((2, 3)))
        g_rings = F.normalize(_hellinger_centred(rings).flatten(1), dim=1)
        # texture: histogram over the crop's patches of their mean edge strength (flat .. strong)
        cover = F.avg_pool2d(interior, p)[:, 0]
        level = F.avg_pool2d(level, p)[:, 0] / cover.clamp(min=1e-6)
        tex = torch.einsum("nhwk,nhw->nk", _soft_bins(level, c.texture_bins, False), cover)
        g_tex = _hellinger_centred(tex)
        glob = torch.cat(
            [math.sqrt(c.w_colour) * g_col, math.sqrt(c.w_rings) * g_rings, math.sqrt(c.w_texture) * g_tex], 1
        )
        return F.normalize(glob, dim=1), patches

    @torch.no_grad()
    def __call__(self, crops: torch.Tensor, masks: torch.Tensor) -> Descriptors:
        """crops (N, 3, S, S) float RGB in [0, 1]; masks (N, S, S) float in [0, 1] (or bool).

        Returns Descriptors: global_ (N, global_dim), patches (N, (S/14)², patch_dim) unit rows,
        zero where the patch is not valid (mean mask <= 0.5), patch_valid (N, (S/14)²) bool.
        """
        if crops.ndim != 4 or crops.shape[1] != 3 or masks.shape != (crops.shape[0],) + crops.shape[2:]:
            raise InputError(
                f"crops must be (N, 3, S, S) and masks (N, S, S); got {tuple(crops.shape)} "
                f"and {tuple(masks.shape)}; crop with sam6d.description.crops.crop_resize_pad"
            )
        S = crops.shape[-1]
        if crops.shape[-2] != S or S % self.config.patch:
            raise InputError(
                f"crops must be square with a side divisible by {self.config.patch}, got "
                f"{tuple(crops.shape[-2:])}; use size=224"
            )
        crops = crops.float()
        masks = masks.to(crops.dtype)
        g, p = [], []
        for i in range(0, crops.shape[0], self.config.chunk):
            gi, pi = self._describe(crops[i : i + self.config.chunk], masks[i : i + self.config.chunk])
            g.append(gi)
            p.append(pi)
        n_p = (S // self.config.patch) ** 2
        if not g:
            z = crops.new_zeros
            return Descriptors(
                z((0, self.global_dim)),
                z((0, n_p, self.patch_dim)),
                torch.zeros((0, n_p), dtype=torch.bool, device=crops.device),
            )
        valid = patch_validity(masks, self.config.patch, self.config.valid_thresh)
        patches = torch.cat(p) * valid[..., None].to(crops.dtype)
        return Descriptors(torch.cat(g), patches, valid)


@register_descriptor(
    "handcrafted",
    config=HandcraftedDescriptorConfig,
    summary="colour, edge-strength and orientation histograms, global + 16x16 patches (no weights)",
)
def _build(context: StageContext, variant: str | None, config: HandcraftedDescriptorConfig) -> HandcraftedDescriptor:
    return HandcraftedDescriptor(config)
