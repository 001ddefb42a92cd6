"""BOP19 average recall of 6D pose results (VSD, MSSD, MSPD), written from the BOP definitions.

Per image and target object with ``inst_count`` n: the n best-scored estimates of that object are
compared with every GT instance of the object; GT with visib_fract < 0.1 may absorb an estimate
but are not counted. For each threshold, estimates are taken in decreasing score order and each
is matched to the unmatched GT with the smallest error below the threshold (each GT at most once;
an estimate is correct when its error < threshold). Recall = matched counted GT / counted GT over
the whole dataset; AR_metric = mean recall over thresholds (and over tau for VSD); AR = mean of the
ARs of the metrics scored. Estimates of images or objects that are not targets are ignored.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable

import numpy as np

from ..errors import InputError
from ..io.bop_dataset import VISIB_MIN
from .pose_errors import SymmetricPoints, mspd_matrix, mssd_matrix
from .symmetry import symmetry_transforms
from .vsd import VSD_DELTA, VSD_TAUS, image_distance, pixel_offset, render_distance, vsd_from_renders

__all__ = [
    "score_bop19",
    "score_image",
    "greedy_match",
    "MSSD_THRESHOLDS",
    "MSPD_THRESHOLDS",
    "VSD_THETAS",
    "ALL_METRICS",
]

MSSD_THRESHOLDS = np.round(np.arange(0.05, 0.501, 0.05), 2)  # x object diameter
MSPD_THRESHOLDS = np.arange(5.0, 50.01, 5.0)  # px at a 640-pixel-wide image
VSD_THETAS = np.round(np.arange(0.05, 0.501, 0.05), 2)  # correctness thresholds on e_VSD
ALL_METRICS = ("vsd", "mssd", "mspd")
_THRESHOLDS = {"mssd": MSSD_THRESHOLDS, "mspd": MSPD_THRESHOLDS, "vsd": VSD_THETAS}


def _curve_shape(metric: str) -> tuple[int, ...]:
    """Shape of a metric's counts: (thresholds,), or (taus, thetas) for VSD."""
    return (len(VSD_TAUS), len(VSD_THETAS)) if metric == "vsd" else (len(_THRESHOLDS[metric]),)


def greedy_match(errors: np.ndarray, threshold: float, counted: np.ndarray) -> int:
    """Number of counted GT matched. errors (E, G), rows in decreasing estimate score order."""
    matched = np.zeros(errors.shape[1], bool)
    for row in errors:
        cand = (row < threshold) & ~matched
        if cand.any():
            matched[np.argmin(np.where(cand, row, np.inf))] = True
    return int((matched & counted).sum())


class _ObjectCache:
    """Per-object diameter, symmetric eval points and render model, built on first use."""

    def __init__(self, dataset, max_sym_disc_step: float) -> None:
        self.dataset, self.step = dataset, max_sym_disc_step
        self._sp: dict[int, SymmetricPoints] = {}

    def info(self, obj_id: int):
        if obj_id not in self.dataset.models:
            raise InputError(f"object {obj_id} has targets but no models_info entry; fix models_info.json")
        return self.dataset.models[obj_id]

    def points(self, obj_id: int) -> SymmetricPoints:
        if obj_id not in self._sp:
            info = self.info(obj_id)
            model = self.dataset.object_model(obj_id, eval=getattr(info, "eval_path", None) is not None)
            self._sp[obj_id] = SymmetricPoints(model.vertices, symmetry_transforms(info, self.step))
        return self._sp[obj_id]

    def render_model(self, obj_id: int):
        return self.dataset.object_model(obj_id)


