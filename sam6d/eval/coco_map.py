"""COCO mAP@[.5:.95] / AP50 / AP75 of BOP22 detection records with pycocotools.

Ground truth is **modal**: the ``mask_visib`` masks (segm) and ``bbox_visib`` boxes (bbox) of the
target images (BOP22 defaults to amodal boxes; GroundTruth carries only visible boxes). GT instances with
visib_fract < 0.1 are marked crowd, so detections of them are neither rewarded nor penalised.
Image ids are ``scene_id * 1_000_000 + im_id``; category ids are object ids.
"""

from __future__ import annotations

import contextlib
import io
from typing import Any

from ..errors import InputError
from ..geometry.boxes import mask_bbox_xywh
from ..io.bop_dataset import VISIB_MIN
from ..io.rle import mask_to_compressed_rle

__all__ = ["score_coco", "coco_image_id"]


def coco_image_id(scene_id: int, im_id: int) -> int:
    return int(scene_id) * 1_000_000 + int(im_id)


def _det_rle(seg: dict) -> dict:
    from pycocotools import mask as mu

    if isinstance(seg.get("counts"), list):
        h, w = (int(v) for v in seg["size"])
        seg = mu.frPyObjects(seg, h, w)
    if isinstance(seg["counts"], bytes):
        seg = {**seg, "counts": seg["counts"].decode("ascii")}
    return seg


def _gt_annotations(dataset, ann_type: str) -> tuple[list[dict], list[dict]]:
    images: list[dict] = []
    anns: list[dict] = []
    for scene_id, im_id in dataset.target_images():
        img = dataset.image(scene_id, im_id)
        iid = coco_image_id(scene_id, im_id)
        images.append({"id": iid, "width": img.width, "height": img.height})
        for g in img.gt:
            crowd = int(g.visib_fract is not None and g.visib_fract < VISIB_MIN)
            ann: dict[str, Any] = {"id": len(anns) + 1, "image_id": iid, "category_id": int(g.obj_id), "iscrowd": crowd}
            mask = img.mask_visib(g.gt_index) if ann_type == "segm" else None
            if ann_type == "segm":
                if mask is None:
                    raise InputError(
                        f"scene {scene_id} image {im_id} gt {g.gt_index} has no mask_visib file; "
                        "segm mAP needs mask_visib/<im>_<gt>.png (use ann_type='bbox')"
                    )
                ann["segmentation"] = mask_to_compressed_rle(mask)
                ann["area"] = float(mask.sum())
                ann["bbox"] = [float(v) for v in mask_bbox_xywh(mask)] if mask.any() else [0.0, 0.0, 0.0, 0.0]
            else:
                box = g.bbox_visib
                if box is None:
                    m = img.mask_visib(g.gt_index)
                    if m is None:
                        raise InputError(
                            f"scene {scene_id} image {im_id} gt {g.gt_index} has neither bbox_visib "
                            "(scene_gt_info.json) nor a mask_visib file"
                        )
                    box = mask_bbox_xywh(m)
                box = [float(v) for v in box]
                if box[2] <= 0 or box[3] <= 0:  # not visible at all: nothing to detect
                    ann["iscrowd"], box = 1, [0.0, 0.0, 0.0, 0.0]
                ann["bbox"] = box
                ann["area"] = box[2] * box[3]
            anns.append(ann)
    return images, anns


def score_coco(dataset, detections: list[dict], ann_type: str = "segm") -> dict:
    """{"mAP", "AP50", "AP75", "ann_type", "gt", "n_images", "n_detections"} of BOP22 records
    ({scene_id, image_id, category_id, score, bbox xywh, segmentation RLE}) on the target images."""
    if ann_type not in ("segm", "bbox"):
        raise InputError(f"ann_type={ann_type!r}; use 'segm' (masks) or 'bbox' (boxes)")
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    images, anns = _gt_annotations(dataset, ann_type)
    ids = {im["id"] for im in images}
    cats = sorted(set(int(o) for o in dataset.models) | {a["category_id"] for a in anns})
    res = []
    for i, d in enumerate(detections):
        try:
            iid = coco_image_id(d["scene_id"], d["image_id"])
        except KeyError as e:
            raise InputError(f"detection {i} lacks {e}; records need scene_id, image_id, category_id, score") from e
        if iid not in ids:
            continue
        r: dict[str, Any] = {"image_id": iid, "category_id": int(d["category_id"]), "score": float(d["score"])}
        if ann_type == "segm":
            if "segmentation" not in d:
                raise InputError(f"detection {i} has no 'segmentation'; segm mAP needs RLE masks")
            r["segmentation"] = _det_rle(d["segmentation"])
        else:
            r["bbox"] = [float(v) for v in d["bbox"]]
        res.append(r)
    info = {
        "ann_type": ann_type,
        "gt": "modal (mask_visib)" if ann_type == "segm" else "modal (bbox_visib)",
        "n_images": len(images),
        "n_detections": len(res),
    }
    if not res or not anns:
        return {"mAP": 0.0, "AP50": 0.0, "AP75": 0.0, **info}
    gt = COCO()
    gt.dataset = {"images": images, "annotations": anns, "categories": [{"id": c, "name": str(c)} for c in cats]}
    with contextlib.redirect_stdout(io.StringIO()):
        gt.createIndex()
        dt = gt.loadRes(res)
        ev = COCOeval(gt, dt, iouType=ann_type)
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    s = [max(float(v), 0.0) for v in ev.stats[:3]]  # -1 (no GT) -> 0
    return {"mAP": s[0], "AP50": s[1], "AP75": s[2], **info}
