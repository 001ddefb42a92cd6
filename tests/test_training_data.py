"""Training data: BOP (sam6d synth) and MegaPose shard readers, per-sample processing, replacement of bad samples."""

from __future__ import annotations

import io
import json
import tarfile

import cv2
import numpy as np
import pytest
import torch

from sam6d.errors import InputError
from sam6d.training.data import MegaPoseSource, PemTrainDataset, open_train_source
from sam6d.training.samples import SAMPLE_KEYS, SampleConfig, TrainImage, TrainInstance, make_sample


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    pytest.importorskip("pybullet")
    from sam6d.data import procedural
    from sam6d.data.synth import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("synth")
    synthesize(
        [procedural.toolbox(1)],
        root,
        SynthConfig(n_scenes=1, images_per_scene=3, n_distractors=2, width=320, height=240, split="train_pbr", seed=0),
        progress=False,
    )
    return root


@pytest.fixture(scope="module")
def bop_source(synth_root):
    src = open_train_source(synth_root)
    src.templates.prepare()
    return src


def _nn_mm(s) -> torch.Tensor:
    """Distance (mm) of each observed point to the nearest template point placed with the labels."""
    R, t = s["rotation_label"], s["translation_label"]
    tem = torch.cat([s["tem1_pts"], s["tem2_pts"]]) @ R.T + t
    return torch.cdist(s["pts"].double(), tem.double()).min(1).values * 1000


def test_bop_sample_is_the_official_layout_and_consistent_with_its_labels(bop_source):
    ds = PemTrainDataset(bop_source, seed=1)
    s = ds[0]
    assert set(s) == set(SAMPLE_KEYS) | {"n_replaced"}
    assert s["pts"].shape == (2048, 3) and s["rgb"].shape == (3, 224, 224) and s["tem1_pts"].shape == (5000, 3)
    assert int(s["rgb_choose"].max()) < 224 * 224 and int(s["tem2_choose"].max()) < 224 * 224
    R = s["rotation_label"].double()
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-5, rtol=0)
    d = _nn_mm(s)
    assert float(d.median()) < 5.0  # points lie on the templated surface (mm noise, dilation)
    assert 0.3 < float(s["pts"][:, 2].mean()) < 3.0  # metres


def test_samples_depend_only_on_seed_epoch_and_index(bop_source):
    a, b = PemTrainDataset(bop_source, seed=5), PemTrainDataset(bop_source, seed=5)
    x = a[2]
    _ = b[0], b[1]  # other items first: no shared RNG state
    y = b[2]
    assert all(torch.equal(x[k], y[k]) for k in x)
    b.set_epoch(1)
    assert not torch.equal(b[2]["pts"], x["pts"])


def test_augmentations_can_be_switched_off(bop_source):
    plain = SampleConfig(
        color_augment=False, rotation_augment=False, shift_range=0.0, point_noise=0.0, dilate_mask_prob=0.0
    )
    s = PemTrainDataset(bop_source, plain, seed=0)[0]
    img = bop_source.image(PemTrainDataset(bop_source, plain, seed=0).image_index(0))
    gts = {(round(float(i.t[2]), 6)) for i in img.instances}
    assert round(float(s["translation_label"][2]), 6) in gts  # no shift: a GT translation
    assert float(_nn_mm(s).quantile(0.9)) < 5.0


class _FakeSource:
    """Three images: empty mask, no depth, valid (the valid one from the synth data)."""

    def __init__(self, real):
        self.real, self.templates = real, real.templates
        good = real.image(0)
        inst = good.instances[0]
        H, W = good.depth().shape
        empty = TrainInstance(inst.obj_id, inst.R, inst.t, 1.0, 10_000, lambda: np.zeros((H, W), bool))
        no_depth = TrainImage("nodepth", good.K, good.rgb, lambda: np.zeros((H, W), np.float32), [inst])
        self.images = [TrainImage("empty", good.K, good.rgb, good.depth, [empty]), no_depth, good]

    def __len__(self):
        return 3

    def image(self, i):
        return self.images[i]


def test_bad_samples_are_replaced_and_counted(bop_source):
    src = _FakeSource(bop_source)
    g = torch.Generator().manual_seed(0)
    assert make_sample(src.images[0], src.templates, SampleConfig(), g) == (None, "empty mask")
    assert make_sample(src.images[1], src.templates, SampleConfig(), g)[1] == "missing depth"
    ds = PemTrainDataset(src, seed=0, length=12)
    items = [ds[i] for i in range(12)]
    n = sum(int(s["n_replaced"]) for s in items)
    assert n > 0 and n == sum(ds.replaced.values())
    assert set(ds.replaced) <= {"empty mask", "missing depth"}
    assert all(s["pts"].shape == (2048, 3) for s in items)


