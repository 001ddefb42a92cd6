"""PEM image features: a timm ViT with a multi-level linear up-sampling head (Official:
PEM/model/feature_extraction.py:ViTEncoder, ViT_AE).

`ViTEncoder.rgb_net` (`ViTAutoEncoder`) holds the official children `vit` (timm `VisionTransformer`
with its unused 1000-class head) and `output_upscaling` (Linear), so the state_dict keys are the
official `rgb_net.vit.*` / `rgb_net.output_upscaling.*`.

Images are the PEM crops: (B, 3, 224, 224), **BGR** channel order normalised with the ImageNet RGB
statistics, as the official inputs (Official: PEM/run_inference_custom.py:_get_template, get_test_data).
Pixel indices (`choose`) are flat `row * 224 + col` indices into the crop.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ...errors import InputError
from .ops import furthest_point_sample, gather_points

_SHUFFLE = 4  # each patch token becomes a 4x4 block of feature pixels (14x14 -> 56x56)
# Above this fraction of the 56x56 cells touched, building the whole map is faster than selecting.
_DENSE_CELL_FRACTION = 0.5


def _vision_transformer(**kwargs) -> Any:
    """A timm `VisionTransformer` (typed Any: timm is the optional `pem` extra, imported here only)."""
    try:
        from timm.models.vision_transformer import VisionTransformer
    except ImportError as exc:  # timm is the optional `pem` extra
        raise ImportError("the PEM needs timm >= 1.0: pip install 'sam6d[pem]'") from exc
    if not hasattr(VisionTransformer, "forward_intermediates"):
        raise ImportError(
            "the PEM needs timm >= 1.0 (VisionTransformer.forward_intermediates): pip install -U 'timm>=1.0'"
        )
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

    def __init__(
        self,
        vit_depth: int = 12,
        vit_heads: int = 12,
        embed_dim: int = 768,
        out_dim: int = 256,
        patch_size: int = 16,
        img_size: int = 224,
        use_pyramid_feat: bool = True,
    ):
        super().__init__()
        self.vit = _vision_transformer(
            img_size=img_size,
            patch_size=patch_size,
            embed_dim=embed_dim,
            depth=vit_depth,
            num_heads=vit_heads,
            mlp_ratio=4.0,
            qkv_bias=True,
            num_classes=1000,
            class_token=True,
            global_pool="token",
            norm_layer=partial(nn.LayerNorm, eps=1e-6),
        )
        self.use_pyramid_feat = use_pyramid_feat
        self.level_idx = level_indices(vit_depth) if use_pyramid_feat else [vit_depth - 1]
        self.out_dim = out_dim
        self.img_size = img_size
        self.grid = img_size // patch_size
        in_dim = embed_dim * len(self.level_idx)
        self.output_upscaling = nn.Linear(in_dim, _SHUFFLE * _SHUFFLE * out_dim)

    def levels(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B,3,H,W) -> (L,B,1+g²,embed): pyramid levels, each through `vit.norm`; token 0 is cls."""
        outs = self.vit.forward_intermediates(
            rgb,
            indices=self.level_idx,
            norm=True,
            return_prefix_tokens=True,
            output_fmt="NLC",
            intermediates_only=True,
            stop_early=True,
        )
        return torch.stack([torch.cat([prefix, tokens], dim=1) for tokens, prefix in outs])

    def tokens(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B,3,224,224) -> (B, g², L·embed): the normalised pyramid levels concatenated, cls dropped."""
        outs = self.vit.forward_intermediates(
            rgb, indices=self.level_idx, norm=True, output_fmt="NLC", intermediates_only=True, stop_early=True
        )
        return torch.cat(outs, dim=-1)

    def tokens_at(self, rgb: torch.Tensor, image: torch.Tensor, patch: torch.Tensor) -> torch.Tensor:
        """Rows of `tokens(rgb)` at (image, patch) pairs (R,) -> (R, L·embed), the last block's MLP run only there.

        Every block but the last needs all tokens; in the last one, attention needs all of them as
        keys, but its MLP (two thirds of the block) only runs on the rows asked for.
        """
        vit, depth = self.vit, len(self.vit.blocks)
        last = vit.blocks[depth - 1]
        if self.level_idx[-1] != depth - 1 or type(last).forward is not _timm_block_forward():
            return self.tokens(rgb)[image, patch]
        take = sorted(set(self.level_idx[:-1]) | {depth - 2})
        outs = vit.forward_intermediates(
            rgb,
            indices=take,
            norm=False,
            return_prefix_tokens=True,
            output_fmt="NLC",
            intermediates_only=True,
            stop_early=True,
        )
        full = {i: torch.cat([prefix, tok], dim=1) for i, (tok, prefix) in zip(take, outs)}
        row = patch + vit.num_prefix_tokens
        x = full[depth - 2]
        x = x + last.drop_path1(last.ls1(last.attn(last.norm1(x))))  # timm Block.forward, line 1
        x = x[image, row]
        x = x + last.drop_path2(last.ls2(last.mlp(last.norm2(x))))  # line 2, on the rows needed
        levels = [vit.norm(full[i][image, row]) for i in self.level_idx[:-1]] + [vit.norm(x)]
        return torch.cat(levels, dim=-1)

    def coarse_map(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B,3,224,224) -> pixel-shuffled map (B, 56, 56, out_dim), channels last (before upsampling)."""
        y = self.output_upscaling(self.tokens(rgb))  # (B, g², 16·C)
        B, g, s, C = y.shape[0], self.grid, _SHUFFLE, self.out_dim
        # Linear channel (sub_row*4 + sub_col)*C + c  ->  pixel (4·patch_row + sub_row, 4·patch_col + sub_col)
        y = y.view(B, g, g, s, s, C).permute(0, 1, 3, 2, 4, 5)
        return y.reshape(B, g * s, g * s, C)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B,3,224,224) -> (B,out_dim,224,224), the official full-resolution map."""
        fm = self.coarse_map(rgb).permute(0, 3, 1, 2)
        return F.interpolate(fm, size=rgb.shape[-2:], mode="bilinear", align_corners=False)

    def features_at(self, rgb: torch.Tensor, image: torch.Tensor, pix: torch.Tensor) -> torch.Tensor:
        """Values of the upsampled feature map at single pixels, computing only what they need.

        rgb (B,3,224,224); image (M,) which of the B images, pix (M,) flat row*224+col pixel indices
        -> (M, out_dim). Equal (to rounding) to `forward` then gather: each pixel blends 4 cells of
        the 56x56 map, and a cell is one out_dim-slice of the up-scaling Linear applied to one patch
        token, so only those slices of those tokens are computed (`tokens_at`). When most cells are
        touched (dense instance sampling) the whole map is built instead, which is then faster.
        """
        s, C, side = _SHUFFLE, self.out_dim, self.grid * _SHUFFLE
        if pix.numel() == 0:
            return self.output_upscaling.bias.new_zeros(0, C)
        cells, wy, wx = bilinear_cells(pix, side, self.img_size)  # (M, 4) flat ids into side²
        unique, inverse = torch.unique(image[:, None] * side * side + cells, return_inverse=True)
        if unique.numel() > _DENSE_CELL_FRACTION * rgb.shape[0] * side * side:  # most of the map: build it
            coarse = self.coarse_map(rgb).reshape(-1, C)  # (B·side², C)
            return blend_cells(coarse[image[:, None] * side * side + cells], wy, wx)
        b, cell = torch.div(unique, side * side, rounding_mode="floor"), unique % side**2
        row, col = torch.div(cell, side, rounding_mode="floor"), cell % side
        patch = torch.div(row, s, rounding_mode="floor") * self.grid + torch.div(col, s, rounding_mode="floor")
        sub = (row % s) * s + col % s
        pairs, token_row = torch.unique(b * self.grid**2 + patch, return_inverse=True)
        x = self.tokens_at(rgb, torch.div(pairs, self.grid**2, rounding_mode="floor"), pairs % self.grid**2)[
            token_row
        ]  # (U, L·embed)
        weight = self.output_upscaling.weight.view(s * s, C, -1)
        bias = self.output_upscaling.bias.view(s * s, C)
        order = torch.argsort(sub, stable=True)
        counts = torch.bincount(sub, minlength=s * s).tolist()
        parts = [
            F.linear(x[rows], weight[k], bias[k]) for k, rows in enumerate(torch.split(order, counts)) if counts[k]
        ]
        table = parts[0].new_empty(unique.shape[0], C)
        table[order] = torch.cat(parts)
        return blend_cells(table[inverse], wy, wx)


def _timm_block_forward():
    from timm.models.vision_transformer import Block

    return Block.forward


def _bilinear_taps(pix: torch.Tensor, size_in: int, size_out: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Source taps of `F.interpolate(bilinear, align_corners=False)` for output coordinates `pix`.

    Returns (i0, i1, w1): neighbour indices into the input axis and the weight of i1.
    """
    scale = size_in / size_out
    src = ((pix.to(torch.float32) + 0.5) * scale - 0.5).clamp_min(0.0)
    i0 = src.floor().long().clamp_max(size_in - 1)
    i1 = (i0 + 1).clamp_max(size_in - 1)
    return i0, i1, src - i0.to(src.dtype)