def score_image(
    dataset,
    scene_id: int,
    im_id: int,
    targets: dict[int, int],
    ests: dict[int, list[dict]],
    metrics: Iterable[str],
    renderer=None,
    cache: _ObjectCache | None = None,
    vsd_delta: float = VSD_DELTA,
    vsd_offset: float = 0.0,
) -> dict[int, dict]:
    """Counts of one image: {obj_id: {"n_gt": int, "mssd": (10,), "mspd": (10,), "vsd": (10 tau, 10 theta)}}.

    VSD renders every estimate and GT pose once (in its own region) and the test distance once."""
    cache = cache or _ObjectCache(dataset, 0.01)
    img = dataset.image(scene_id, im_id)
    depth = img.depth() if "vsd" in metrics else None
    dist_test = None
    out = {}
    for obj_id, n_top in sorted(targets.items()):
        gts = [g for g in img.gt if g.obj_id == obj_id]
        counted = np.array([g.visib_fract is None or g.visib_fract >= VISIB_MIN for g in gts], bool)
        rows = sorted(ests.get(obj_id, []), key=lambda r: -float(r["score"]))[: max(int(n_top), 0)]
        rec: dict = {"n_gt": int(counted.sum())}
        if not gts or not rows:
            rec.update({m: np.zeros(_curve_shape(m), int) for m in metrics})
            out[obj_id] = rec
            continue
        R_e = np.stack([np.asarray(r["R"], np.float64).reshape(3, 3) for r in rows])
        t_e = np.stack([np.asarray(r["t"], np.float64).reshape(3) for r in rows])
        R_g = np.stack([g.R for g in gts]).astype(np.float64)
        t_g = np.stack([g.t for g in gts]).astype(np.float64)
        diameter = float(cache.info(obj_id).diameter)
        if "mssd" in metrics:
            err = mssd_matrix(R_e, t_e, R_g, t_g, cache.points(obj_id))
            rec["mssd"] = np.array([greedy_match(err, th * diameter, counted) for th in MSSD_THRESHOLDS])
        if "mspd" in metrics:
            err = mspd_matrix(R_e, t_e, R_g, t_g, cache.points(obj_id), img.K) * (640.0 / img.width)
            rec["mspd"] = np.array([greedy_match(err, th, counted) for th in MSPD_THRESHOLDS])
        if "vsd" in metrics:
            if dist_test is None:
                assert depth is not None  # read above whenever "vsd" is asked for
                dist_test = image_distance(depth, img.K)
                if renderer is None:
                    from ..render import make_renderer

                    renderer = make_renderer("auto")
            err = _vsd_matrix(
                dist_test,
                img.K,
                cache.render_model(obj_id),
                R_e,
                t_e,
                R_g,
                t_g,
                diameter,
                vsd_delta,
                renderer,
                vsd_offset,
            )
            rec["vsd"] = np.array(
                [[greedy_match(err[:, :, k], th, counted) for th in VSD_THETAS] for k in range(len(VSD_TAUS))]
            )
        out[obj_id] = rec
    return out


def _vsd_matrix(
    dist_test: np.ndarray, K, model, R_e, t_e, R_g, t_g, diameter: float, delta: float, renderer, offset: float = 0.0
) -> np.ndarray:
    """(E, G, tau) VSD errors; each pose rendered once, dist_test (H, W) m of the whole image."""
    if not diameter > 0:
        raise InputError(f"diameter must be > 0 metres, got {diameter}")
    K = np.asarray(K, np.float64)
    H, W = dist_test.shape
    est = [render_distance(model, R, t, K, W, H, renderer, offset) for R, t in zip(R_e, t_e)]
    gt = [render_distance(model, R, t, K, W, H, renderer, offset) for R, t in zip(R_g, t_g)]
    return np.stack([np.stack([vsd_from_renders(dist_test, e, g, diameter, VSD_TAUS, delta) for g in gt]) for e in est])


def _check_metrics(metrics) -> tuple[str, ...]:
    ms = tuple(dict.fromkeys(str(m).lower() for m in metrics))
    bad = [m for m in ms if m not in ALL_METRICS]
    if bad or not ms:
        raise InputError(f"unknown metrics {bad or '(none)'}; choose from {list(ALL_METRICS)}")
    return tuple(m for m in ALL_METRICS if m in ms)


def _image_times(results: list[dict], images: set[tuple[int, int]]) -> float:
    """Mean whole-image time over the target images that have results; -1 if any is unknown."""
    per: dict[tuple[int, int], float] = {}
    for r in results:
        key = (int(r["scene_id"]), int(r["im_id"]))
        if key not in images:
            continue
        t = float(r.get("time", -1.0))
        if key in per and abs(per[key] - t) > 1e-9:
            raise InputError(
                f"scene {key[0]} image {key[1]} has rows with times {per[key]} and {t}; BOP needs "
                "one time (whole-image seconds) on every row of an image"
            )
        per[key] = t
    if not per:
        return -1.0
    vals = np.array(list(per.values()))
    return -1.0 if (vals < 0).any() else float(vals.mean())


