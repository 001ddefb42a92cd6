"""BOP dataset reader: round trip of a tiny hand-written BOP dataset (mm on disk, metres in memory)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from sam6d.errors import InputError
from sam6d.io.bop_dataset import BopDataset, BopTarget


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from sam6d.data.demo_scene import DemoSceneConfig, make_demo_images, write_bop_scene
    from sam6d.io.atomic import atomic_save_png
    from sam6d.io.images import write_depth_png, write_rgb

    root = tmp_path_factory.mktemp("bop") / "tiny"
    objs, ims = make_demo_images(
        DemoSceneConfig(n_images=2, width=160, height=120, fx=143, fy=143, n_distractors=1, instances=(1, 1, 2))
    )
    scene = write_bop_scene(root, objs, ims)
    # image 1: jpg colour and depth at depth_scale 0.1 (PNG value = mm / 0.1)
    (scene / "rgb" / "000001.png").unlink()
    write_rgb(scene / "rgb" / "000001.jpg", ims[1].rgb)
    write_depth_png(scene / "depth" / "000001.png", ims[1].depth, depth_scale=0.1)
    cams = json.loads((scene / "scene_camera.json").read_text())
    cams["1"]["depth_scale"] = 0.1
    (scene / "scene_camera.json").write_text(json.dumps(cams))
    # a hand-made visible mask for image 0, gt 1
    mask = np.zeros((120, 160), np.uint8)
    mask[10:20, 30:50] = 255
    atomic_save_png(scene / "mask_visib" / "000000_000001.png", mask)
    (scene / "mask_visib" / "000000_000000.png").unlink()  # and none for image 0, gt 0
    # image 1, gt 0 is barely visible: excluded from the gt-derived targets
    info = json.loads((scene / "scene_gt_info.json").read_text())
    info["1"][0]["visib_fract"] = 0.05
    (scene / "scene_gt_info.json").write_text(json.dumps(info))
    mi = json.loads((root / "models" / "models_info.json").read_text())
    mi["2"]["symmetries_discrete"] = [[-1, 0, 0, 0, 0, -1, 0, 10, 0, 0, 1, 0, 0, 0, 0, 1]]
    mi["2"]["symmetries_continuous"] = [{"axis": [0, 0, 1], "offset": [0, 0, 5]}]
    (root / "models" / "models_info.json").write_text(json.dumps(mi))
    (root / "test_targets_bop19.json").write_text(
        json.dumps(
            [
                {"scene_id": 0, "im_id": 1, "obj_id": 2, "inst_count": 1},
                {"scene_id": 0, "im_id": 0, "obj_id": 1, "inst_count": 2},
            ]
        )
    )
    return root, objs, ims


def test_cameras_gt_and_depth_round_trip(tiny):
    root, objs, ims = tiny
    ds = BopDataset(root)
    assert ds.name == "tiny" and ds.scene_ids() == [0] and ds.image_ids(0) == [0, 1]
    for i in (0, 1):
        im = ds.image(0, i)
        assert (im.width, im.height) == (160, 120)
        np.testing.assert_allclose(im.K, ims[i].K, atol=1e-9)
        assert len(im.gt) == len(ims[i].gt) == 3
        for g, ref in zip(im.gt, ims[i].gt):
            assert g.obj_id == ref.obj_id and g.gt_index == ref.gt_index
            np.testing.assert_allclose(g.t, ref.t, atol=1e-6)  # written in mm, read in metres
            np.testing.assert_allclose(g.R, ref.R, atol=1e-6)
        d = im.depth()
        assert d.dtype == np.float32 and d.shape == (120, 160)
        np.testing.assert_allclose(d, ims[i].depth, atol=1e-6)  # 1 mm data, either depth_scale
    im1 = ds.image(0, 1)
    assert im1.depth_scale == 0.1 and im1.rgb_path.suffix == ".jpg"
    assert np.abs(im1.rgb().astype(int) - ims[1].rgb).mean() < 4  # jpeg loss only
    obs = im1.observation()
    assert (obs.scene_id, obs.image_id) == (0, 1) and obs.rgb.shape == (120, 160, 3)
    g = ds.image(0, 0).gt[0]
    assert g.visib_fract == pytest.approx(ims[0].gt[0].visib_fract)
    assert g.px_count_visib == ims[0].gt[0].px_count_visib and g.bbox_visib == ims[0].gt[0].bbox_visib


def test_masks(tiny):
    ds = BopDataset(tiny[0])
    m = ds.image(0, 0).mask_visib(1)
    assert m.dtype == bool and m.sum() == 200 and m[10, 30] and not m[20, 30]
    assert ds.image(0, 0).mask_visib(0) is None


def test_models_info_symmetries_and_meshes(tiny):
    root, objs, _ = tiny
    ds = BopDataset(root)
    assert sorted(ds.models) == [1, 2, 3]
    info = ds.models[2]
    assert info.diameter == pytest.approx(objs[1].diameter, rel=1e-6)  # mm in the file, metres here
    assert len(info.symmetries_discrete) == 1
    np.testing.assert_allclose(info.symmetries_discrete[0][:3, 3], [0, 0.01, 0])
    np.testing.assert_allclose(info.symmetries_discrete[0][:3, :3], np.diag([-1, -1, 1]))
    np.testing.assert_allclose(info.symmetries_continuous[0]["offset"], [0, 0, 0.005])
    np.testing.assert_allclose(info.symmetries_continuous[0]["axis"], [0, 0, 1])
    assert ds.models[1].symmetries_discrete == [] and info.eval_path is None
    m = ds.object_model(2)
    assert m.object_id == 2
    np.testing.assert_allclose(m.vertices, objs[1].vertices, atol=1e-6)
    assert ds.object_model(2, eval=True) is m  # no models_eval/: same mesh


def test_targets_file_and_from_gt(tiny, tmp_path):
    root = tiny[0]
    ds = BopDataset(root)
    assert ds.targets() == [BopTarget(0, 1, 2, 1), BopTarget(0, 0, 1, 2)]
    assert ds.target_images() == [(0, 0), (0, 1)]
    assert ds.restrict(objects=[2]).targets() == [BopTarget(0, 1, 2, 1)]
    copy = tmp_path / "tiny"
    shutil.copytree(root, copy)
    (copy / "test_targets_bop19.json").unlink()
    (copy / "models_eval").mkdir()
    shutil.copy(copy / "models" / "obj_000001.ply", copy / "models_eval" / "obj_000001.ply")
    ds2 = BopDataset(copy)
    # image 0: 1 x obj1 ... every gt; image 1: the first gt (obj 1, visib 0.05) is dropped
    t = ds2.targets()
    assert t == [BopTarget(0, 0, 1, 2), BopTarget(0, 0, 2, 1), BopTarget(0, 1, 1, 1), BopTarget(0, 1, 2, 1)]
    assert ds2.models[1].eval_path == copy / "models_eval" / "obj_000001.ply"
    assert ds2.models[2].eval_path is None


def test_clear_errors(tiny, tmp_path):
    root = tiny[0]
    with pytest.raises(InputError, match="split folder not found"):
        BopDataset(root, split="val")
    with pytest.raises(InputError, match="dataset folder not found"):
        BopDataset(tmp_path / "nope")
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    (bad / "test" / "000000" / "scene_camera.json").unlink()
    ds = BopDataset(bad)
    with pytest.raises(InputError, match="scene_camera.json not found"):
        ds.image(0, 0)
    with pytest.raises(InputError, match="scene folder not found"):
        ds.image(7, 0)
    mi = json.loads((bad / "models" / "models_info.json").read_text())
    mi["1"]["symmetries_discrete"] = [[1, 0, 0]]
    (bad / "models" / "models_info.json").write_text(json.dumps(mi))
    with pytest.raises(InputError, match="16 numbers"):
        BopDataset(bad)
    (bad / "models" / "models_info.json").unlink()
    with pytest.raises(InputError, match="models_info.json not found"):
        BopDataset(bad)
    ds = BopDataset(root)
    with pytest.raises(InputError, match="not in"):
        ds.object_model(9)
    with pytest.raises(InputError, match="image 5 is not in"):
        ds.image(0, 5)


def test_camera_entries_and_masks_are_checked(tiny, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(tiny[0], bad)
    scene = bad / "test" / "000000"
    (scene / "mask_visib" / "000000_000001.png").write_bytes(b"")
    with pytest.raises(InputError, match="cannot decode mask"):
        BopDataset(bad).image(0, 0).mask_visib(1)
    cams = json.loads((scene / "scene_camera.json").read_text())
    cams["0"]["depth_scale"] = 0
    del cams["1"]["cam_K"]
    (scene / "scene_camera.json").write_text(json.dumps(cams))
    ds = BopDataset(bad)
    with pytest.raises(InputError, match="'depth_scale' in image 0 of .* must be > 0"):
        ds.image(0, 0)
    with pytest.raises(InputError, match="image 1 of .* has no 'cam_K'"):
        ds.image(0, 1)


def test_write_targets_is_the_readers_gt_targets(tiny, tmp_path):
    from sam6d.data.bop_writer import write_targets

    copy = tmp_path / "tiny"
    shutil.copytree(tiny[0], copy)
    write_targets(copy)
    ds = BopDataset(copy)
    want = [BopTarget(0, 0, 1, 2), BopTarget(0, 0, 2, 1), BopTarget(0, 1, 1, 1), BopTarget(0, 1, 2, 1)]
    assert ds.targets() == ds.targets_from_gt() == want
    write_targets(copy, visib_min=0.0)
    assert BopDataset(copy).targets()[2] == BopTarget(0, 1, 1, 2)
