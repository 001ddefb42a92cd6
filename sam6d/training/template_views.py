"""Template providers of PEM training: the two template views of each object, rendered by sam6d
(`OnboardingTemplates`, for BOP folders) or read from MegaPose's `templates/` (`MegaPoseTemplates`).
Used by the sources in `sam6d.training.data`."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import InputError
from .samples import TemplateViews


def decode_image(data: bytes, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise InputError("cannot decode image bytes")
    return img


def decode_rgb(data: bytes) -> np.ndarray:
    img = decode_image(data, cv2.IMREAD_COLOR)
    return np.ascontiguousarray(img[:, :, ::-1])


class OnboardingTemplates:
    """Two training templates per object rendered by sam6d's own renderer (MegaPose-style views).

    Cameras at the object centre + 2r·(−1,−1,−1)/… and + 2r·(1,1,1) (3.46 r away, r = max vertex
    distance from the centre), looking at the centre; 512², f 711.1. `models` maps obj_id -> an
    `ObjectModel` or a callable returning one. Rendered once per object (`prepare` renders them in
    the calling process, before DataLoader workers start) and cached in `cache_dir` as npz.
    """

    def __init__(
        self,
        models: dict[int, Any],
        cache_dir: str | Path | None = None,
        image_size: int = 512,
        focal: float = 711.1,
        renderer: str = "auto",
    ):
        self.models = dict(models)
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self.image_size, self.focal, self.renderer = int(image_size), float(focal), renderer
        self._mem: dict[int, TemplateViews] = {}

    def _path(self, obj_id: int) -> Path | None:
        return self.cache_dir / f"obj_{obj_id:06d}_train_templates.npz" if self.cache_dir else None

    def render(self, model) -> TemplateViews:
        from ..geometry.transforms import look_at_rotation
        from ..render import make_renderer, render_views

        centre = np.asarray(model.center, np.float64)
        r = float(np.linalg.norm(np.asarray(model.vertices) - centre, axis=1).max())
        Rs, ts = [], []
        for d in (np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0])):
            cam = centre + 2.0 * r * d
            R_c2o = look_at_rotation(centre - cam)  # camera axes in the object frame
            R = R_c2o.T
            Rs.append(R)
            ts.append(-R @ cam)
        s = self.image_size
        K = np.array([[self.focal, 0, (s - 1) / 2], [0, self.focal, (s - 1) / 2], [0, 0, 1]])
        out = render_views(
            make_renderer(self.renderer),
            model,
            np.stack(Rs).astype(np.float32),
            np.stack(ts).astype(np.float32),
            K,
            s,
            s,
        )
        return TemplateViews(rgb=out.rgb, mask=out.mask, xyz=out.xyz.astype(np.float32))

    def prepare(self, obj_ids=None) -> None:
        for oid in self.models if obj_ids is None else obj_ids:
            self.get(int(oid))

    def get(self, obj_id: int) -> TemplateViews | None:
        if obj_id in self._mem:
            return self._mem[obj_id]
        if obj_id not in self.models:
            return None
        path = self._path(obj_id)
        if path is not None and path.exists():
            z = np.load(path)
            tv = TemplateViews(rgb=z["rgb"], mask=z["mask"], xyz=z["xyz"])
        else:
            m = self.models[obj_id]
            tv = self.render(m() if callable(m) else m)
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(f".tmp{os.getpid()}.npz")
                np.savez_compressed(tmp, rgb=tv.rgb, mask=tv.mask, xyz=tv.xyz)
                os.replace(tmp, path)
        self._mem[obj_id] = tv
        return tv


class MegaPoseTemplates:
    """MegaPose template folders: `<templates>/<gso_id>/` or `<synset>/<source>/`, files
    rgb_{k}.png, mask_{k}.png (255 = object), xyz_{k}.npy (×0.1 -> m, official factor)."""

    def __init__(
        self,
        folder: str | Path,
        object_table: str | Path | list,
        views: tuple[int, ...] = (0, 1),
        xyz_scale: float = 0.1,
        cache_size: int = 256,
    ):
        self.folder = Path(folder)
        table = object_table if isinstance(object_table, list) else json.loads(Path(object_table).read_text())
        self.dirs: dict[int, Path] = {}
        for e in table:
            if "gso_id" in e:
                self.dirs[int(e["obj_id"])] = self.folder / str(e["gso_id"])
            elif "shapenet_synset_id" in e:
                self.dirs[int(e["obj_id"])] = self.folder / str(e["shapenet_synset_id"]) / str(e["shapenet_source_id"])
        self.views, self.xyz_scale, self.cache_size = tuple(views), float(xyz_scale), int(cache_size)
        self._mem: dict[int, TemplateViews] = {}

    def get(self, obj_id: int) -> TemplateViews | None:
        if obj_id in self._mem:
            return self._mem[obj_id]
        d = self.dirs.get(int(obj_id))
        if d is None or not d.is_dir():
            return None
        rgb, mask, xyz = [], [], []
        n = max(self.views) + 1
        for k in range(n):
            try:
                rgb.append(decode_rgb((d / f"rgb_{k}.png").read_bytes()))
                m = decode_image((d / f"mask_{k}.png").read_bytes())
                mask.append((m if m.ndim == 2 else m[:, :, 0]) == 255)
                xyz.append(np.load(d / f"xyz_{k}.npy").astype(np.float32) * self.xyz_scale)
            except (OSError, InputError, ValueError):
                return None
        tv = TemplateViews(rgb=np.stack(rgb), mask=np.stack(mask), xyz=np.stack(xyz))
        if len(self._mem) < self.cache_size:
            self._mem[obj_id] = tv
        return tv
