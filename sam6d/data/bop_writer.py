"""Write synthetic scenes in the BOP layout (millimetres only here, at the file boundary).

Layout written::

    <out>/models/obj_XXXXXX.ply (mm) + models_info.json (diameter, min_*, size_*, mm)
    <out>/<split>/<scene:06d>/rgb/<im:06d>.png, depth/<im:06d>.png (uint16, depth_scale mm/unit),
        mask/<im:06d>_<gt:06d>.png (full), mask_visib/<im:06d>_<gt:06d>.png (visible),
        scene_camera.json, scene_gt.json, scene_gt_info.json
    <out>/test_targets_bop19.json (rebuilt from every scene's scene_gt_info.json on disk)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry.boxes import mask_bbox_xywh
from ..io.bop_dataset import VISIB_MIN
from ..types import GroundTruth, ObjectModel

__all__ = ["SynthImage", "write_models", "write_scene", "write_targets"]


@dataclass
class SynthImage:
    """rgb (H,W,3) uint8, depth (H,W) float32 metres (0 = missing), K (3,3), instances."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    instances: list[GroundTruth]


def gt_info(inst: GroundTruth, depth: np.ndarray) -> dict:
    """scene_gt_info.json record: pixel counts, visible fraction and boxes of one instance."""
    assert inst.mask is not None and inst.mask_visib is not None  # synthesised instances carry their masks
    n_all = int(inst.mask.sum())
    n_vis = int(inst.mask_visib.sum())
    return {
        "bbox_obj": mask_bbox_xywh(inst.mask),
        "bbox_visib": mask_bbox_xywh(inst.mask_visib),
        "px_count_all": n_all,
        "px_count_valid": int((inst.mask & (depth > 0)).sum()),
        "px_count_visib": n_vis,
        "visib_fract": float(n_vis / n_all) if n_all else 0.0,
    }


def write_models(out_dir: str | Path, objects: list[ObjectModel]) -> Path:
    """models/obj_XXXXXX.ply (mm) and models_info.json; returns the models folder."""
    from ..io.atomic import atomic_write_json
    from ..io.mesh import save_mesh_ply

    models = Path(out_dir) / "models"
    info = {}
    for o in objects:
        save_mesh_ply(models / f"obj_{o.object_id:06d}.ply", o, units="mm")
        lo, hi = o.vertices.min(0).astype(np.float64) * 1000, o.vertices.max(0).astype(np.float64) * 1000
        info[str(o.object_id)] = {
            "diameter": float(o.diameter) * 1000,
            "min_x": float(lo[0]),
            "min_y": float(lo[1]),
            "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]),
            "size_y": float(hi[1] - lo[1]),
            "size_z": float(hi[2] - lo[2]),
        }
    atomic_write_json(models / "models_info.json", info, indent=1)
    return models


def write_scene(
    out_dir: str | Path, scene_id: int, images: list[SynthImage], depth_scale: float = 0.1, split: str = "test"
) -> Path:
    """Write one scene's images, masks, cameras and ground truth; returns the scene folder."""
    from ..io.atomic import atomic_save_png, atomic_write_json
    from ..io.camera import write_scene_camera
    from ..io.images import write_depth_png, write_rgb

    scene = Path(out_dir) / split / f"{scene_id:06d}"
    cams, gts, infos = {}, {}, {}
    for i, img in enumerate(images):
        write_rgb(scene / "rgb" / f"{i:06d}.png", img.rgb)
        write_depth_png(scene / "depth" / f"{i:06d}.png", img.depth, depth_scale=depth_scale)
        # the depth a reader gets back, so that px_count_valid matches the file
        stored = np.round(img.depth.astype(np.float64) * 1000 / depth_scale)
        cams[i] = (img.K, depth_scale)
        gts[str(i)] = [
            {
                "cam_R_m2c": np.asarray(g.R, np.float64).reshape(-1).tolist(),
                "cam_t_m2c": (np.asarray(g.t, np.float64) * 1000).tolist(),
                "obj_id": int(g.obj_id),
            }
            for g in img.instances
        ]
        infos[str(i)] = [gt_info(g, stored) for g in img.instances]
        for k, g in enumerate(img.instances):
            assert g.mask is not None and g.mask_visib is not None
            atomic_save_png(scene / "mask" / f"{i:06d}_{k:06d}.png", g.mask.astype(np.uint8) * 255)
            atomic_save_png(scene / "mask_visib" / f"{i:06d}_{k:06d}.png", g.mask_visib.astype(np.uint8) * 255)
    write_scene_camera(scene / "scene_camera.json", cams)
    atomic_write_json(scene / "scene_gt.json", gts, indent=1)
    atomic_write_json(scene / "scene_gt_info.json", infos, indent=1)
    return scene


def write_targets(out_dir: str | Path, split: str = "test", visib_min: float = VISIB_MIN) -> Path:
    """test_targets_bop19.json from every scene on disk (``BopDataset.targets_from_gt``): per (scene,
    image, object) the number of instances with visib_fract >= ``visib_min``. Needs models_info.json."""
    from ..io.atomic import atomic_write_json
    from ..io.bop_dataset import BopDataset

    targets = [
        {"im_id": t.im_id, "inst_count": t.inst_count, "obj_id": t.obj_id, "scene_id": t.scene_id}
        for t in BopDataset(out_dir, split).targets_from_gt(visib_min)
    ]
    return atomic_write_json(Path(out_dir) / "test_targets_bop19.json", targets, indent=1)
