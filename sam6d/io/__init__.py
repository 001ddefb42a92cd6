"""File input/output: images, depth, cameras, meshes, observations, RLE, BOP/SAM-6D result files.

Millimetres exist only at this boundary and are converted once. Names are re-exported lazily so
that ``import sam6d.io`` (pulled in by ``sam6d.types``) does not import OpenCV or trimesh.
"""

from __future__ import annotations

from importlib import import_module

_EXPORTS = {
    "atomic": ["atomic_write_bytes", "atomic_write_text", "atomic_write_json", "atomic_save_png", "atomic_save_npz"],
    "images": ["read_rgb", "read_depth", "write_rgb", "write_depth_png"],
    "camera": ["read_camera", "write_camera", "write_scene_camera"],
    "mesh": ["load_mesh", "save_mesh_ply"],
    "validate": ["check_depth_scale", "check_run_inputs", "check_pipeline_inputs"],
    "observation": ["load_observation"],
    "rle": ["mask_to_rle", "rle_to_mask", "mask_to_compressed_rle"],
    "bop": [
        "pose_rows",
        "write_bop_results_csv",
        "read_bop_results_csv",
        "check_result_filename",
        "detection_records",
        "write_coco_detections",
        "read_coco_detections",
        "write_detection_ism_json",
        "write_detection_pem_json",
        "read_detection_ism_json",
        "read_detection_pem_json",
        "detections_from_records",
    ],
}
_LAZY = {name: mod for mod, names in _EXPORTS.items() for name in names}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'sam6d.io' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
