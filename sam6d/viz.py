"""Overlays people would rather look at than read: detections and poses drawn on the image."""

from __future__ import annotations

import numpy as np

from .types import Detections, ObjectTemplates, PoseEstimates


def _palette(n: int) -> np.ndarray:
    """n distinct RGB colours (golden-angle hues)."""
    import cv2

    hues = (np.arange(max(n, 1)) * 137.508) % 180
    hsv = np.stack([hues, np.full_like(hues, 200), np.full_like(hues, 255)], -1).astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]


def _label(img: np.ndarray, text: str, xy: tuple[int, int], color) -> None:
    import cv2

    x, y = max(int(xy[0]), 0), max(int(xy[1]), 12)
    (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.42, 1)
    cv2.rectangle(img, (x, y - h - 4), (x + w + 4, y + 2), tuple(int(c) for c in color), -1)
    cv2.putText(img, text, (x + 2, y - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)


def draw_detections(rgb: np.ndarray, det: Detections, labels: dict[int, str] | None = None) -> np.ndarray:
    """Every detection's mask (alpha 0.45), contour and "label score" tag, right of the original image."""
    import cv2

    out = (0.6 * cv2.cvtColor(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)).astype(np.float32)
    colors = _palette(len(det))
    order = np.argsort(det.scores)  # best drawn last, on top
    for i in order:
        m = det.masks[i]
        out[m] = 0.55 * out[m] + 0.45 * colors[i]
    out = out.clip(0, 255).astype(np.uint8)
    for i in order:
        cnts, _ = cv2.findContours(det.masks[i].astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, cnts, -1, (255, 255, 255), 1)
        name = (labels or {}).get(int(det.object_ids[i]), f"obj{int(det.object_ids[i])}")
        x1, y1 = det.boxes[i][:2]
        _label(out, f"{name} {det.scores[i]:.2f}", (x1, y1), colors[i])
    return np.concatenate([rgb, out], axis=1)


def draw_poses(
    rgb: np.ndarray, poses: PoseEstimates, templates: dict[int, ObjectTemplates], K: np.ndarray, threshold: float = 0.0
) -> np.ndarray:
    """Projected 3D bounding boxes, axes and model points of every pose scoring >= threshold."""
    import cv2

    out = rgb.copy()
    colors = _palette(len(poses))
    edges = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    for i in np.argsort(poses.scores):
        if poses.scores[i] < threshold:
            continue
        obj = templates[int(poses.object_ids[i])].object
        R, t = poses.R[i].astype(np.float64), poses.t[i].astype(np.float64)

        def proj(p, R=R, t=t):
            q = (p @ R.T + t) @ K.T
            return (q[:, :2] / np.maximum(q[:, 2:3], 1e-9)).round().astype(int)

        col = tuple(int(c) for c in colors[i])
        for u, v in proj(obj.points[::4]):
            if 0 <= v < out.shape[0] and 0 <= u < out.shape[1]:
                out[v, u] = col
        lo, hi = obj.vertices.min(0), obj.vertices.max(0)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        c2 = proj(corners)
        for a, b in edges:
            cv2.line(out, tuple(map(int, c2[a])), tuple(map(int, c2[b])), col, 2, cv2.LINE_AA)
        L = 0.5 * obj.diameter
        axes = proj(np.array([obj.center, obj.center + [L, 0, 0], obj.center + [0, L, 0], obj.center + [0, 0, L]]))
        for k, ac in enumerate([(255, 0, 0), (0, 255, 0), (0, 0, 255)]):
            cv2.line(out, tuple(map(int, axes[0])), tuple(map(int, axes[k + 1])), ac, 2, cv2.LINE_AA)
        _label(out, f"{obj.label} {poses.scores[i]:.2f}", tuple(c2.min(0)), col)
    return np.concatenate([rgb, out], axis=1)
