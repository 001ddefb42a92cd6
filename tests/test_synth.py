"""Physics-based synthetic BOP scenes: determinism, resting poses, ground-truth consistency, BOP layout."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from sam6d.data import procedural  # noqa: E402
from sam6d.data.synth import SynthConfig, build_scene, simulate_pile, synthesize  # noqa: E402
from sam6d.errors import InputError  # noqa: E402
from sam6d.types import ObjectModel  # noqa: E402

CFG = SynthConfig(n_scenes=1, images_per_scene=2, n_distractors=1, width=160, height=120, seed=0)


@pytest.fixture(scope="module")
def objects():
    return [procedural.toolbox(1), procedural.bracket(2)]


@pytest.fixture(scope="module")
def dataset(objects, renderer, tmp_path_factory):
    return synthesize(objects, tmp_path_factory.mktemp("synth") / "ds", CFG, renderer=renderer, progress=False)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _read(root: Path, name: str, scene: int = 0):
    return json.loads((root / "test" / f"{scene:06d}" / name).read_text())


def _mask(root: Path, kind: str, im: int, k: int, scene: int = 0) -> np.ndarray:
    import cv2

    return cv2.imread(str(root / "test" / f"{scene:06d}" / kind / f"{im:06d}_{k:06d}.png"), -1) > 0


def test_same_seed_same_files_other_seed_differs(objects, renderer, dataset, tmp_path):
    again = synthesize(objects, tmp_path / "again", CFG, renderer=renderer, progress=False)
    assert _files(again) == _files(dataset)
    other = synthesize(
        objects, tmp_path / "other", SynthConfig(**{**CFG.__dict__, "seed": 1}), renderer=renderer, progress=False
    )
    gt0, gt1 = _read(dataset, "scene_gt.json"), _read(other, "scene_gt.json")
    t0 = np.array([g["cam_t_m2c"] for g in gt0["0"]])
    t1 = np.array([g["cam_t_m2c"] for g in gt1["0"]])
    assert np.abs(t0 - t1).max() > 10.0  # mm


def test_split_over_scene_ids_equals_one_run(objects, renderer, tmp_path):
    cfg = SynthConfig(**{**CFG.__dict__, "n_scenes": 2, "images_per_scene": 1})
    whole = synthesize(objects, tmp_path / "whole", cfg, renderer=renderer, progress=False)
    parts = tmp_path / "parts"
    for sid in (1, 0):
        synthesize(
            objects, parts, SynthConfig(**{**cfg.__dict__, "scene_ids": (sid,)}), renderer=renderer, progress=False
        )
    assert _files(parts) == _files(whole)
    # workers writing disjoint scenes at once leave the targets out, written once after all
    from sam6d.data.bop_writer import write_targets

    late = tmp_path / "late"
    for sid in (1, 0):
        cfg_sid = SynthConfig(**{**cfg.__dict__, "scene_ids": (sid,)})
        synthesize(objects, late, cfg_sid, renderer=renderer, progress=False, targets=False)
    assert not (late / "test_targets_bop19.json").exists()
    write_targets(late)
    assert _files(late) == _files(whole)


def test_single_cube_settles_flat_on_plane():
    v = np.array([[x, y, z] for x in (-0.02, 0.02) for y in (-0.02, 0.02) for z in (-0.02, 0.02)], np.float32)
    import trimesh

    cube = ObjectModel(v, trimesh.convex.convex_hull(v).faces, n_points=64)
    R, t, steps = simulate_pile([cube], np.random.default_rng(0), CFG)
    world = cube.vertices @ R[0].T + t[0]
    assert steps < CFG.max_steps  # it settled
    assert abs(world[:, 2].min()) < 0.0005  # resting on z = 0
    assert abs(world[:, 2].max() - 0.04) < 0.001  # a face down: top at 4 cm
    assert np.isclose(np.linalg.det(R[0]), 1.0, atol=1e-6)


def test_pile_rests_on_plane_without_interpenetration(objects):
    from scipy.spatial import ConvexHull

    cfg = SynthConfig(**{**CFG.__dict__, "n_distractors": 3, "instances_per_object": 2})
    layout = build_scene(objects, 0, cfg)
    world = [m.vertices.astype(np.float64) @ layout.R[k].T + layout.t[k] for k, m in enumerate(layout.models) if k > 0]
    lows = np.array([w[:, 2].min() for w in world])
    assert lows.min() > -0.001  # nothing sinks into the plane
    assert (np.abs(lows) < 0.001).sum() >= 2  # at least two lie on it
    hulls = [ConvexHull(w) for w in world]
    for i, h in enumerate(hulls):
        for j, w in enumerate(world):
            if i != j:
                depth = -(w @ h.equations[:, :3].T + h.equations[:, 3]).max(1)  # > 0 inside hull i
                assert depth.max() < 0.002, (i, j, depth.max())


def test_ground_truth_matches_masks_and_depth(objects, renderer, dataset):
    from scipy import ndimage

    from sam6d.io.images import read_depth
    from sam6d.render import render_views

    cams, gts, infos = (_read(dataset, n) for n in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"))
    by_id = {o.object_id: o for o in objects}
    n_visible = 0
    for im in ("0", "1"):
        K = np.array(cams[im]["cam_K"]).reshape(3, 3)
        depth = read_depth(dataset / "test/000000/depth" / f"{int(im):06d}.png", cams[im]["depth_scale"])
        assert cams[im]["depth_scale"] == pytest.approx(0.1)
        for k, (g, info) in enumerate(zip(gts[im], infos[im])):
            R, t = np.array(g["cam_R_m2c"]).reshape(3, 3), np.array(g["cam_t_m2c"]) / 1000
            model = by_id[g["obj_id"]]
            full, vis = _mask(dataset, "mask", int(im), k), _mask(dataset, "mask_visib", int(im), k)
            assert info["px_count_all"] == full.sum() and info["px_count_visib"] == vis.sum()
            assert not (vis & ~full).any()
            assert info["visib_fract"] == pytest.approx(vis.sum() / max(full.sum(), 1))
            assert info["px_count_valid"] == (full & (depth > 0)).sum() == full.sum()  # no dropouts
            uvw = (model.points @ R.T + t) @ K.T
            uv = np.round(uvw[:, :2] / uvw[:, 2:]).astype(int)
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < CFG.width) & (uv[:, 1] >= 0) & (uv[:, 1] < CFG.height)
            if inside.sum() > 20:  # every surface point lands in the full mask or on its 1 px rim
                assert ndimage.distance_transform_edt(~full)[uv[inside, 1], uv[inside, 0]].max() <= 1.0
                assert full[uv[inside, 1], uv[inside, 0]].mean() > 0.8
            if vis.sum():
                n_visible += 1
                ys, xs = np.nonzero(vis)
                assert info["bbox_visib"] == [xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1]
                alone = render_views(renderer, model, R, t, K, CFG.width, CFG.height)
                assert np.abs(depth[vis] - alone.depth[0][vis]).max() < 1e-4  # 0.1 mm
    assert n_visible >= 3


def test_targets_and_models_files(objects, dataset):
    infos, gts = _read(dataset, "scene_gt_info.json"), _read(dataset, "scene_gt.json")
    want = sorted(
        (0, int(im), g["obj_id"]) for im in gts for g, i in zip(gts[im], infos[im]) if i["visib_fract"] >= 0.1
    )
    targets = json.loads((dataset / "test_targets_bop19.json").read_text())
    assert sorted((t["scene_id"], t["im_id"], t["obj_id"]) for t in targets) == want
    assert all(t["inst_count"] == 1 for t in targets)
    info = json.loads((dataset / "models" / "models_info.json").read_text())
    box = info["1"]
    assert box["diameter"] == pytest.approx(objects[0].diameter * 1000, rel=1e-5)
    assert (box["size_x"], box["size_y"], box["size_z"]) == pytest.approx((150.0, 80.0, 60.0), abs=0.01)
    assert box["min_x"] == pytest.approx(-60.0, abs=0.01)


def test_bop_dataset_reads_it(objects, dataset):
    bd = pytest.importorskip("sam6d.io.bop_dataset")
    ds = bd.BopDataset(dataset)
    assert set(ds.models) == {1, 2}
    assert ds.models[1].diameter == pytest.approx(objects[0].diameter, rel=1e-5)
    img = ds.image(0, 1)
    gts = _read(dataset, "scene_gt.json")["1"]
    assert [g.obj_id for g in img.gt] == [g["obj_id"] for g in gts]
    assert np.allclose(img.gt[0].t, np.array(gts[0]["cam_t_m2c"]) / 1000, atol=1e-9)
    assert img.observation().depth.shape == (CFG.height, CFG.width)
    m = img.mask_visib(0)
    assert m is not None and m.sum() == _read(dataset, "scene_gt_info.json")["1"][0]["px_count_visib"]
    assert len(ds.targets()) == len(json.loads((dataset / "test_targets_bop19.json").read_text()))
    assert np.allclose(ds.object_model(1).vertices, objects[0].vertices, atol=1e-6)


def test_noise_drops_depth(objects, renderer, tmp_path):
    cfg = SynthConfig(**{**CFG.__dict__, "noise": True, "images_per_scene": 1, "dropout": 0.2})
    out = synthesize(objects, tmp_path / "noisy", cfg, renderer=renderer, progress=False)
    info = _read(out, "scene_gt_info.json")["0"]
    seen = [i for i in info if i["px_count_all"] > 50]
    assert seen and all(i["px_count_valid"] < 0.9 * i["px_count_all"] for i in seen)


def test_missing_pybullet_and_bad_input(objects, monkeypatch, tmp_path):
    with pytest.raises(InputError, match="at least one"):
        synthesize([], tmp_path, CFG)
    with pytest.raises(InputError, match="unique"):
        synthesize([procedural.toolbox(1), procedural.bracket(1)], tmp_path, CFG)
    monkeypatch.setitem(sys.modules, "pybullet", None)
    with pytest.raises(InputError, match=r"pip install sam6d\[synth\]"):
        synthesize(objects, tmp_path, CFG)


def test_cli_synth(objects, tmp_path, capsys):
    from sam6d.cli import main
    from sam6d.io.mesh import save_mesh_ply

    paths = [save_mesh_ply(tmp_path / f"{o.label}.ply", o, units="mm") for o in objects]
    rc = main(
        [
            "synth",
            "--meshes",
            *map(str, paths),
            "--out",
            str(tmp_path / "ds"),
            "--images-per-scene",
            "1",
            "--distractors",
            "0",
            "--width",
            "96",
            "--height",
            "72",
        ]
    )
    assert rc == 0 and "1 images" in capsys.readouterr().out
    assert len(_read(tmp_path / "ds", "scene_gt.json")["0"]) == 2
    assert (tmp_path / "ds" / "models" / "obj_000002.ply").is_file()
