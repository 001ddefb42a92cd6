"""Every per-frame output of a pipeline run, in one place (used by ``sam6d run``, the demo and ``sam6d eval``).

* ``detection_ism{suffix}.json`` / ``detection_pem{suffix}.json``: SAM-6D's own result files;
* ``vis_ism{suffix}.png`` / ``vis_pem{suffix}.png``: the instances and the poses drawn on the image;
* ``detections_coco.json`` and ``sam6d_custom-test.csv``: BOP22 COCO detections and BOP19 poses.
"""

from __future__ import annotations

from pathlib import Path

from ..types import ObjectTemplates, Observation

__all__ = ["RUN_FILES", "frame_records", "write_frame_outputs", "write_run_outputs"]

RUN_FILES = (
    "detection_ism.json",
    "detection_pem.json",
    "vis_ism.png",
    "vis_pem.png",
    "detections_coco.json",
    "sam6d_custom-test.csv",
)


def frame_records(result, scene_id: int, im_id: int, time_s: float) -> tuple[list[dict], list[dict]]:
    """BOP19 pose rows (R (3, 3), t (3,) mm) and BOP22 COCO detection records of one frame's result."""
    from .bop import detection_records, pose_rows

    return (
        pose_rows(result.poses, scene_id, im_id, time_s),
        detection_records(result.instance_detections, scene_id, im_id, time_s),
    )


def write_frame_outputs(
    out: str | Path,
    observation: Observation,
    result,
    templates: list[ObjectTemplates],
    suffix: str = "",
    vis_threshold: float = 0.0,
) -> None:
    """SAM-6D per-frame files in ``out``: detection_ism{suffix}.json, detection_pem{suffix}.json and
    the vis_ism{suffix}.png / vis_pem{suffix}.png drawings (poses scoring >= ``vis_threshold``)."""
    from ..viz import draw_detections, draw_poses
    from .bop import write_detection_ism_json, write_detection_pem_json
    from .images import write_rgb

    out, obs, res = Path(out), observation, result
    sid, iid = obs.scene_id, obs.image_id
    write_detection_ism_json(
        out / f"detection_ism{suffix}.json", res.instance_detections, sid, iid, res.timings.get("matching", 0.0)
    )
    write_detection_pem_json(out / f"detection_pem{suffix}.json", res.poses, res.detections, sid, iid, res.total_time)
    labels = {t.object_id: t.object.label for t in templates}
    write_rgb(out / f"vis_ism{suffix}.png", draw_detections(obs.rgb, res.instance_detections, labels))
    write_rgb(
        out / f"vis_pem{suffix}.png",
        draw_poses(obs.rgb, res.poses, {t.object_id: t for t in templates}, obs.K, threshold=vis_threshold),
    )


def write_run_outputs(
    out: str | Path, observation: Observation, result, templates: list[ObjectTemplates], vis_threshold: float = 0.0
) -> None:
    """All of ``RUN_FILES`` for one frame (what ``sam6d run`` writes)."""
    from .bop import write_bop_results_csv, write_coco_detections

    out = Path(out)
    write_frame_outputs(out, observation, result, templates, vis_threshold=vis_threshold)
    poses, detections = frame_records(result, observation.scene_id, observation.image_id, result.total_time)
    write_coco_detections(out / "detections_coco.json", detections)
    write_bop_results_csv(out / "sam6d_custom-test.csv", poses)
