"""Scores and the human-readable report of a BOP results set: BOP19 AR (VSD, MSSD, MSPD), COCO
mask and box mAP, ``scores.json``, ``report.md`` (per object and overall) and the recall curves as
PNGs (drawn with OpenCV)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..io.bop_dataset import BopDataset

__all__ = ["score_and_report"]


def _coco(ds: BopDataset, det_path: Path | None) -> dict:
    if det_path is None:
        return {}
    import warnings

    from ..io.bop import read_coco_detections
    from .coco_map import score_coco

    dets = read_coco_detections(det_path)
    out = {}
    for ann in ("segm", "bbox"):
        try:
            out[ann] = score_coco(ds, dets, ann)
        except InputError as e:  # e.g. no mask_visib/ for segm: report it, score the boxes
            warnings.warn(f"{ann} mAP skipped: {e}", stacklevel=2)
            out[ann] = {"error": str(e)}
    return out


def _fmt(v) -> str:
    return "-" if v is None else f"{float(v):.3f}"


def _report_md(ds: BopDataset, scores: dict, csv: Path) -> str:
    bop, coco = scores.get("bop19", {}), scores.get("coco", {})
    seg = coco.get("segm", {})
    lines = [
        f"# {csv.stem}",
        "",
        f"Dataset `{ds.root}` split `{ds.split_dir.name}`, results `{csv.name}`.",
        "",
        "| object | AR_VSD | AR_MSSD | AR_MSPD | AR | mAP (segm) |",
        "|---|---|---|---|---|---|",
    ]
    for obj, po in sorted((bop.get("per_object") or {}).items(), key=lambda kv: int(kv[0])):
        ars = [po.get(f"recall_{m}") for m in ("vsd", "mssd", "mspd")]
        have = [a for a in ars if a is not None]
        ar = float(np.mean(have)) if have else None
        lines.append(f"| {obj} | " + " | ".join(_fmt(a) for a in ars) + f" | {_fmt(ar)} | - |")  # mAP: all only
    lines.append(
        f"| **all** | {_fmt(bop.get('bop19_average_recall_vsd'))} | "
        f"{_fmt(bop.get('bop19_average_recall_mssd'))} | {_fmt(bop.get('bop19_average_recall_mspd'))} | "
        f"{_fmt(bop.get('bop19_average_recall'))} | {_fmt(seg.get('mAP'))} |"
    )
    lines += ["", f"Mean time per image: {_fmt(bop.get('bop19_average_time_per_image'))} s."]
    if coco.get("bbox"):
        b = coco["bbox"]
        lines.append(f"Box mAP@[.5:.95] {_fmt(b.get('mAP'))}, AP50 {_fmt(b.get('AP50'))}, AP75 {_fmt(b.get('AP75'))}.")
    return "\n".join(lines) + "\n"


def _plot_curve(path: Path, title: str, thresholds, recall, xlabel: str) -> Path:
    """Recall (T,) in 0..1 (y) against thresholds (T,) (x) as a PNG drawn with OpenCV (no matplotlib needed)."""
    import cv2

    from ..io.atomic import atomic_save_png

    x = np.asarray(thresholds, np.float64).ravel()
    y = np.asarray(recall, np.float64).ravel()[: len(x)]
    W, H, m = 480, 360, 50
    img = np.full((H, W, 3), 255, np.uint8)
    x0, x1 = (float(x.min()), float(x.max())) if len(x) else (0.0, 1.0)
    x1 = x1 if x1 > x0 else x0 + 1.0
    px = lambda v: int(round(m + (v - x0) / (x1 - x0) * (W - 2 * m)))  # noqa: E731
    py = lambda v: int(round(H - m - v * (H - 2 * m)))  # noqa: E731
    for g in np.linspace(0, 1, 6):
        cv2.line(img, (m, py(g)), (W - m, py(g)), (225, 225, 225), 1)
        cv2.putText(img, f"{g:.1f}", (8, py(g) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (m, m), (W - m, H - m), (0, 0, 0), 1)
    for v in (x0, (x0 + x1) / 2, x1):
        cv2.putText(img, f"{v:.3g}", (px(v) - 12, H - m + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    pts = np.array([(px(a), py(b)) for a, b in zip(x, y)], np.int32)
    if len(pts) > 1:
        cv2.polylines(img, [pts], False, (200, 60, 20), 2, cv2.LINE_AA)
    for p in pts:
        cv2.circle(img, tuple(int(c) for c in p), 3, (200, 60, 20), -1, cv2.LINE_AA)
    cv2.putText(img, title, (m, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, xlabel, (W // 2 - 60, H - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return atomic_save_png(path, img[:, :, ::-1].copy())  # drawn in BGR, the writer takes RGB


_XLABEL = {"vsd": "theta (VSD correctness)", "mssd": "threshold (x diameter)", "mspd": "threshold (px)"}


def score_and_report(
    dataset: BopDataset | str | Path,
    csv: str | Path,
    detections: str | Path | None = None,
    out_dir: str | Path | None = None,
    metrics: tuple[str, ...] = ("vsd", "mssd", "mspd"),
    progress: bool = True,
    vsd_convention: str | None = None,
) -> dict:
    """Score a BOP19 CSV (and COCO detections) -> OUT/scores.json, OUT/report.md, OUT/recall_<metric>.png.
    ``vsd_convention``: see `score_bop19` (default: the BOP toolkit's, recorded in scores.json)."""
    from ..io.atomic import atomic_write_json, atomic_write_text
    from ..io.bop import read_bop_results_csv
    from .bop_scoring import score_bop19

    ds = dataset if isinstance(dataset, BopDataset) else BopDataset(dataset)
    csv = Path(csv)
    out = Path(out_dir) if out_dir is not None else csv.parent
    from .result_check import check_result_rows

    rows = read_bop_results_csv(csv)
    check_result_rows(rows, ds.models, ds.target_images(), where=f"'{csv}'")
    t0 = time.perf_counter()
    bop = score_bop19(ds, rows, metrics=tuple(metrics), progress=progress, vsd_convention=vsd_convention)
    scores = {
        "bop19": bop,
        "coco": _coco(ds, Path(detections) if detections else None),
        "scoring_seconds": time.perf_counter() - t0,
    }
    paths: dict[str, Any] = {
        "scores": atomic_write_json(out / "scores.json", scores, indent=1),
        "report": atomic_write_text(out / "report.md", _report_md(ds, scores, csv)),
        "plots": [],
    }
    for m, c in (bop.get("curves") or {}).items():
        if c and "thresholds" in c and "recall" in c:
            paths["plots"].append(
                _plot_curve(
                    out / f"recall_{m}.png",
                    f"{m.upper()} recall vs threshold",
                    c["thresholds"],
                    c["recall"],
                    _XLABEL.get(m, "threshold"),
                )
            )
    paths["summary"] = scores
    return paths
