"""BOP and SAM-6D result files. Millimetres exist only here: rows/records in memory use metres.

* BOP19 pose CSV ``scene_id,im_id,obj_id,score,R,t,time`` (R 9 row-major, t mm, one time per image).
* BOP22 COCO detection JSON list ``{scene_id, image_id, category_id, score, bbox xywh, segmentation, time}``.
* SAM-6D ``detection_ism.json`` (uncompressed RLE) and ``detection_pem.json`` (+ "R", "t" in mm).

All writers are atomic. Float32 values are written through their shortest decimal form and mm
translations are rounded to 1e-6 mm, so 0.1234 m is written as 123.4.
"""

from __future__ import annotations

import gzip
import json
import re
import warnings
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.boxes import mask_boxes
from ..types import Detections, PoseEstimates
from .atomic import atomic_write_json, atomic_write_text
from .rle import mask_to_compressed_rle, mask_to_rle, rle_to_mask

__all__ = [
    "BOP19_HEADER",
    "pose_rows",
    "write_bop_results_csv",
    "read_bop_results_csv",
    "check_result_filename",
    "check_consistent_times",
    "detection_records",
    "write_coco_detections",
    "read_coco_detections",
    "write_detection_ism_json",
    "write_detection_pem_json",
    "read_detection_ism_json",
    "read_detection_pem_json",
    "detections_from_records",
]

BOP19_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
_MM_DECIMALS = 6


def _f64(a) -> np.ndarray:
    """float64 copy; float32 goes through its shortest decimal repr (0.1f -> 0.1, not 0.10000000149)."""
    a = np.asarray(a)
    return a.astype(str).astype(np.float64) if a.dtype == np.float32 else a.astype(np.float64)


def _m_to_mm(t_m) -> np.ndarray:
    return np.round(_f64(t_m).reshape(3) * 1000.0, _MM_DECIMALS) + 0.0  # + 0.0 turns -0.0 into 0.0


def _time(time_s: float | None) -> float:
    return -1.0 if time_s is None else float(_f64(time_s))


def pose_rows(poses: PoseEstimates, scene_id: int, im_id: int, time_s: float | None) -> list[dict]:
    """PoseEstimates -> rows ``{scene_id, im_id, obj_id, score, R (3,3), t (3,) metres, time}``."""
    return [
        {
            "scene_id": int(scene_id),
            "im_id": int(im_id),
            "obj_id": int(poses.object_ids[i]),
            "score": float(_f64(poses.scores[i])),
            "R": _f64(poses.R[i]).reshape(3, 3),
            "t": _f64(poses.t[i]).reshape(3),
            "time": _time(time_s),
        }
        for i in range(len(poses))
    ]


def check_consistent_times(rows: list[dict], image_key: str = "im_id", unify: bool = False) -> list[dict]:
    """BOP needs one ``time`` per image. Raise InputError on a mismatch, or with ``unify`` set every
    row of an image to that image's largest time (returns new dicts)."""
    per_image: dict[tuple, float] = {}
    for r in rows:
        key = (int(r["scene_id"]), int(r[image_key]))
        t = float(r.get("time", -1.0))
        if key in per_image and per_image[key] != t and not unify:
            raise InputError(
                f"scene {key[0]} image {key[1]} has rows with times {per_image[key]} and {t}; "
                "BOP needs the same time (whole-image seconds) on every row of an image: "
                "pass unify_time=True or give one time per image"
            )
        per_image[key] = max(per_image.get(key, t), t)
    return [{**r, "time": per_image[(int(r["scene_id"]), int(r[image_key]))]} for r in rows]


def _fmt(values) -> str:
    return " ".join(repr(float(v)) for v in np.asarray(values).ravel())


def write_bop_results_csv(path: str | Path, rows: list[dict], unify_time: bool = False) -> Path:
    """Write BOP19 pose results; rows hold R (3,3) and t (3,) in **metres** (see ``pose_rows``)."""
    rows = check_consistent_times(rows, "im_id", unify=unify_time)
    lines = [BOP19_HEADER]
    for i, r in enumerate(rows):
        R = _f64(r["R"])
        if R.size != 9 or np.asarray(r["t"]).size != 3:
            raise InputError(f"row {i}: R must have 9 values and t 3 (got {R.size} and {np.asarray(r['t']).size})")
        lines.append(
            f"{int(r['scene_id'])},{int(r['im_id'])},{int(r['obj_id'])},{float(_f64(r['score']))!r},"
            f"{_fmt(R)},{_fmt(_m_to_mm(r['t']))},{float(r['time'])!r}"
        )
    return atomic_write_text(path, "\n".join(lines) + "\n")


