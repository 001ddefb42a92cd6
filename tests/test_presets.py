"""Presets of the paper's pipeline and free mixing of stages: each stage names the weights it needs."""

import numpy as np
import pytest
import torch

from sam6d import SAM6D
from sam6d.config import PRESETS
from sam6d.errors import InputError
from sam6d.types import Observation
from sam6d.weights import WeightsMissing


@pytest.fixture
def empty_weights(tmp_path, monkeypatch):
    monkeypatch.setenv("SAM6D_WEIGHTS", str(tmp_path))
    return tmp_path


def test_paper_presets_use_sam_or_fastsam_dinov2_and_the_pem():
    for name, seg in (("sam6d-sam", "sam"), ("sam6d-fastsam", "fastsam")):
        cfg = PRESETS[name]
        assert (cfg.segmenter.name, cfg.descriptor.name, cfg.pose.name) == (seg, "dinov2", "sam6d")
        assert cfg.detection_threshold == 0.2  # the official ISM -> PEM threshold


@pytest.mark.parametrize(
    "stage,name,needs",
    [
        ("segmenter", "sam", "sam_vit_h_4b8939.pth"),
        ("segmenter", "sam-vit-b", "sam_vit_b_01ec64.pth"),
        ("descriptor", "dinov2", "dinov2_vitl14_pretrain.pth"),
        ("descriptor", "dinov2-vits14", "dinov2_vits14_pretrain.pth"),
        ("pose", "sam6d", "sam-6d-pem-base.pth"),
    ],
)
def test_each_stage_names_the_file_it_needs(empty_weights, stage, name, needs):
    with pytest.raises(WeightsMissing) as err:
        SAM6D.from_preset("builtin", **{stage: name})
    assert needs in str(err.value) and str(empty_weights) in str(err.value)


def test_fastsam_stage_names_its_file_or_its_package(empty_weights):
    with pytest.raises(InputError) as err:
        SAM6D.from_preset("builtin", segmenter="fastsam")
    assert "FastSAM-x.pt" in str(err.value) or "sam6d[fastsam]" in str(err.value)


def test_unknown_stage_names_list_what_exists():
    with pytest.raises(InputError, match="available: builtin, fastsam"):
        SAM6D.from_preset("builtin", segmenter="sam2")
    with pytest.raises(InputError, match="dinov2"):
        SAM6D.from_preset("builtin", descriptor="clip")


def test_builtin_segmenter_with_dinov2_descriptor_runs(empty_weights, tiny_scene):
    """Mixing: built-in proposals matched with DINOv2 ViT-S/14 (random weights in the official layout)."""
    from sam6d.description.dinov2 import official_layout

    gen = torch.Generator().manual_seed(0)
    sd = {k: torch.randn(shape, generator=gen) * 0.02 for k, shape in official_layout("vits14").items()}
    torch.save(sd, empty_weights / "dinov2_vits14_pretrain.pth")
    model = SAM6D.from_preset("builtin", descriptor="dinov2-vits14")
    assert model.descriptor.name == "dinov2-vits14"
    objects, img = tiny_scene
    templates = [model.onboard(objects[0])]
    assert templates[0].descriptors.patches.shape[1:] == (256, 384)
    res = model.run(Observation(img.rgb, img.depth, img.K), templates)
    assert 0 < len(res.detections) <= len(res.proposals)  # proposals over the semantic threshold 0.2
    assert ((res.detections.scores >= 0) & (res.detections.scores <= 1)).all()
    assert np.isin(res.poses.object_ids, [objects[0].object_id]).all()
