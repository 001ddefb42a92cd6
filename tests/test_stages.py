"""Stage registries, StageSpec settings and a third-party backend that is one file with a decorator."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from sam6d.config import PRESETS, apply_settings, preset, read_settings
from sam6d.errors import InputError
from sam6d.stages import DESCRIPTORS, POSE_ESTIMATORS, REFINERS, SEGMENTERS, Segmenter, StageSpec, backend_table

ROOT = Path(__file__).resolve().parents[1]

TOY = '''
"""A toy segmenter: one proposal per connected region of valid depth nearer than the median."""
import cv2
import numpy as np

from sam6d.geometry.boxes import mask_boxes
from sam6d.stages import Segmenter, register_segmenter
from sam6d.types import Proposals


class NearDepthSegmenter(Segmenter):
    name = "toy-near"

    def __call__(self, observation):
        d = observation.depth
        near = ((d > 0) & (d < np.median(d[d > 0]))).astype(np.uint8)
        n, labels = cv2.connectedComponents(near)
        masks = np.stack([labels == i for i in range(1, n)]) if n > 1 else np.zeros((0, *d.shape), bool)
        masks = masks[masks.reshape(len(masks), -1).sum(1) > 200]
        return Proposals(masks, mask_boxes(masks), np.ones(len(masks), np.float32))


@register_segmenter("toy-near", summary="regions nearer than the median depth")
def build(context, variant, config):
    return NearDepthSegmenter()
'''


def test_registries_hold_every_builtin_backend_and_variant():
    assert SEGMENTERS.names() == [
        "builtin",
        "fastsam",
        "fastsam-x",
        "fastsam-s",
        "sam",
        "sam-vit-h",
        "sam-vit-l",
        "sam-vit-b",
    ]
    assert set(DESCRIPTORS.names()) == {
        "handcrafted",
        "dinov2",
        "dinov2-vitl14",
        "dinov2-vits14",
        "dinov2-vitb14",
        "dinov2-vitg14",
    }
    assert POSE_ESTIMATORS.names() == ["builtin", "scene", "sam6d"]
    assert REFINERS.names() == ["icp"]
    assert SEGMENTERS.resolve("sam")[1] == "vit-h" and SEGMENTERS.resolve("sam-vit-b")[1] == "vit-b"
    with pytest.raises(InputError, match="unknown segmenter 'sam2'; available: builtin, fastsam"):
        SEGMENTERS.resolve("sam2")


def test_readme_backend_table_is_the_generated_one():
    assert backend_table() in (ROOT / "README.md").read_text(), "README backend table is stale: paste `sam6d backends`"


def test_stage_options_reach_the_stage_config():
    pose = POSE_ESTIMATORS.build(StageSpec("builtin").with_options(**{"fitness.color": "0.25", "model_points": 500}))
    assert pose.config.model_points == 500 and pose.config.fitness.color == 0.25
    with pytest.raises(
        InputError, match="unknown pose estimator option 'nope' for BuiltinPoseConfig; valid: .*model_points"
    ):
        POSE_ESTIMATORS.build(StageSpec("builtin", (("nope", 1),)))
    with pytest.raises(InputError, match="must be a int like"):
        POSE_ESTIMATORS.build(StageSpec("builtin", (("model_points", "many"),)))


def test_settings_reach_every_part_of_the_config(tmp_path):
    cfg = apply_settings(
        preset("builtin-segments"),
        ["pose.model_points=700", "detection_threshold=0.5", "ism.nms_iou=0.25", "refiner=icp", "onboarding.level=0"],
    )
    assert cfg.pose == StageSpec("builtin", (("model_points", 700),))
    assert cfg.detection_threshold == 0.5 and cfg.selection.detection_threshold == 0.5
    assert cfg.ism.nms_iou == 0.25 and cfg.refiner.name == "icp" and cfg.onboarding.level == 0
    assert apply_settings(cfg, ["refiner=none"]).refiner is None
    assert PRESETS["builtin-segments"].ism.nms_iou is None  # the presets are untouched
    for bad, msg in (
        ("pose.nope=1", "unknown pose estimator option"),
        ("nope=1", "unknown setting 'nope'"),
        ("pose=ppf9", "unknown pose estimator 'ppf9'"),
        ("detection_threshold", "KEY=VALUE"),
        ("refiner.iterations=3", "no refiner is configured"),
    ):
        with pytest.raises(InputError, match=msg):
            apply_settings(preset("builtin"), [bad])
    (tmp_path / "c.json").write_text('{"detection_threshold": 0.4, "pose": {"name": "builtin", "model_points": 800}}')
    (tmp_path / "c.toml").write_text('detection_threshold = 0.4\n[pose]\nname = "builtin"\nmodel_points = 800\n')
    for f in ("c.json", "c.toml"):
        cfg = apply_settings(preset("builtin"), read_settings(tmp_path / f))
        assert cfg.detection_threshold == 0.4 and cfg.pose == StageSpec("builtin", (("model_points", 800),))


def test_a_stage_given_by_name_is_a_spec():
    cfg = preset("builtin", pose="sam6d", segmenter={"name": "sam-vit-b", "points_per_side": 16})
    assert cfg.pose == StageSpec("sam6d") and cfg.segmenter.options == (("points_per_side", 16),)


def test_toy_segmenter_plugin_runs_through_the_cli(tmp_path, tiny_scene):
    """The docs' example: a new segmenter is one file with a decorator, usable from the CLI at once."""
    from sam6d.io.camera import write_camera
    from sam6d.io.images import write_depth_png, write_rgb
    from sam6d.io.mesh import save_mesh_ply

    (tmp_path / "toy_near.py").write_text(textwrap.dedent(TOY))
    objects, img = tiny_scene
    rgb, depth, camera, mesh = (tmp_path / n for n in ("rgb.png", "depth.png", "camera.json", "toolbox.ply"))
    write_rgb(rgb, img.rgb)
    write_depth_png(depth, img.depth, depth_scale=0.1)
    write_camera(camera, img.K, depth_scale=0.1)
    save_mesh_ply(mesh, objects[0], units="mm")
    env = dict(os.environ, PYTHONPATH=f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    out = tmp_path / "out"
    inputs = ["--rgb", str(rgb), "--depth", str(depth), "--camera", str(camera), "--mesh", str(mesh), "--out", str(out)]

    def cli(*args: str) -> subprocess.CompletedProcess:
        cmd = [sys.executable, "-m", "sam6d.cli", "run", *args, *inputs]
        return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)

    proc = cli(
        "--plugin",
        "toy_near",
        "--segmenter",
        "toy-near",
        "--preset",
        "builtin-segments",
        "--set",
        "onboarding.image_size=256",
    )
    assert proc.returncode == 0, proc.stderr
    n_proposals = int(proc.stdout.split(" proposals")[0].split()[-1])
    assert n_proposals >= 1 and (out / "sam6d_custom-test.csv").exists()
    proc = cli("--segmenter", "toy-near")  # without the plugin the name is unknown
    assert proc.returncode == 2 and "unknown segmenter 'toy-near'" in proc.stderr


def test_segmenter_protocol_default_cache_key():
    class S(Segmenter):
        name = "s"
        config = (1, 2)

        def __call__(self, observation):
            return None

    assert S().cache_key == "s:(1, 2)"