def read_bop_results_csv(path: str | Path) -> list[dict]:
    """Read BOP19 pose results -> rows with R (3,3) float64 and t (3,) in **metres**."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"results file not found: '{p}'")
    lines = [ln.strip() for ln in p.read_text().splitlines() if ln.strip()]
    if not lines or lines[0].replace(" ", "") != BOP19_HEADER:
        raise InputError(f"'{p}' does not start with the BOP19 header '{BOP19_HEADER}'; is it a BOP19 result CSV?")
    rows = []
    for n, line in enumerate(lines[1:], start=2):
        f = line.split(",")
        try:
            if len(f) != 7:
                raise ValueError(f"{len(f)} fields instead of 7")
            R = np.array(f[4].split(), np.float64).reshape(3, 3)
            t_mm = np.array(f[5].split(), np.float64).reshape(3)
            rows.append(
                {
                    "scene_id": int(f[0]),
                    "im_id": int(f[1]),
                    "obj_id": int(f[2]),
                    "score": float(f[3]),
                    "R": R,
                    "t": t_mm / 1000.0,
                    "time": float(f[6]),
                }
            )
        except ValueError as e:
            raise InputError(
                f"'{p}' line {n} is malformed ({e}); expected {BOP19_HEADER} with 9 R and 3 t values"
            ) from e
    return rows


_NAME_RE = re.compile(r"^(?P<method>[^_]+)_(?P<dataset>[^_-]+)-(?P<split>[^_-]+)(?:-(?P<split_type>[^_-]+))?(?:_.*)?$")


def check_result_filename(path: str | Path) -> dict | None:
    """Parse ``METHOD_DATASET-SPLIT[-TYPE][_ID].csv|.json``; warn (never raise) if it does not fit."""
    name = Path(path).name
    for ext in (".json.gz", ".csv", ".json"):
        if name.endswith(ext):
            name = name[: -len(ext)]
            break
    m = _NAME_RE.match(name)
    if m is None:
        warnings.warn(
            f"result file name '{Path(path).name}' does not follow METHOD_DATASET-SPLIT.csv "
            "(e.g. sam6d_lmo-test.csv, no '_' in METHOD); the BOP scripts will not parse it",
            stacklevel=2,
        )
        return None
    return m.groupdict()


# ---------------------------------------------------------------- COCO / SAM-6D detection JSON


def _xywh(box) -> list[float]:
    x1, y1, x2, y2 = (float(v) for v in _f64(box).reshape(4))
    return [x1, y1, x2 - x1, y2 - y1]


def detection_records(
    detections: Detections, scene_id: int, image_id: int, time_s: float | None, rle: str = "compressed"
) -> list[dict]:
    """Detections -> BOP22 COCO records; ``rle`` = "compressed" (pycocotools string) or "uncompressed"."""
    if rle not in ("compressed", "uncompressed"):
        raise InputError(f"rle={rle!r}; use 'compressed' (BOP22) or 'uncompressed' (SAM-6D detection_ism.json)")
    enc = mask_to_compressed_rle if rle == "compressed" else mask_to_rle
    return [
        {
            "scene_id": int(scene_id),
            "image_id": int(image_id),
            "category_id": int(detections.object_ids[i]),
            "bbox": _xywh(detections.boxes[i]),
            "score": float(_f64(detections.scores[i])),
            "time": _time(time_s),
            "segmentation": enc(detections.masks[i]),
        }
        for i in range(len(detections))
    ]


_REQUIRED = ("scene_id", "image_id", "category_id", "score", "bbox")


def write_coco_detections(path: str | Path, dets: list[dict], unify_time: bool = False) -> Path:
    """Write BOP22 COCO detection records (.json or .json.gz), atomic."""
    for i, d in enumerate(dets):
        missing = [k for k in _REQUIRED if k not in d]
        if missing:
            raise InputError(f"detection record {i} lacks {missing}; build records with detection_records()")
    dets = check_consistent_times([{"time": -1.0, **d} for d in dets], "image_id", unify=unify_time)
    return atomic_write_json(path, dets)


def _read_json_list(path: str | Path, what: str) -> list[dict]:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} file not found: '{p}'")
    try:
        raw = gzip.decompress(p.read_bytes()) if p.name.endswith(".gz") else p.read_bytes()
        data = json.loads(raw)
    except (OSError, ValueError) as e:
        raise InputError(f"cannot parse {what} file '{p}' as JSON ({e})") from e
    if not isinstance(data, list) or not all(isinstance(d, dict) for d in data):
        raise InputError(f"{what} file '{p}' must hold a JSON list of detection objects")
    for i, d in enumerate(data):
        missing = [k for k in _REQUIRED if k not in d]
        if missing:
            raise InputError(f"record {i} of '{p}' lacks {missing}; expected keys {list(_REQUIRED)}")
    return data


def read_coco_detections(path: str | Path) -> list[dict]:
    """Read BOP22 COCO detection records (segmentation left encoded; see ``rle_to_mask``)."""
    return _read_json_list(path, "detections")


def write_detection_ism_json(
    path: str | Path, detections: Detections, scene_id: int = 0, image_id: int = 0, time_s: float | None = 0.0
) -> Path:
    """SAM-6D ``detection_ism.json``: list of records with uncompressed RLE, category_id = object id."""
    return atomic_write_json(path, detection_records(detections, scene_id, image_id, time_s, rle="uncompressed"))


def write_detection_pem_json(
    path: str | Path,
    poses: PoseEstimates,
    detections: Detections | None = None,
    scene_id: int = 0,
    image_id: int = 0,
    time_s: float | None = 0.0,
) -> Path:
    """SAM-6D ``detection_pem.json``: the ISM record of each pose plus "R" (3x3) and "t" (mm).

    ``score`` is ``poses.scores`` (pose score x ISM score). Bbox/segmentation come from the
    detection ``poses.detection_index`` points to, else from ``poses.masks``.
    """
    out = []
    for i in range(len(poses)):
        k = int(poses.detection_index[i])
        if detections is not None and 0 <= k < len(detections):
            box, mask = detections.boxes[k], detections.masks[k]
        else:
            mask = poses.masks[i]
            box = mask_boxes(mask[None])[0]
        out.append(
            {
                "scene_id": int(scene_id),
                "image_id": int(image_id),
                "category_id": int(poses.object_ids[i]),
                "bbox": _xywh(box),
                "score": float(_f64(poses.scores[i])),
                "time": _time(time_s),
                "segmentation": mask_to_rle(mask),
                "R": _f64(poses.R[i]).reshape(3, 3).tolist(),
                "t": _m_to_mm(poses.t[i]).tolist(),
            }
        )
    return atomic_write_json(path, out)


def _decode_records(data: list[dict], p: Path, height: int | None, width: int | None) -> list[dict]:
    out = []
    for i, d in enumerate(data):
        if "segmentation" not in d:
            raise InputError(f"record {i} of '{p}' has no 'segmentation'; it is not a SAM-6D detection file")
        mask = rle_to_mask(d["segmentation"])
        if height is not None and width is not None and mask.shape != (height, width):
            raise InputError(
                f"record {i} of '{p}' is for a {mask.shape[1]}x{mask.shape[0]} image but the "
                f"observation is {width}x{height}; use the detections made on this image"
            )
        out.append({**d, "object_id": int(d["category_id"]), "mask": mask, "box": _xywh_to_xyxy(d["bbox"])})
    return out


def read_detection_ism_json(path: str | Path, height: int | None = None, width: int | None = None) -> list[dict]:
    """Read SAM-6D ``detection_ism.json`` (or BOP22 COCO JSON): records plus "mask" (H,W) bool,
    "box" xyxy float32 and "object_id"; sizes are checked when height/width are given."""
    return _decode_records(_read_json_list(path, "detection_ism"), Path(path), height, width)


def read_detection_pem_json(path: str | Path, height: int | None = None, width: int | None = None) -> list[dict]:
    """Read SAM-6D ``detection_pem.json``: as ``read_detection_ism_json`` with "R" (3,3) and "t" in **metres**."""
    p = Path(path)
    recs = _decode_records(_read_json_list(p, "detection_pem"), p, height, width)
    for i, r in enumerate(recs):
        if "R" not in r or "t" not in r:
            raise InputError(f"record {i} of '{p}' has no 'R'/'t'; is it a detection_ism.json?")
        r["R"] = np.asarray(r["R"], np.float64).reshape(3, 3)
        r["t"] = np.asarray(r["t"], np.float64).reshape(3) / 1000.0
    return recs


def detections_from_records(
    records: list[dict], height: int, width: int, scene_id: int | None = None, image_id: int | None = None
) -> Detections:
    """Decoded records (``read_detection_ism_json``) of one image -> Detections.

    Score parts the file does not hold (semantic, appearance, geometric, visible_ratio) are NaN,
    best_template is -1, proposal_index is the record's position in the file.
    """
    idx = [
        i
        for i, r in enumerate(records)
        if (scene_id is None or int(r["scene_id"]) == scene_id) and (image_id is None or int(r["image_id"]) == image_id)
    ]
    if not idx:
        return Detections.empty(height, width)
    sel = [records[i] for i in idx]
    masks = np.stack([r["mask"] if "mask" in r else rle_to_mask(r["segmentation"]) for r in sel])
    if masks.shape[1:] != (height, width):
        raise InputError(f"detections are {masks.shape[2]}x{masks.shape[1]} but the image is {width}x{height}")
    nan = np.full(len(sel), np.nan, np.float32)
    boxes = np.stack([r["box"] if "box" in r else _xywh_to_xyxy(r["bbox"]) for r in sel]).astype(np.float32)
    return Detections(
        object_ids=np.array([int(r["category_id"]) for r in sel], np.int64),
        masks=masks,
        boxes=boxes,
        scores=np.array([float(r["score"]) for r in sel], np.float32),
        semantic=nan,
        appearance=nan.copy(),
        geometric=nan.copy(),
        visible_ratio=nan.copy(),
        best_template=np.full(len(sel), -1, np.int64),
        proposal_index=np.array(idx, np.int64),
    )


def _xywh_to_xyxy(b) -> np.ndarray:
    """BOP/COCO [x, y, w, h] -> (4,) float32 xyxy (sums in float64, then rounded once)."""
    x, y, w, h = (float(v) for v in b)
    return np.array([x, y, x + w, y + h], np.float32)