def bilinear_cells(pix: torch.Tensor, side_in: int, side_out: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Bilinear taps of flat output pixels `pix` (...,) of a side_out² image upsampled from side_in².

    Returns cells (..., 4) flat input ids in the order (y0x0, y0x1, y1x0, y1x1) and the weights
    wy, wx (...,) of the y1 row and the x1 column (`F.interpolate`, align_corners=False).
    """
    y0, y1, wy = _bilinear_taps(torch.div(pix, side_out, rounding_mode="floor"), side_in, side_out)
    x0, x1, wx = _bilinear_taps(pix % side_out, side_in, side_out)
    cells = torch.stack([y0 * side_in + x0, y0 * side_in + x1, y1 * side_in + x0, y1 * side_in + x1], dim=-1)
    return cells, wy, wx


def blend_cells(values: torch.Tensor, wy: torch.Tensor, wx: torch.Tensor) -> torch.Tensor:
    """values (..., 4, C) at the cells of `bilinear_cells` -> (..., C), in `F.interpolate`'s order."""
    wy, wx = wy[..., None].to(values.dtype), wx[..., None].to(values.dtype)
    top = values[..., 0, :] * (1 - wx) + values[..., 1, :] * wx
    bottom = values[..., 2, :] * (1 - wx) + values[..., 3, :] * wx
    return top * (1 - wy) + bottom * wy


class ViTEncoder(nn.Module):
    """The PEM feature extractor (official `ViTEncoder`); its only child is `rgb_net`."""

    def __init__(
        self,
        vit_depth: int = 12,
        vit_heads: int = 12,
        embed_dim: int = 768,
        out_dim: int = 256,
        patch_size: int = 16,
        img_size: int = 224,
        use_pyramid_feat: bool = True,
    ):
        super().__init__()
        self.rgb_net = ViTAutoEncoder(vit_depth, vit_heads, embed_dim, out_dim, patch_size, img_size, use_pyramid_feat)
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

        Computes only the cells of the 56×56 map that the chosen pixels blend (`features_at`), so
        neither the full map nor the (B,C,224,224) upsampled map is built.
        """
        self._check_choose(rgb, choose)
        B, N = choose.shape
        image = torch.arange(B, device=choose.device).repeat_interleave(N)
        return self.rgb_net.features_at(rgb, image, choose.reshape(-1)).view(B, N, -1)

    forward = point_features

    def object_features(
        self,
        tem_rgb: torch.Tensor,
        tem_pts: torch.Tensor,
        tem_choose: torch.Tensor,
        npoint: int = 2048,
        chunk: int = 16,
        progress: bool = False,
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
        if (
            tem_rgb.dim() != 4
            or tem_pts.dim() != 3
            or tem_pts.shape[0] != V
            or tem_pts.shape[-1] != 3
            or tem_choose.shape != tem_pts.shape[:2]
        ):
            raise InputError(
                f"object_features expects tem_rgb (V,3,H,W), tem_pts (V,P,3), tem_choose (V,P); got "
                f"{tuple(tem_rgb.shape)}, {tuple(tem_pts.shape)}, {tuple(tem_choose.shape)}"
            )
        P = tem_pts.shape[1]
        if V * P < npoint:
            raise InputError(
                f"object_features needs at least npoint={npoint} template points, got "
                f"{V} views x {P}; sample more points per view"
            )
        self._check_choose(tem_rgb, tem_choose)
        pts = tem_pts.reshape(1, V * P, 3)
        idx = furthest_point_sample(pts, npoint)[0]  # (npoint,) into the V·P points
        view = torch.div(idx, P, rounding_mode="floor")
        pix = tem_choose.reshape(-1)[idx]
        chunk = max(1, int(chunk))
        starts = range(0, V, chunk)
        if progress:
            from tqdm import tqdm

            starts = tqdm(starts, desc="template features", unit="chunk")
        rows, feats = [], []
        for s in starts:
            sel = torch.nonzero((view >= s) & (view < s + chunk))[:, 0]
            if not sel.numel():
                continue
            used, local = torch.unique(view[sel], return_inverse=True)  # views with sampled points
            rows.append(sel)
            feats.append(self.rgb_net.features_at(tem_rgb[used], local, pix[sel]))
        rows_t, feats_t = torch.cat(rows), torch.cat(feats)
        dense_fo = feats_t.new_empty(npoint, feats_t.shape[-1])
        dense_fo[rows_t] = feats_t
        return gather_points(pts, idx[None]), dense_fo[None]

    def _check_choose(self, rgb: torch.Tensor, choose: torch.Tensor) -> None:
        H, W = rgb.shape[-2:]
        if choose.dim() != 2 or choose.shape[0] != rgb.shape[0]:
            raise InputError(
                f"choose must be (B,N) flat pixel indices for B={rgb.shape[0]} images, got {tuple(choose.shape)}"
            )
        if choose.numel() and (int(choose.min()) < 0 or int(choose.max()) >= H * W):
            raise InputError(
                f"choose indices must lie in [0, {H * W}) (flat row*{W}+col), "
                f"got range [{int(choose.min())}, {int(choose.max())}]"
            )
