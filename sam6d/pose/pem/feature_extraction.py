"""PEM image features: a timm ViT with a multi-level linear up-sampling head (spec §1.1).

`ViTEncoder.rgb_net` (`ViTAutoEncoder`) holds the official children `vit` (timm `VisionTransformer`
with its unused 1000-class head) and `output_upscaling` (Linear), so the state_dict keys are the
official `rgb_net.vit.*` / `rgb_net.output_upscaling.*`.

Images are the PEM crops: (B, 3, 224, 224), **BGR** channel order normalised with the ImageNet RGB
statistics (spec §0). Pixel indices (`choose`) are flat `row * 224 + col` indices into the crop.
"""
from __future__ import annotations

from functools import partial

import torch
import torch.nn.functional as F
from torch import nn

from ...errors import InputError
from .ops import furthest_point_sample, gather_points

_SHUFFLE = 4  # each patch token becomes a 4x4 block of feature pixels (14x14 -> 56x56)


def _vision_transformer(**kwargs) -> nn.Module:
    try:
        from timm.models.vision_transformer import VisionTransformer
    except ImportError as exc:  # timm is the optional `pem` extra
        raise ImportError("the PEM needs timm >= 1.0: pip install 'sam6d[pem]'") from exc
    if not hasattr(VisionTransformer, "forward_intermediates"):
        raise ImportError("the PEM needs timm >= 1.0 (VisionTransformer.forward_intermediates): "
                          "pip install -U 'timm>=1.0'")
    return VisionTransformer(**kwargs)


def level_indices(depth: int) -> list[int]:
    """Blocks whose outputs form the feature pyramid: every (depth // 4)-th, ascending (official rule).

    depth 12 -> [2, 5, 8, 11]; depth 4 -> [0, 1, 2, 3].
    """
    if depth < 4 or depth % 4:
        raise ValueError(f"ViT depth must be a positive multiple of 4 for the 4-level pyramid, got {depth}")
    n = depth // 4
    return [i for i in range(depth) if (i + 1) % n == 0]


class ViTAutoEncoder(nn.Module):
    """ViT-B/16 + `output_upscaling`: image (B,3,224,224) -> dense features (B,out_dim,224,224).

    The concatenated pyramid tokens (B,196,4·embed) go through one Linear to 16·out_dim values per
    patch, which are pixel-shuffled into a (B,out_dim,56,56) map and bilinearly upsampled to 224².
    """

    def __init__(self, vit_depth: int = 12, vit_heads: int = 12, embed_dim: int = 768, out_dim: int = 256,
                 patch_size: int = 16, img_size: int = 224, use_pyramid_feat: bool = True):
        super().__init__()
        self.vit = _vision_transformer(
            img_size=img_size, patch_size=patch_size, embed_dim=embed_dim, depth=vit_depth,
            num_heads=vit_heads, mlp_ratio=4.0, qkv_bias=True, num_classes=1000, class_token=True,
            global_pool="token", norm_layer=partial(nn.LayerNorm, eps=1e-6))
        self.use_pyramid_feat = use_pyramid_feat
        self.level_idx = level_indices(vit_depth) if use_pyramid_feat else [vit_depth - 1]
        self.out_dim = out_dim
        self.img_size = img_size
        self.grid = img_size // patch_size
        in_dim = embed_dim * len(self.level_idx)
        self.output_upscaling = nn.Linear(in_dim, _SHUFFLE * _SHUFFLE * out_dim)

    def levels(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B,3,H,W) -> (L,B,1+g²,embed): pyramid levels, each through `vit.norm`; token 0 is cls."""
        outs = self.vit.forward_intermediates(rgb, indices=self.level_idx, norm=True, return_prefix_tokens=True,
                                              output_fmt="NLC", intermediates_only=True, stop_early=True)
        return torch.stack([torch.cat([prefix, tokens], dim=1) for tokens, prefix in outs])

    def coarse_map(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B,3,224,224) -> pixel-shuffled map (B, 56, 56, out_dim), channels last (before upsampling)."""
        outs = self.vit.forward_intermediates(rgb, indices=self.level_idx, norm=True, output_fmt="NLC",
                                              intermediates_only=True, stop_early=True)
        y = self.output_upscaling(torch.cat(outs, dim=-1))         # (B, g², 16·C), cls dropped
        B, g, s, C = y.shape[0], self.grid, _SHUFFLE, self.out_dim
        # Linear channel (sub_row*4 + sub_col)*C + c  ->  pixel (4·patch_row + sub_row, 4·patch_col + sub_col)
        y = y.view(B, g, g, s, s, C).permute(0, 1, 3, 2, 4, 5)
        return y.reshape(B, g * s, g * s, C)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B,3,224,224) -> (B,out_dim,224,224), the official full-resolution map."""
        fm = self.coarse_map(rgb).permute(0, 3, 1, 2)
        return F.interpolate(fm, size=rgb.shape[-2:], mode="bilinear", align_corners=False)


def _bilinear_taps(pix: torch.Tensor, size_in: int, size_out: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Source taps of `F.interpolate(bilinear, align_corners=False)` for output coordinates `pix`.

    Returns (i0, i1, w1): neighbour indices into the input axis and the weight of i1.
    """
    scale = size_in / size_out
    src = ((pix.to(torch.float32) + 0.5) * scale - 0.5).clamp_min(0.0)
    i0 = src.floor().long().clamp_max(size_in - 1)
    i1 = (i0 + 1).clamp_max(size_in - 1)
    return i0, i1, src - i0.to(src.dtype)


