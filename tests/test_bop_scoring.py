"""Known-answer tests of BOP19 matching / average recall and of COCO mAP."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest
from test_bop_metrics import box_model, rz

from sam6d.errors import InputError
from sam6d.eval.bop_scoring import greedy_match, score_bop19
from sam6d.eval.coco_map import score_coco
from sam6d.geometry.transforms import rotation_about_axis
from sam6d.io.bop_dataset import BopModelInfo, BopTarget
from sam6d.io.rle import mask_to_compressed_rle
from sam6d.types import GroundTruth

K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])


@dataclass
class FakeImage:
    scene_id: int
    im_id: int
    K: np.ndarray
    width: int
    height: int
    gt: list
    depth_map: np.ndarray | None = None
    masks: dict = field(default_factory=dict)

    def depth(self) -> np.ndarray:
        return self.depth_map

    def mask_visib(self, gt_index: int):
        return self.masks.get(gt_index)


class FakeDataset:
    """In-memory stand-in with the BopDataset interface (targets from gt with visib_fract >= 0.1)."""

    def __init__(self, objects: dict, images: list[FakeImage], syms: dict | None = None) -> None:
        self._objects = objects
        self.models = {
            o: BopModelInfo(o, m.diameter, path=None, symmetries_discrete=(syms or {}).get(o, []))
            for o, m in objects.items()
        }
        self._images = {(i.scene_id, i.im_id): i for i in images}

    def object_model(self, obj_id: int, eval: bool = False):
        return self._objects[obj_id]

    def image(self, scene_id: int, im_id: int) -> FakeImage:
        return self._images[(scene_id, im_id)]

    def targets(self) -> list[BopTarget]:
        out = []
        for (s, i), img in sorted(self._images.items()):
            ids = sorted({g.obj_id for g in img.gt})
            for o in ids:
                n = sum(g.obj_id == o and (g.visib_fract is None or g.visib_fract >= 0.1) for g in img.gt)
                if n:
                    out.append(BopTarget(s, i, o, n))
        return out

    def target_images(self):
        return sorted({(t.scene_id, t.im_id) for t in self.targets()})


def flip_sym() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rz(180)
    return T


def make_dataset(width: int = 160) -> FakeDataset:
    """Image (0,0): obj1 x1, obj2 x2 + one obj2 only 5 % visible; image (0,1): obj1 x1. 4 targets."""
    objs = {1: box_model((0.10, 0.06, 0.02), 1), 2: box_model((0.05, 0.04, 0.03), 2)}
    R = rotation_about_axis([1, 0, 0], 0.3)
    g0 = [
        GroundTruth(1, R, np.array([-0.08, 0.0, 0.6]), 0, 0.9),
        GroundTruth(2, rz(40), np.array([0.05, 0.03, 0.55]), 1, 0.8),
        GroundTruth(2, rz(-30), np.array([0.09, -0.04, 0.65]), 2, 0.5),
        GroundTruth(2, rz(10), np.array([0.0, -0.06, 0.7]), 3, 0.05),
    ]
    g1 = [GroundTruth(1, rz(75), np.array([0.0, 0.0, 0.5]), 0, 1.0)]
    imgs = [FakeImage(0, 0, K, width, 120, g0), FakeImage(0, 1, K, width, 120, g1)]
    return FakeDataset(objs, imgs, syms={1: [flip_sym()]})


def gt_rows(ds: FakeDataset, time: float = 0.5) -> list[dict]:
    rows = []
    for (s, i), img in sorted(ds._images.items()):
        for g in img.gt:
            if g.visib_fract >= 0.1:
                rows.append(
                    {
                        "scene_id": s,
                        "im_id": i,
                        "obj_id": g.obj_id,
                        "score": 0.9,
                        "R": g.R.copy(),
                        "t": g.t.copy(),
                        "time": time + i,
                    }
                )
    return rows


def test_greedy_match_each_gt_once_and_strict_threshold():
    err = np.array([[0.1, 0.5], [0.1, 0.2], [0.3, 0.1]])
    counted = np.array([True, True])
    assert greedy_match(err, 0.15, counted) == 2  # est0 -> gt0, est1 has no free gt, est2 -> gt1
    assert greedy_match(err, 0.1, counted) == 0  # error < threshold, strictly
    assert greedy_match(err, 0.15, np.array([True, False])) == 1


def test_ground_truth_scores_one_and_time():
    ds = make_dataset()
    s = score_bop19(ds, gt_rows(ds), metrics=("mssd", "mspd"), progress=False)
    assert s["n_targets"] == 4 and s["metrics"] == ["mssd", "mspd"]
    assert s["bop19_average_recall"] == 1.0
    assert s["bop19_average_recall_mssd"] == 1.0 and s["bop19_average_recall_mspd"] == 1.0
    assert "bop19_average_recall_vsd" not in s
    assert s["bop19_average_time_per_image"] == pytest.approx(1.0)  # images took 0.5 s and 1.5 s
    assert s["per_object"][2]["n_targets"] == 2 and s["per_object"][1]["recall_mssd"] == 1.0
    assert s["curves"]["mssd"]["recall"] == [1.0] * 10


def test_translation_offset_recall_steps_at_threshold():
    ds = make_dataset()
    for frac, expected in ((0.15 * (1 - 1e-4), 0.8), (0.15 * (1 + 1e-4), 0.7)):
        rows = gt_rows(ds)
        for r in rows:
            r["t"] = r["t"] + [0.0, 0.0, frac * ds.models[r["obj_id"]].diameter]
        s = score_bop19(ds, rows, metrics=("mssd",), progress=False)
        # MSSD = frac x diameter: correct at thresholds 0.15.. (8 of 10) or 0.2.. (7 of 10)
        assert s["bop19_average_recall_mssd"] == pytest.approx(expected), frac
        assert s["bop19_average_recall"] == s["bop19_average_recall_mssd"]


def test_mspd_is_rescaled_by_image_width():
    for width, expected in ((640, 1.0), (320, 0.9)):
        ds = make_dataset(width)
        rows = gt_rows(ds)
        for r in rows:  # shift along x so that the nearest vertex moves by 4 px
            z_min = (ds.object_model(r["obj_id"]).vertices @ r["R"].T + r["t"])[:, 2].min()
            r["t"] = r["t"] + [4.0 * z_min / 200.0, 0, 0]
        s = score_bop19(ds, rows, metrics=("mspd",), progress=False)
        # 4 px at 640 wide is correct at every threshold; at 320 wide it counts as 8 px (misses 5 px)
        assert s["bop19_average_recall_mspd"] == pytest.approx(expected), width


def test_symmetric_pose_missing_and_duplicates():
    ds = make_dataset()
    rows = gt_rows(ds)
    rows[0]["R"] = rows[0]["R"] @ rz(180)  # obj1 flipped by its symmetry: still correct
    s = score_bop19(ds, rows, metrics=("mssd", "mspd"), progress=False)
    assert s["bop19_average_recall"] == 1.0
    # one of four estimates missing -> recall 0.75 everywhere
    s = score_bop19(ds, rows[:2] + rows[3:], metrics=("mssd", "mspd"), progress=False)
    assert s["bop19_average_recall"] == pytest.approx(0.75)
    assert s["per_object"][2]["recall_mssd"] == pytest.approx(0.5)
    # two copies of the first obj2 instance take both top-2 slots: it matches once, the other is missed
    dup = [dict(rows[1], score=0.95), dict(rows[1], score=0.99), dict(rows[2], score=0.1)]
    s = score_bop19(ds, [rows[0], rows[3]] + dup, metrics=("mssd",), progress=False)
    assert s["bop19_average_recall"] == pytest.approx(0.75)
    # an estimate of the 5 %-visible instance counts for nothing, and it is not a target
    g_hidden = ds.image(0, 0).gt[3]
    extra = dict(rows[1], R=g_hidden.R, t=g_hidden.t, score=0.999)
    s = score_bop19(ds, rows + [extra], metrics=("mssd",), progress=False)
    assert s["n_targets"] == 4 and s["bop19_average_recall"] == pytest.approx(0.75)
    # estimates of non-target objects / images are ignored
    s = score_bop19(
        ds,
        rows + [dict(rows[0], obj_id=2, im_id=1, time=1.5), dict(rows[0], im_id=7)],
        metrics=("mssd",),
        progress=False,
    )
    assert s["bop19_average_recall"] == 1.0
    with pytest.raises(InputError):
        score_bop19(ds, rows, metrics=("add",), progress=False)
    with pytest.raises(InputError, match="one time"):
        score_bop19(ds, rows + [dict(rows[0], time=9.0)], metrics=("mssd",), progress=False)
    assert score_bop19(ds, [], metrics=("mssd",), progress=False)["bop19_average_recall"] == 0.0


def _scene_depth(renderer, ds, img):
    models = [ds.object_model(g.obj_id) for g in img.gt]
    out = renderer.render(
        models,
        np.stack([g.R for g in img.gt])[None],
        np.stack([g.t for g in img.gt])[None],
        img.K,
        img.width,
        img.height,
    )
    return out.depth[0], out.instance[0]


def test_vsd_scoring_gt_is_one_and_far_shift_is_zero():
    from sam6d.render import make_renderer

    r = make_renderer("auto")
    ds = make_dataset()
    for img in ds._images.values():
        img.depth_map = _scene_depth(r, ds, img)[0]
    s = score_bop19(ds, gt_rows(ds), renderer=r, progress=False)
    assert s["metrics"] == ["vsd", "mssd", "mspd"]
    assert s["bop19_average_recall_vsd"] == 1.0 and s["bop19_average_recall"] == 1.0
    assert np.array(s["curves"]["vsd"]["recall_grid"]).shape == (10, 10)
    rows = gt_rows(ds)
    for row in rows:
        row["t"] = row["t"] + [0, 0, 0.6 * ds.models[row["obj_id"]].diameter]
    s = score_bop19(ds, rows, metrics=("vsd",), renderer=r, progress=False)
    assert s["bop19_average_recall_vsd"] == 0.0


def test_coco_map_of_gt_masks_is_one():
    from sam6d.render import make_renderer

    r = make_renderer("auto")
    ds = make_dataset()
    dets = []
    for (s, i), img in ds._images.items():
        _, inst = _scene_depth(r, ds, img)
        for k, g in enumerate(img.gt):
            m = inst == k
            img.masks[k] = m
            ys, xs = np.nonzero(m)
            g.bbox_visib = [int(xs.min()), int(ys.min()), int(np.ptp(xs) + 1), int(np.ptp(ys) + 1)]
            if g.visib_fract >= 0.1:
                dets.append(
                    {
                        "scene_id": s,
                        "image_id": i,
                        "category_id": g.obj_id,
                        "score": 0.9,
                        "bbox": [float(v) for v in g.bbox_visib],
                        "segmentation": mask_to_compressed_rle(m),
                    }
                )
    for ann in ("segm", "bbox"):
        res = score_coco(ds, dets, ann)
        assert res["mAP"] == pytest.approx(1.0) and res["AP50"] == pytest.approx(1.0), ann
        assert res["AP75"] == pytest.approx(1.0)
    # missing one of the two obj2 detections: precision 1 up to recall 0.5 -> AP = 51/101 for obj2
    res = score_coco(ds, [d for d in dets if not (d["category_id"] == 2 and d is dets[1])], "segm")
    assert res["mAP"] == pytest.approx((1.0 + 51 / 101) / 2, abs=1e-6)
    assert score_coco(ds, [], "bbox")["mAP"] == 0.0


def test_real_bop_folder_ground_truth(tmp_path):
    from sam6d.data.demo_scene import DemoSceneConfig, make_demo_images, write_bop_scene
    from sam6d.io.bop_dataset import BopDataset

    cfg = DemoSceneConfig(n_images=2, width=200, height=150, fx=180.0, fy=180.0, seed=3)
    objects, images = make_demo_images(cfg)
    write_bop_scene(tmp_path / "tiny", objects, images)
    ds = BopDataset(tmp_path / "tiny", "test")
    rows = []
    for i, img in enumerate(images):
        for g in img.gt:
            rows.append({"scene_id": 0, "im_id": i, "obj_id": g.obj_id, "score": 1.0, "R": g.R, "t": g.t, "time": 0.25})
    from sam6d.io.bop import read_bop_results_csv, write_bop_results_csv

    rows = read_bop_results_csv(write_bop_results_csv(tmp_path / "sam6d_tiny-test.csv", rows))  # mm round trip
    s = score_bop19(ds, rows, progress=False)
    assert s["n_targets"] == sum(t.inst_count for t in ds.targets()) > 0
    assert s["bop19_average_recall"] == pytest.approx(1.0)
    assert s["bop19_average_time_per_image"] == pytest.approx(0.25)
    # drop every second estimate: recall falls by exactly the targets whose estimate is gone
    visib = [g.visib_fract >= 0.1 for img in images for g in img.gt]
    s2 = score_bop19(ds, rows[::2], metrics=("mssd", "mspd"), progress=False)
    assert s2["bop19_average_recall"] == pytest.approx(sum(visib[::2]) / sum(visib))
    # box mAP of the visible GT boxes (scene_gt_info bbox_visib) as detections
    dets = [
        {"scene_id": 0, "image_id": i, "category_id": g.obj_id, "score": 1.0, "bbox": [float(v) for v in g.bbox_visib]}
        for i, img in enumerate(images)
        for g in img.gt
        if g.visib_fract >= 0.1
    ]
    res = score_coco(ds, dets, "bbox")
    assert res["mAP"] == pytest.approx(1.0) and res["n_images"] == 2 and res["gt"] == "modal (bbox_visib)"


@pytest.mark.parametrize("backend", ["auto", "torch"])
def test_vsd_renders_each_pose_once_and_matches_pairwise_vsd_error(backend):
    from sam6d.eval.bop_scoring import VSD_THETAS, _ObjectCache, _vsd_matrix, score_image
    from sam6d.eval.vsd import VSD_TAUS, image_distance, vsd_error
    from sam6d.render import make_renderer

    r = make_renderer(backend)
    ds = make_dataset()
    img = ds.image(0, 0)
    img.depth_map = _scene_depth(r, ds, img)[0]
    gts = [g for g in img.gt if g.obj_id == 2]
    rng = np.random.default_rng(1)
    rows = [
        {"score": 0.9 - 0.1 * k, "R": g.R @ rz(a), "t": g.t + d}
        for k, (g, a, d) in enumerate(
            [
                (gts[0], 0, [0, 0, 0]),
                (gts[1], 8, [0.004, 0, 0.003]),
                (gts[2], 25, [0.0, 0.01, -0.01]),
                (gts[0], 0, [0.2, 0, 0]),
                (gts[1], 0, [0, 0, 0.02]),
                (gts[2], rng.uniform(0, 90), [0, 0, 0]),
            ]
        )
    ]
    R_e, t_e = np.stack([x["R"] for x in rows]), np.stack([x["t"] for x in rows])
    model, diameter = ds.object_model(2), ds.models[2].diameter
    pair = np.stack(
        [
            np.stack(
                [
                    vsd_error(R_e[e], t_e[e], g.R, g.t, img.depth_map, K, model, diameter, VSD_TAUS, renderer=r)
                    for g in gts
                ]
            )
            for e in range(len(rows))
        ]
    )
    calls = []

    class Counting:
        name = r.name

        def render(self, *a, **k):
            calls.append(1)
            return r.render(*a, **k)

    once = _vsd_matrix(
        image_distance(img.depth_map, K),
        K,
        model,
        R_e,
        t_e,
        np.stack([g.R for g in gts]),
        np.stack([g.t for g in gts]),
        diameter,
        0.015,
        Counting(),
    )
    assert len(calls) == len(rows) + len(gts)  # one render per pose, not per pair
    assert pair.shape == (6, 3, len(VSD_TAUS)) and 0 < pair.mean() < 1
    assert np.array_equal(once, pair)
    counted = np.array([g.visib_fract >= 0.1 for g in gts])
    rec = score_image(ds, 0, 0, {2: len(rows)}, {2: rows}, ("vsd",), r, _ObjectCache(ds, 0.01))[2]
    expected = [[greedy_match(pair[:, :, k], th, counted) for th in VSD_THETAS] for k in range(len(VSD_TAUS))]
    assert rec["vsd"].tolist() == expected