def score_bop19(
    dataset,
    results: list[dict],
    *,
    metrics=ALL_METRICS,
    renderer=None,
    progress: bool = True,
    vsd_delta: float = VSD_DELTA,
    max_sym_disc_step: float = 0.01,
    vsd_convention: str | None = None,
) -> dict:
    """BOP19 scores of ``results`` (rows as ``read_bop_results_csv`` returns: R (3,3), t (3,) m) on ``dataset``.

    ``vsd_convention`` is where VSD's model renders fall (`vsd.PIXEL_CONVENTIONS`); the default is
    "bop-toolkit" for a BopDataset, so AR_VSD matches the published numbers, else "opencv". The
    one used is recorded as ``vsd_pixel_convention``.

    Returns bop19_average_recall (mean of the scored metrics, listed under "metrics"),
    bop19_average_recall_<m>, bop19_average_time_per_image, per_object recalls and recall curves.
    """
    metrics = _check_metrics(metrics)
    if vsd_convention is None:
        from ..io.bop_dataset import BopDataset

        vsd_convention = "bop-toolkit" if isinstance(dataset, BopDataset) else "opencv"
    vsd_offset = pixel_offset(vsd_convention)
    if "vsd" in metrics and renderer is None:
        from ..render import make_renderer

        renderer = make_renderer("auto")
    by_image: dict[tuple[int, int], dict[int, int]] = defaultdict(dict)
    for t in dataset.targets():
        by_image[(t.scene_id, t.im_id)][t.obj_id] = by_image[(t.scene_id, t.im_id)].get(t.obj_id, 0) + t.inst_count
    ests: dict[tuple[int, int], dict[int, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for i, r in enumerate(results):
        try:
            ests[(int(r["scene_id"]), int(r["im_id"]))][int(r["obj_id"])].append(r)
        except KeyError as e:
            raise InputError(f"result row {i} lacks {e}; rows need scene_id, im_id, obj_id, score, R, t") from e
    cache = _ObjectCache(dataset, max_sym_disc_step)
    totals: dict[int, dict] = {}
    from tqdm import tqdm

    for key in tqdm(sorted(by_image), desc="BOP19 scoring", unit="img", disable=not progress):
        counts = score_image(
            dataset, key[0], key[1], by_image[key], ests.get(key, {}), metrics, renderer, cache, vsd_delta, vsd_offset
        )
        for obj_id, rec in counts.items():
            if obj_id not in totals:
                totals[obj_id] = {k: np.zeros_like(v) if k != "n_gt" else 0 for k, v in rec.items()}
            for k, v in rec.items():
                totals[obj_id][k] = totals[obj_id][k] + v
    out = _summarise(totals, metrics, _image_times(results, set(by_image)), len(by_image))
    if "vsd" in metrics:
        out["vsd_pixel_convention"] = vsd_convention
    return out


def _summarise(totals: dict[int, dict], metrics: tuple[str, ...], avg_time: float, n_images: int) -> dict:
    n_gt = sum(t["n_gt"] for t in totals.values())
    out: dict = {"metrics": list(metrics), "n_images": n_images, "n_targets": int(n_gt)}
    curves, ars = {}, []
    for m in metrics:
        empty = np.zeros(_curve_shape(m))
        correct = sum(t[m] for t in totals.values()) if totals else empty
        recall = np.asarray(correct, np.float64) / max(n_gt, 1)
        ar = float(recall.mean())
        ars.append(ar)
        out[f"bop19_average_recall_{m}"] = ar
        if m == "vsd":
            curves[m] = {
                "thresholds": _THRESHOLDS[m].tolist(),
                "recall": recall.mean(0).tolist(),
                "taus": VSD_TAUS.tolist(),
                "recall_grid": recall.tolist(),
            }
        else:
            curves[m] = {
                "thresholds": _THRESHOLDS[m].tolist(),
                "recall": recall.tolist(),
                "unit": "x diameter" if m == "mssd" else "px (640-wide image)",
            }
    out["bop19_average_recall"] = float(np.mean(ars))
    out["bop19_average_time_per_image"] = avg_time
    out["per_object"] = {
        int(o): {
            "n_targets": int(t["n_gt"]),
            **{f"recall_{m}": float(np.mean(t[m]) / t["n_gt"]) if t["n_gt"] else 0.0 for m in metrics},
        }
        for o, t in sorted(totals.items())
    }
    out["curves"] = curves
    return out
