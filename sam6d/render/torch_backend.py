"""Pure-PyTorch z-buffer rasteriser with the same outputs and conventions as the moderngl backend.

For a group of views at once: faces to the camera frame -> clip at the near plane -> project ->
for every (triangle, pixel row) the exact span of pixel centres inside the triangle (inclusive by
1e-6 px, so shared edges leave no holes) -> depth of each pixel by intersecting its ray with the
face plane -> z-buffer with ``scatter_reduce(amin)`` on an int64 key (float32 depth bits << 32 |
face) -> shading of the winners with 3D (= perspective-correct) barycentrics from a per-(view, face)
table. Geometry per triangle/row is float64, per-pixel work float32.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..types import ObjectModel
from .base import RenderOutput, check_inputs, clip_planes, finish, mesh_arrays

__all__ = ["TorchRenderer"]

_EMPTY = torch.iinfo(torch.int64).max
_EPS_PX = 1e-6


def _clip_near(tri: torch.Tensor, near: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Clip camera-frame triangles (T, 3, 3) at z = near (T,): clipped triangles (T', 3, 3) and the
    index of each one's source triangle (T',)."""
    behind = tri[..., 2] < near[:, None]
    nb = behind.sum(1)
    keep = torch.nonzero(nb == 0).squeeze(1)
    out, src = [tri[keep]], [keep]
    for count in (1, 2):
        idx = torch.nonzero(nb == count).squeeze(1)
        if len(idx) == 0:
            continue
        odd = behind[idx] if count == 1 else ~behind[idx]  # the corner alone on its side goes first
        order = (odd.to(torch.uint8).argmax(1)[:, None] + torch.arange(3, device=tri.device)[None]) % 3
        p = torch.gather(tri[idx], 1, order[..., None].expand(-1, -1, 3))
        a, b, c = p[:, 0], p[:, 1], p[:, 2]
        zn = near[idx][:, None]
        ab = a + (b - a) * ((zn - a[:, 2:]) / (b[:, 2:] - a[:, 2:]))
        ac = a + (c - a) * ((zn - a[:, 2:]) / (c[:, 2:] - a[:, 2:]))
        if count == 1:  # a behind: the quad ab, b, c, ac
            out += [torch.stack([ab, b, c], 1), torch.stack([ab, c, ac], 1)]
            src += [idx, idx]
        else:  # only a in front
            out.append(torch.stack([a, ab, ac], 1))
            src.append(idx)
    return torch.cat(out), torch.cat(src)


