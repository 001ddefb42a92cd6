"""Hard synthetic presets and the RGB-D sensor model: configs, each artefact measured on hand-made
depth maps, and tiny preset scenes written as BOP folders."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from sam6d.data import sensor_noise as sn  # noqa: E402
from sam6d.data.synth import SynthConfig, _check  # noqa: E402
from sam6d.data.synth_presets import SYNTH_PRESETS, preset_objects, synth_preset  # noqa: E402

OFF = sn.SensorNoiseConfig(shadow=False, flying_px=0)  # every effect off
K = np.array([[500.0, 0, 31.5], [0, 500.0, 23.5], [0, 0, 1]])  # 64 x 48, narrow field of view


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("name", list(SYNTH_PRESETS))
def test_each_preset_is_a_valid_config_with_5_to_8_asymmetric_targets(name):
    cfg = synth_preset(name)
    objs = preset_objects(name)
    assert isinstance(cfg, SynthConfig) and cfg.sensor is not None
    assert 5 <= len(objs) <= 8 and [o.object_id for o in objs] == list(range(1, len(objs) + 1))
    _check(objs, cfg)  # ids, sizes, counts accepted
    assert all(0.04 < o.diameter < 0.2 for o in objs)  # 4-20 cm objects
    assert all(o.vertex_colors is not None and o.texture is None for o in objs)  # render as saved
    assert synth_preset(name, seed=5).seed == 5 and synth_preset(name).seed == cfg.seed
    assert [o.vertices.tobytes() for o in preset_objects(name)] == [o.vertices.tobytes() for o in objs]
    if name == "tless-like":  # low texture: one colour per object
        assert all(len(np.unique(o.vertex_colors, axis=0)) == 1 for o in objs)


def test_synthconfig_defaults_unchanged():
    c = SynthConfig()
    assert (c.sensor, c.mesh_distractors, c.table, c.wall_distance_m, c.distance_m, c.corral_radius_m) == (
        None,
        0,
        None,
        None,
        None,
        None,
    )
    assert (c.aim_jitter, c.ambient, c.azimuth_deg, c.specular_ids) == (0.15, (0.25, 0.6), (0.0, 360.0), ())


def test_disparity_quantisation_step_grows_with_z_squared():
    cfg = dataclasses.replace(OFF, disparity_step_px=0.125, baseline_m=0.075)
    fb = K[0, 0] * cfg.baseline_m
    steps = {}
    for z0 in (0.5, 1.0):
        ramp = np.linspace(z0 - 0.02, z0 + 0.02, 64 * 48).reshape(48, 64)
        out = sn.apply_depth_noise(ramp, K, np.random.default_rng(0), cfg).astype(np.float64)
        levels = np.unique(out)
        steps[z0] = float(np.median(np.diff(levels)))
        assert steps[z0] == pytest.approx(z0**2 * 0.125 / fb, rel=0.05)  # 0.83 mm at 0.5 m
        assert np.abs(out - ramp).max() <= 0.6 * steps[z0] * (1 + 0.05) * ((z0 + 0.02) / z0) ** 2
    assert steps[1.0] / steps[0.5] == pytest.approx(4.0, rel=0.05)


def test_axial_noise_grows_with_z_squared():
    cfg = dataclasses.replace(OFF, disparity_sigma_px=0.07)
    sig = {
        z: float((sn.apply_depth_noise(np.full((48, 64), z), K, np.random.default_rng(1), cfg) - z).std())
        for z in (0.5, 1.0)
    }
    assert sig[0.5] == pytest.approx(0.07 * 0.25 / (K[0, 0] * 0.075), rel=0.1)
    assert sig[1.0] / sig[0.5] == pytest.approx(4.0, rel=0.1)


def _step_edge(z_left: float = 0.8, z_right: float = 1.2) -> np.ndarray:
    d = np.full((48, 64), z_right)
    d[:, :32] = z_left
    return d


def test_flying_pixels_and_edge_holes_only_at_the_edge():
    cfg = dataclasses.replace(OFF, flying_px=1, flying_prob=0.5, edge_dropout=0.3, edge_jump_m=0.015)
    d = _step_edge()
    out = sn.apply_depth_noise(d, K, np.random.default_rng(2), cfg).astype(np.float64)
    changed = np.abs(out - d) > 1e-6
    cols = np.nonzero(changed.any(0))[0]
    assert set(cols) <= {31, 32}  # within 1 px of the jump
    band = changed[:, 31:33]
    assert 0.6 < band.mean() < 0.95  # 50 % fly + 30 % dropped
    fly = out[:, 31:33][band & (out[:, 31:33] > 0)]
    assert len(fly) > 20 and ((fly > 0.8) & (fly < 1.2)).all()  # mixed depths between the surfaces
    assert (out[:, 31:33] == 0).mean() == pytest.approx(0.3, abs=0.1)


def test_projector_shadow_is_a_band_on_one_side_of_the_occluder():
    cfg = dataclasses.replace(OFF, shadow=True, baseline_m=0.075)
    d = _step_edge()  # front surface on the left
    out = sn.apply_depth_noise(d, K, np.random.default_rng(3), cfg)
    lost = out == 0
    width = K[0, 0] * 0.075 * (1 / 0.8 - 1 / 1.2)  # 15.6 px
    assert not lost[:, :32].any()
    assert lost[:, 32:].sum(1) == pytest.approx(np.full(48, width), abs=1.0)
    assert lost[:, 32 : 32 + int(width)].all()
    left = sn.apply_depth_noise(d, K, np.random.default_rng(3), dataclasses.replace(cfg, shadow_right=False))
    assert (left == 0).sum() == 0  # the occluder's left side is lit
    flipped = sn.apply_depth_noise(
        d[:, ::-1].copy(), K, np.random.default_rng(3), dataclasses.replace(cfg, shadow_right=False)
    )
    assert ((flipped == 0)[:, ::-1] == lost).all()


def test_dark_pixels_lose_depth():
    cfg = dataclasses.replace(OFF, dark_lo=12.0, dark_hi=32.0)
    rgb = np.full((48, 64, 3), 200, np.uint8)
    rgb[:, :20] = 8  # black: always lost
    rgb[:, 20:40] = 22  # half-way up the ramp: about half
    out = sn.apply_depth_noise(np.ones((48, 64)), K, np.random.default_rng(4), cfg, rgb=rgb)
    assert (out[:, :20] == 0).all() and (out[:, 40:] > 0).all()
    assert 0.3 < (out[:, 20:40] == 0).mean() < 0.7


def _tilted_plane(angle_deg: float, z0: float = 1.0) -> np.ndarray:
    """Depth of the plane through (0, 0, z0) with normal tilted by ``angle_deg`` about the y axis."""
    n = np.array([np.sin(np.radians(angle_deg)), 0.0, -np.cos(np.radians(angle_deg))])
    u, v = np.meshgrid(np.arange(64), np.arange(48))
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((48, 64))], -1)
    return (n @ np.array([0, 0, z0])) / (ray @ n)


def test_steep_surfaces_lose_depth():
    cfg = dataclasses.replace(OFF, max_incidence_deg=72.0, incidence_soft_deg=6.0)
    steep = sn.apply_depth_noise(_tilted_plane(80.0), K, np.random.default_rng(5), cfg)
    mild = sn.apply_depth_noise(_tilted_plane(30.0), K, np.random.default_rng(5), cfg)
    inner = (slice(1, -1), slice(1, -1))  # normals need both neighbours
    assert (steep[inner] == 0).mean() > 0.98
    assert (mild[inner] == 0).mean() == 0.0
    cos = sn.incidence_cos(_tilted_plane(30.0), K)
    assert np.degrees(np.arccos(cos[24, 32])) == pytest.approx(30.0, abs=0.5)


def test_misregistration_shifts_depth_by_the_set_pixels():
    d = np.random.default_rng(6).uniform(0.5, 1.5, (48, 64))
    out = sn.apply_depth_noise(d, K, np.random.default_rng(6), dataclasses.replace(OFF, misregister_px=(2, 1)))
    assert np.allclose(out[1:, 2:], d[:-1, :-2], atol=1e-6)
    assert (out[0] == 0).all() and (out[:, :2] == 0).all()
    back = sn.misregister(sn.misregister(d, (-1, 2)), (1, -2))
    assert np.array_equal(back[:-2, 1:], d[:-2, 1:])


def test_rgb_noise_variance_follows_shot_and_read_noise_and_is_seeded():
    cfg = dataclasses.replace(OFF, shot_noise=0.5, read_noise=2.0)
    img = np.zeros((100, 100, 3), np.float32)
    img[:50], img[50:] = 40, 200
    out = sn.apply_rgb_noise(img, np.random.default_rng(7), cfg)
    assert (out[:50] - 40).var() == pytest.approx(0.5 * 40 + 4, rel=0.1)
    assert (out[50:] - 200).var() == pytest.approx(0.5 * 200 + 4, rel=0.1)
    vig = sn.apply_rgb_noise(
        np.full((49, 65, 3), 100, np.float32), np.random.default_rng(0), dataclasses.replace(OFF, vignetting=0.2)
    )
    assert vig[24, 32, 0] == pytest.approx(100) and vig[0, 0, 0] == pytest.approx(80)
    again = sn.apply_rgb_noise(img, np.random.default_rng(7), cfg)
    assert np.array_equal(out, again)


def test_full_sensor_model_is_deterministic_for_a_seed():
    d = _step_edge()
    rgb = np.full((48, 64, 3), 120, np.uint8)
    a, b, c = (sn.apply_depth_noise(d, K, np.random.default_rng(s), sn.KINECT_V1, rgb=rgb) for s in (0, 0, 1))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


TINY = dict(n_scenes=1, images_per_scene=1, width=160, height=120)


@pytest.fixture(scope="module")
def dense(renderer, tmp_path_factory):
    from sam6d.data.synth import synthesize

    cfg = synth_preset("dense-pile", **TINY)
    return synthesize(
        preset_objects("dense-pile"), tmp_path_factory.mktemp("dense") / "ds", cfg, renderer=renderer, progress=False
    )


def test_dense_preset_writes_a_bop_folder_with_occluded_instances(dense):
    from sam6d.io.bop_dataset import BopDataset

    ds = BopDataset(dense)
    assert set(ds.models) == set(range(1, 8))
    img = ds.image(0, 0)
    assert len(img.gt) == 14  # 7 objects x 2 instances
    info = json.loads((dense / "test/000000/scene_gt_info.json").read_text())["0"]
    vis = np.array([i["visib_fract"] for i in info if i["px_count_all"] > 0])
    assert ((vis > 0.05) & (vis < 0.6)).sum() >= 2  # touching, occluding each other
    obs = img.observation()
    assert obs.depth.shape == (120, 160) and (obs.depth == 0).any() and (obs.depth > 0).mean() > 0.5
    assert len(ds.targets()) >= 5


def test_cli_preset_scene_is_deterministic(tmp_path, capsys):
    from sam6d.cli import main

    args = [
        "synth",
        "--preset",
        "tless-like",
        "--scenes",
        "1",
        "--images-per-scene",
        "1",
        "--width",
        "160",
        "--height",
        "120",
        "--instances",
        "1",
    ]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    assert main(args + ["--out", str(tmp_path / "b")]) == 0
    assert "1 images" in capsys.readouterr().out
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert a == b and "test/000000/rgb/000000.png" in a
    assert len(json.loads((tmp_path / "a/test/000000/scene_gt.json").read_text())["0"]) == 5
    assert main(["synth", "--out", str(tmp_path / "c")]) == 2  # neither --meshes nor --preset