def sample_upsampled(coarse: torch.Tensor, choose: torch.Tensor, out_hw: tuple[int, int]) -> torch.Tensor:
    """Values of the bilinearly upsampled map at flat output pixels, without building the full map.

    coarse (B,h,w,C) channels last, choose (B,N) flat indices into an (H,W) output -> (B,N,C).
    Equal (to rounding) to `interpolate(coarse, (H,W), bilinear, align_corners=False)` then gather.
    """
    B, h, w, C = coarse.shape
    H, W = out_hw
    y0, y1, wy = _bilinear_taps(torch.div(choose, W, rounding_mode="floor"), h, H)
    x0, x1, wx = _bilinear_taps(choose % W, w, W)
    flat = coarse.reshape(B, h * w, C)

    def tap(yy: torch.Tensor, xx: torch.Tensor) -> torch.Tensor:
        return torch.gather(flat, 1, (yy * w + xx)[..., None].expand(-1, -1, C))

    wy, wx = wy[..., None].to(coarse.dtype), wx[..., None].to(coarse.dtype)
    top = tap(y0, x0) * (1 - wx) + tap(y0, x1) * wx
    bottom = tap(y1, x0) * (1 - wx) + tap(y1, x1) * wx
    return top * (1 - wy) + bottom * wy


class ViTEncoder(nn.Module):
    """The PEM feature extractor (official `ViTEncoder`); its only child is `rgb_net`."""

    def __init__(self, vit_depth: int = 12, vit_heads: int = 12, embed_dim: int = 768, out_dim: int = 256,
                 patch_size: int = 16, img_size: int = 224, use_pyramid_feat: bool = True):
        super().__init__()
        self.rgb_net = ViTAutoEncoder(vit_depth, vit_heads, embed_dim, out_dim, patch_size, img_size,
                                      use_pyramid_feat)
        self.out_dim = out_dim
        self.img_size = img_size

    def levels(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B,3,224,224) -> (L,B,197,embed) pyramid levels incl. the cls token (for parity checks)."""
        return self.rgb_net.levels(rgb)

    def feature_map(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B,3,224,224) -> (B,out_dim,224,224) dense feature map."""
        return self.rgb_net(rgb)

    def point_features(self, rgb: torch.Tensor, choose: torch.Tensor) -> torch.Tensor:
        """Features at chosen pixels: rgb (B,3,224,224), choose (B,N) flat indices -> (B,N,out_dim).

        Interpolates only at the chosen pixels from the 56×56 map, so the (B,C,224,224) map is never built.
        """
        self._check_choose(rgb, choose)
        return sample_upsampled(self.rgb_net.coarse_map(rgb), choose, tuple(rgb.shape[-2:]))

    forward = point_features

    def object_features(self, tem_rgb: torch.Tensor, tem_pts: torch.Tensor, tem_choose: torch.Tensor,
                        npoint: int = 2048, chunk: int = 16, progress: bool = False
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        """Template point set of one object (official `get_obj_feats`).

        tem_rgb (V,3,224,224), tem_pts (V,P,3) object frame in metres, tem_choose (V,P) flat pixel
        indices. All views' points are concatenated in view order (V·P points) and reduced by
        furthest point sampling to `npoint`; features are then computed only at those points (the
        same values as gathering from all V·P, without the (V·P, C) tensor). Views run `chunk` at a
        time; views that contribute no sampled point are skipped.
        Returns dense_po (1,npoint,3) metres and dense_fo (1,npoint,out_dim).
        """
        V = tem_rgb.shape[0]
        if tem_rgb.dim() != 4 or tem_pts.dim() != 3 or tem_pts.shape[0] != V or tem_pts.shape[-1] != 3 \
                or tem_choose.shape != tem_pts.shape[:2]:
            raise InputError(f"object_features expects tem_rgb (V,3,H,W), tem_pts (V,P,3), tem_choose (V,P); got "
                             f"{tuple(tem_rgb.shape)}, {tuple(tem_pts.shape)}, {tuple(tem_choose.shape)}")
        P = tem_pts.shape[1]
        if V * P < npoint:
            raise InputError(f"object_features needs at least npoint={npoint} template points, got "
                             f"{V} views x {P}; sample more points per view")
        self._check_choose(tem_rgb, tem_choose)
        pts = tem_pts.reshape(1, V * P, 3)
        idx = furthest_point_sample(pts, npoint)[0]                 # (npoint,) into the V·P points
        view = torch.div(idx, P, rounding_mode="floor")
        pix = tem_choose.reshape(-1)[idx]
        chunk = max(1, int(chunk))
        starts = range(0, V, chunk)
        if progress:
            from tqdm import tqdm
            starts = tqdm(starts, desc="template features", unit="chunk")
        rows, feats = [], []
        for s in starts:
            used = [v for v in range(s, min(s + chunk, V)) if bool((view == v).any())]
            if not used:
                continue
            coarse = self.rgb_net.coarse_map(tem_rgb[used])
            for k, v in enumerate(used):
                sel = (view == v).nonzero()[:, 0]
                rows.append(sel)
                feats.append(sample_upsampled(coarse[k:k + 1], pix[sel][None], tuple(tem_rgb.shape[-2:]))[0])
        rows_t, feats_t = torch.cat(rows), torch.cat(feats)
        dense_fo = feats_t.new_empty(npoint, feats_t.shape[-1])
        dense_fo[rows_t] = feats_t
        return gather_points(pts, idx[None]), dense_fo[None]

    def _check_choose(self, rgb: torch.Tensor, choose: torch.Tensor) -> None:
        H, W = rgb.shape[-2:]
        if choose.dim() != 2 or choose.shape[0] != rgb.shape[0]:
            raise InputError(f"choose must be (B,N) flat pixel indices for B={rgb.shape[0]} images, "
                             f"got {tuple(choose.shape)}")
        if choose.numel() and (int(choose.min()) < 0 or int(choose.max()) >= H * W):
            raise InputError(f"choose indices must lie in [0, {H * W}) (flat row*{W}+col), "
                             f"got range [{int(choose.min())}, {int(choose.max())}]")