def _repeat(rows: torch.Tensor, counts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Repeat each row of ``rows`` (n, C) ``counts`` (n,) times; also the rank of each copy (0, 1, ...)."""
    out = rows.repeat_interleave(counts, dim=0)
    start = (torch.cumsum(counts, 0) - counts).repeat_interleave(counts)
    return out, torch.arange(len(out), device=rows.device) - start


def _chunks(counts: torch.Tensor, budget: int):
    """Yield (start, stop) ranges of ``counts`` whose sums stay under ``budget`` (one item at least)."""
    ends = torch.cumsum(counts, 0)
    start = 0
    while start < len(counts):
        base = int(ends[start - 1]) if start else 0
        stop = max(int(torch.searchsorted(ends, base + budget, right=True)), start + 1)
        yield start, stop
        start = stop


def _bases(c: torch.Tensor) -> torch.Tensor:
    """Corner values (..., 3, C) -> (..., 3C): c0, c1 - c0, c2 - c0 (for a + b1 d1 + b2 d2)."""
    return torch.cat([c[..., 0, :], c[..., 1, :] - c[..., 0, :], c[..., 2, :] - c[..., 0, :]], -1)


def _interp(tab: torch.Tensor, b1: torch.Tensor, b2: torch.Tensor) -> torch.Tensor:
    """Evaluate (N, 3C) bases at barycentrics b1, b2 (N, 1) -> (N, C)."""
    C = tab.shape[1] // 3
    return tab[:, :C] + b1 * tab[:, C : 2 * C] + b2 * tab[:, 2 * C :]


class TorchRenderer:
    """Z-buffer rasteriser in PyTorch; ``chunk`` bounds the pixels processed at once."""

    name = "torch"

    def __init__(self, device: str | torch.device = "cpu", chunk: int = 1 << 21):
        self.device = torch.device(device)
        self.chunk = int(chunk)

    def render(
        self,
        models: Sequence[ObjectModel],
        R: np.ndarray,
        t: np.ndarray,
        K: np.ndarray,
        width: int,
        height: int,
        *,
        ambient: float = 0.45,
        light_dir: np.ndarray | None = None,
        background: tuple[int, int, int] = (0, 0, 0),
    ) -> RenderOutput:
        """Render V views of M models (R (V, M, 3, 3), t (V, M, 3)); see renderer.py."""
        R, t, K, light = check_inputs(models, R, t, K, width, height, ambient, light_dir)
        W, H, V = int(width), int(height), R.shape[0]
        arrays = [mesh_arrays(m) for m in models]
        planes = clip_planes(arrays, R, t)
        dev, f64 = self.device, torch.float64
        pos = [torch.from_numpy(a.pos).to(dev, f64) for a in arrays]
        nrm = [torch.from_numpy(a.normal).to(dev, f64) for a in arrays]
        first = np.cumsum([0] + [len(a.pos) for a in arrays])
        model_of = torch.cat([torch.full((len(a.pos),), m, dtype=torch.long) for m, a in enumerate(arrays)]).to(dev)
        face_tab = torch.cat(
            [_bases(torch.cat(pos)), _bases(torch.from_numpy(np.concatenate([a.color for a in arrays])).to(dev, f64))],
            1,
        ).float()  # (F, 18)
        Rt, tt = torch.from_numpy(R).to(dev, f64), torch.from_numpy(t).to(dev, f64)
        Kt = torch.from_numpy(K).to(dev, f64)
        near = torch.from_numpy(planes[:, 0]).to(dev, f64)
        out = {
            "rgb": torch.zeros((V * H * W, 3), dtype=torch.uint8),
            "z": torch.zeros(V * H * W),
            "xyz": torch.zeros((V * H * W, 3)),
            "inst": torch.full((V * H * W,), -1, dtype=torch.int32),
        }
        nF = int(first[-1])
        per_pass = max(1, (1 << 19) // max(nF, 1))
        for v0 in range(0, V, per_pass):
            v1 = min(V, v0 + per_pass)
            cam = torch.cat(
                [torch.einsum("vij,fkj->vfki", Rt[v0:v1, m], p) + tt[v0:v1, m, None, None] for m, p in enumerate(pos)],
                1,
            )  # (v, F, 3, 3) camera frame
            ncam = torch.cat([torch.einsum("vij,fkj->vfki", Rt[v0:v1, m], n) for m, n in enumerate(nrm)], 1)
            zbuf = torch.full(((v1 - v0) * H * W,), _EMPTY, dtype=torch.int64, device=dev)
            self._rasterise(cam.reshape(-1, 3, 3), near[v0:v1].repeat_interleave(nF), Kt, W, H, nF, zbuf)
            hit = torch.nonzero(zbuf != _EMPTY).squeeze(1)
            if len(hit) == 0:
                continue
            key = zbuf.index_select(0, hit)
            depth = (key >> 32).to(torch.int32).view(torch.float32)
            res = self._shade(
                hit,
                key & 0xFFFFFFFF,
                depth,
                cam,
                ncam,
                model_of,
                face_tab,
                arrays,
                first,
                Kt,
                W,
                H,
                float(ambient),
                torch.from_numpy(light).to(dev, torch.float32),
            )
            at = hit.cpu() + v0 * H * W
            for k, val in zip(("rgb", "z", "xyz", "inst"), res):
                out[k].index_copy_(0, at, val.cpu())
        as_np = lambda k, *shape: out[k].numpy().reshape(V, H, W, *shape)  # noqa: E731
        return finish(as_np("rgb", 3), as_np("z"), as_np("xyz", 3), as_np("inst"), background)

    def _rasterise(
        self, cam: torch.Tensor, near: torch.Tensor, Kt: torch.Tensor, W: int, H: int, n_faces: int, zbuf: torch.Tensor
    ) -> None:
        """Scatter the depth keys of triangles cam (v*F, 3, 3) (view-major) into zbuf (v*H*W,)."""
        ids = torch.nonzero(cam[..., 2].amax(1) >= near).squeeze(1)
        tri, src = _clip_near(cam.index_select(0, ids), near.index_select(0, ids))
        src = ids.index_select(0, src)
        full = cam.index_select(0, src)
        normal = torch.linalg.cross(full[:, 1] - full[:, 0], full[:, 2] - full[:, 0])
        dplane = (normal * full[:, 0]).sum(-1, keepdim=True)
        fx, s, cx, fy, cy = (float(Kt[i, j]) for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2)))
        iz = 1.0 / tri[..., 2]
        u = fx * tri[..., 0] * iz + s * tri[..., 1] * iz + cx  # (T, 3) pixel coordinates
        v = fy * tri[..., 1] * iz + cy
        y0 = torch.ceil(v.amin(1, keepdim=True) - _EPS_PX).clamp(min=0)
        y1 = torch.floor(v.amax(1) + _EPS_PX).clamp(max=H - 1)
        visible = (u.amax(1) >= -0.5) & (u.amin(1) <= W - 0.5) & (dplane[:, 0].abs() > 0)
        rows = torch.where(visible, (y1 - y0[:, 0] + 1).clamp(min=0), torch.zeros_like(y1)).long()
        base_px = (torch.div(src, n_faces, rounding_mode="floor") * H * W).double()[:, None]
        face = (src % n_faces).double()[:, None]
        tri_tab = torch.cat([u, v, normal, dplane, y0, base_px, face], 1)  # (T, 13) float64
        for a, b in _chunks(rows, self.chunk // 8):
            tt, rank = _repeat(tri_tab[a:b], rows[a:b])
            y = tt[:, 10] + rank
            xl, xr = self._spans(tt[:, 0:3], tt[:, 3:6], y, W)
            n, ry = tt[:, 6:9], (y - cy) / fy
            alpha = n[:, 0] / fx  # n . ray = alpha * px + beta
            beta = n[:, 1] * ry + n[:, 2] - n[:, 0] * (cx + s * ry) / fx
            npx = (xr - xl + 1).clamp(min=0).long()
            row_f = torch.stack([tt[:, 9], alpha, beta + alpha * xl], 1).float()
            row_i = torch.stack([(tt[:, 11] + y * W + xl).long(), tt[:, 12].long()], 1)
            for c, d in _chunks(npx, self.chunk):
                rf, off = _repeat(row_f[c:d], npx[c:d])
                ri = row_i[c:d].repeat_interleave(npx[c:d], dim=0)
                depth = rf[:, 0] / (rf[:, 1] * off.float() + rf[:, 2])
                key = (depth.view(torch.int32).long() << 32) | ri[:, 1]
                key = torch.where(depth > 0, key, _EMPTY)
                zbuf.scatter_reduce_(0, ri[:, 0] + off, key, reduce="amin")

    @staticmethod
    def _spans(u: torch.Tensor, v: torch.Tensor, y: torch.Tensor, W: int) -> tuple[torch.Tensor, torch.Tensor]:
        """First/last pixel column (R,) whose centre on row y (R,) lies in the triangle (u, v) (R, 3)."""
        lo = torch.full_like(y, float("inf"))
        hi = torch.full_like(y, -float("inf"))
        for i in range(3):
            ua, va, ub, vb = u[:, i], v[:, i], u[:, (i + 1) % 3], v[:, (i + 1) % 3]
            dv = vb - va
            crosses = (y >= torch.minimum(va, vb) - _EPS_PX) & (y <= torch.maximum(va, vb) + _EPS_PX) & (dv != 0)
            tt = ((y - va) / torch.where(dv != 0, dv, torch.ones_like(dv))).clamp(0, 1)
            x = ua + tt * (ub - ua)
            lo = torch.where(crosses, torch.minimum(lo, x), lo)
            hi = torch.where(crosses, torch.maximum(hi, x), hi)
        ok = torch.isfinite(lo)
        xl = torch.where(ok, torch.ceil(lo - _EPS_PX).clamp(min=0), torch.zeros_like(lo))
        xr = torch.where(ok, torch.floor(hi + _EPS_PX).clamp(max=W - 1), -torch.ones_like(hi))
        return xl, xr

    def _shade(self, hit, face, z, cam, ncam, model_of, face_tab, arrays, first, Kt, W, H, ambient, light):
        """rgb (N, 3) uint8, depth (N,), xyz (N, 3), instance (N,) of the winning pixels ``hit``
        (indices into this pass's views) showing faces ``face`` (N,) at depths ``z`` (N,)."""
        nF = len(model_of)
        v = torch.div(hit, H * W, rounding_mode="floor")
        rem = hit - v * (H * W)
        py = torch.div(rem, W, rounding_mode="floor")
        px = rem - py * W
        # per (view, face): A, g1, g2 (barycentrics b_k = (P - A) . g_k) and camera-frame normal bases
        c = cam.reshape(-1, 3, 3)
        e1, e2 = c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]
        n = torch.linalg.cross(e1, e2)
        nn2 = (n * n).sum(-1, keepdim=True).clamp_min(1e-300)
        pair_tab = torch.cat(
            [c[:, 0], torch.linalg.cross(e2, n) / nn2, torch.linalg.cross(n, e1) / nn2, _bases(ncam.reshape(-1, 3, 3))],
            1,
        ).float()
        tab = pair_tab.index_select(0, v * nF + face)  # (N, 18)
        fx, s, cx, fy, cy = (float(Kt[i, j]) for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2)))
        ry = (py.float() - cy) / fy
        ray = torch.stack([(px.float() - cx - s * ry) / fx, ry, torch.ones_like(ry)], -1)
        P = ray * z[:, None]
        d = P - tab[:, 0:3]
        b1 = (d * tab[:, 3:6]).sum(-1, keepdim=True)
        b2 = (d * tab[:, 6:9]).sum(-1, keepdim=True)
        ft = face_tab.index_select(0, face)
        xyz, albedo = _interp(ft[:, :9], b1, b2), _interp(ft[:, 9:], b1, b2)
        nrm = _interp(tab[:, 9:], b1, b2)
        nrm = nrm * torch.where((nrm * P).sum(-1, keepdim=True) > 0, -1.0, 1.0)
        nrm = nrm / nrm.norm(dim=1, keepdim=True).clamp_min(1e-30)
        shade = ambient + (1 - ambient) * (-(nrm * light).sum(-1, keepdim=True)).clamp_min(0)
        m = model_of.index_select(0, face)
        for k, a in enumerate(arrays):
            if a.texture is not None:
                sel = torch.nonzero(m == k).squeeze(1)
                uvc = _bases(torch.from_numpy(a.uv).to(hit.device)).index_select(0, face[sel] - int(first[k]))
                albedo[sel] = _sample(a.texture, _interp(uvc, b1[sel], b2[sel]))
        rgb = torch.round((albedo * shade).clamp(0, 1) * 255).to(torch.uint8)
        return rgb, z, xyz, m.to(torch.int32)


def _sample(texture: np.ndarray, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup with wrap-around (GL_REPEAT + GL_LINEAR): uv (N, 2) with v up -> (N, 3) in [0, 1]."""
    h, w = texture.shape[:2]
    tex = torch.from_numpy(np.ascontiguousarray(texture)).to(uv.device).permute(2, 0, 1)[None].float()
    tex = F.pad(tex, (1, 1, 1, 1), mode="circular") / 255.0
    fu = uv[:, 0] - torch.floor(uv[:, 0])
    fv = (1 - uv[:, 1]) - torch.floor(1 - uv[:, 1])
    grid = torch.stack([(2 * fu * w + 2) / (w + 2) - 1, (2 * fv * h + 2) / (h + 2) - 1], -1)
    out = F.grid_sample(tex, grid.float()[None, None], mode="bilinear", padding_mode="border", align_corners=False)
    return out[0, :, 0].T