def test_unknown_folder_says_what_it_expected(tmp_path):
    with pytest.raises(InputError, match="neither a BOP dataset .* nor MegaPose shards"):
        open_train_source(tmp_path)


def _write_megapose(bop_source, root, as_tar: bool):
    """The synth images re-written in the MegaPose layout (shard + templates + gso_models.json)."""
    from sam6d.io.rle import mask_to_rle

    web = root / "train_pbr_web"
    web.mkdir(parents=True)
    files: dict[str, bytes] = {}
    k2s = {}
    for i in range(len(bop_source)):
        img = bop_source.image(i)
        key = f"{i:06d}_000000"
        k2s[key] = 0
        depth_mm = np.round(img.depth() * 1000 / 0.1).astype(np.uint16)
        files[f"{key}.rgb.jpg"] = cv2.imencode(".jpg", img.rgb()[:, :, ::-1])[1].tobytes()
        files[f"{key}.depth.png"] = cv2.imencode(".png", depth_mm)[1].tobytes()
        files[f"{key}.camera.json"] = json.dumps({"cam_K": img.K.reshape(-1).tolist(), "depth_scale": 0.1}).encode()
        files[f"{key}.gt.json"] = json.dumps(
            [
                {
                    "obj_id": x.obj_id,
                    "cam_R_m2c": np.asarray(x.R).reshape(-1).tolist(),
                    "cam_t_m2c": (np.asarray(x.t) * 1000).tolist(),
                }
                for x in img.instances
            ]
        ).encode()
        files[f"{key}.gt_info.json"] = json.dumps(
            [{"visib_fract": x.visib_fract, "px_count_valid": x.px_count_valid} for x in img.instances]
        ).encode()
        files[f"{key}.mask_visib.json"] = json.dumps(
            {str(k): mask_to_rle(x.mask_visib()) for k, x in enumerate(img.instances)}
        ).encode()
    if as_tar:
        with tarfile.open(web / "shard-000000.tar", "w") as tf:
            for name, data in files.items():
                info = tarfile.TarInfo(name)
                info.size = len(data)
                tf.addfile(info, io.BytesIO(data))
    else:
        (web / "shard-000000").mkdir()
        for name, data in files.items():
            (web / "shard-000000" / name).write_bytes(data)
    (web / "key_to_shard.json").write_text(json.dumps(k2s))
    tv = bop_source.templates.get(1)
    tdir = root / "templates" / "gso_toolbox"
    tdir.mkdir(parents=True)
    for k in range(2):
        cv2.imwrite(str(tdir / f"rgb_{k}.png"), tv.rgb[k][:, :, ::-1])
        cv2.imwrite(str(tdir / f"mask_{k}.png"), tv.mask[k].astype(np.uint8) * 255)
        np.save(tdir / f"xyz_{k}.npy", tv.xyz[k] * 10.0)  # MegaPose units: x 0.1 -> m
    (root / "gso_models.json").write_text(json.dumps([{"obj_id": 1, "gso_id": "gso_toolbox"}]))
    return web


@pytest.mark.parametrize("as_tar", [True, False])
def test_megapose_shards_give_the_same_geometry_as_bop(bop_source, tmp_path, as_tar):
    web = _write_megapose(bop_source, tmp_path, as_tar)
    mp = open_train_source(tmp_path)
    assert isinstance(mp, MegaPoseSource) and len(mp) == len(bop_source)
    a, b = PemTrainDataset(bop_source, seed=3)[1], PemTrainDataset(mp, seed=3)[1]
    for k in ("pts", "rgb_choose", "translation_label", "rotation_label", "tem1_pts", "tem1_choose", "tem2_pts"):
        torch.testing.assert_close(b[k], a[k], atol=1e-5, rtol=0, msg=k)
    assert float((a["rgb"] - b["rgb"]).abs().mean()) < 0.2  # JPEG: colours only close
    if as_tar:
        assert not any(p.suffix != ".tar" for p in web.glob("shard-*"))  # read in place


def test_color_augmentation_is_seeded_uint8():
    from sam6d.training.augment import color_augment

    img = (np.random.default_rng(0).random((40, 30, 3)) * 255).astype(np.uint8)
    a = color_augment(img, torch.Generator().manual_seed(1))
    b = color_augment(img, torch.Generator().manual_seed(1))
    c = color_augment(img, torch.Generator().manual_seed(2))
    assert a.dtype == np.uint8 and a.shape == img.shape and np.array_equal(a, b) and not np.array_equal(a, c)
