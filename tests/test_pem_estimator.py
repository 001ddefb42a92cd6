"""The ``sam6d`` pose backend in the pipeline: weights lookup, onboarding features, chunked inference.

The official checkpoint cannot be downloaded here, so the network is the official small
configuration with the golden random weights of pem_small.pt: it proves the data path, not accuracy.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sam6d import SAM6D
from sam6d.errors import InputError
from sam6d.pose.pem.estimator import EXTRA_KEY, PemEstimatorConfig, PemPoseEstimator
from sam6d.types import Observation
from sam6d.weights import WeightsMissing, weights_path


@pytest.fixture(scope="module")
def small_net(pem_small_net):
    return pem_small_net


@pytest.fixture(scope="module")
def pem_pipeline(small_net, tmp_path_factory):
    """The pipeline with the small PEM as its configured pose stage: the weights saved as a training
    checkpoint of the "small" architecture, loaded through pose.checkpoint (config.pose says what runs)."""
    path = tmp_path_factory.mktemp("pem") / "small.pth"
    torch.save({"model": small_net.state_dict(), "config": {"model": "small"}}, path)
    model = SAM6D.from_preset("builtin", pose={"name": "sam6d", "checkpoint": str(path), "chunk_size": 2})
    assert model.config.pose.name == "sam6d" and isinstance(model.pose_estimator, PemPoseEstimator)
    return model


def test_missing_checkpoint_names_file_folder_and_source(tmp_path, monkeypatch):
    monkeypatch.setenv("SAM6D_WEIGHTS", str(tmp_path))
    with pytest.raises(WeightsMissing) as err:
        SAM6D.from_preset("builtin-pem")
    msg = str(err.value)
    assert "sam-6d-pem-base.pth" in msg and str(tmp_path) in msg and "1joW9IvwsaRJYxoUmGo68dBVg-HcFNyI7" in msg
    (tmp_path / "sam-6d-pem-base.pth").write_bytes(b"")
    assert weights_path("sam6d-pem") == tmp_path / "sam-6d-pem-base.pth"
    with pytest.raises(InputError, match="precision"):
        PemPoseEstimator(PemEstimatorConfig(precision="int8"), model=torch.nn.Linear(1, 1))


def test_missing_explicit_checkpoint_names_the_path(tmp_path):
    missing = tmp_path / "my-pem.pth"
    with pytest.raises(WeightsMissing, match="my-pem.pth"):
        PemPoseEstimator(PemEstimatorConfig(checkpoint=str(missing)))


def test_onboarding_stores_template_points_on_the_object(pem_pipeline, tiny_scene, tmp_path):
    objects, _ = tiny_scene
    tpl = pem_pipeline.onboard(objects[0], cache_dir=tmp_path)
    ex = tpl.extras[EXTRA_KEY]
    assert ex["dense_po"].shape == (2048, 3) and ex["dense_fo"].shape == (2048, 32)
    # FPS of rendered surface points: every point lies on the mesh surface (xyz maps are exact)
    from scipy.spatial import cKDTree

    from sam6d.geometry.mesh_ops import sample_surface

    dense, _ = sample_surface(objects[0].vertices, objects[0].faces, 200_000, seed=0)  # ~0.5 mm spacing
    gap = cKDTree(dense).query(ex["dense_po"])[0]
    assert np.percentile(gap, 95) < 0.0015
    # FPS spreads the points over the object: its extent is covered
    span = ex["dense_po"].max(0) - ex["dense_po"].min(0)
    full = objects[0].vertices.max(0) - objects[0].vertices.min(0)
    assert (span > 0.9 * full).all()
    again = pem_pipeline.onboard(objects[0], cache_dir=tmp_path)  # from the cache
    assert np.array_equal(again.extras[EXTRA_KEY]["dense_fo"], ex["dense_fo"].astype(np.float32))
    # the per-frame memo key is computed once, survives the cache and equals the one computed on demand
    from sam6d.pose.pem.estimator import _object_key

    assert str(again.extras[EXTRA_KEY]["key"]) == ex["key"] == _object_key(tpl, ex)
    est = pem_pipeline.pose_estimator
    del ex["key"]  # an older cache: computed as before
    assert est._object(again) is est._object(tpl)


def test_pipeline_poses_every_detection_deterministically(pem_pipeline, tiny_scene):
    objects, img = tiny_scene
    templates = [pem_pipeline.onboard(o) for o in objects]
    obs = Observation(img.rgb, img.depth, img.K)
    a = pem_pipeline.run(obs, templates)
    b = pem_pipeline.run(obs, templates)
    assert len(a.poses) > 0
    assert np.array_equal(a.poses.R, b.poses.R) and np.array_equal(a.poses.t, b.poses.t)
    R = a.poses.R
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-5)
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-5)
    assert ((a.poses.pose_scores >= 0) & (a.poses.pose_scores <= 1)).all()
    det = a.detections.scores[a.poses.detection_index]
    assert np.allclose(a.poses.scores, a.poses.pose_scores * det, atol=1e-6)


def test_chunk_size_does_not_change_results(small_net, tiny_scene, pem_pipeline):
    objects, img = tiny_scene
    tpl = pem_pipeline.onboard(objects[0])
    obs = Observation(img.rgb, img.depth, img.K)
    props = pem_pipeline.segmenter(obs)
    masks = list(props.masks[np.argsort(-props.masks.sum((1, 2)))[:3]])
    one = PemPoseEstimator(PemEstimatorConfig(chunk_size=1), model=small_net).estimate_object(obs, masks, tpl)
    all_ = PemPoseEstimator(PemEstimatorConfig(chunk_size=8), model=small_net).estimate_object(obs, masks, tpl)
    assert len(one) == len(all_) == 3
    for (i1, R1, t1, s1), (i2, R2, t2, s2) in zip(one, all_):
        assert i1 == i2 and np.allclose(R1, R2, atol=1e-5) and np.allclose(t1, t2, atol=1e-6) and abs(s1 - s2) < 1e-6
    # the network saw the object where it is: the translation is near the observed points' centroid
    pts = obs.depth[masks[0]]
    assert abs(all_[0][2][2] - np.median(pts[pts > 0])) < objects[0].diameter


def test_too_few_valid_pixels_gives_no_pose(small_net, tiny_scene, pem_pipeline):
    objects, img = tiny_scene
    tpl = pem_pipeline.onboard(objects[0])
    obs = Observation(img.rgb, img.depth, img.K)
    tiny = np.zeros(img.depth.shape, bool)
    tiny[100:104, 100:104] = True  # 16 px < the 32 the official code needs
    est = PemPoseEstimator(model=small_net)
    assert est.estimate_object(obs, [tiny], tpl) == []


def test_bfloat16_precision_casts_only_matmul_weights_and_runs(small_net, tiny_scene, pem_pipeline):
    import copy

    objects, img = tiny_scene
    net = copy.deepcopy(small_net)
    est = PemPoseEstimator(PemEstimatorConfig(precision="bfloat16"), model=net)
    assert net.feature_extraction.rgb_net.output_upscaling.weight.dtype == torch.bfloat16
    assert net.coarse_point_matching.in_proj.weight.dtype == torch.bfloat16
    assert net.feature_extraction.rgb_net.vit.norm.weight.dtype == torch.float32
    assert net.geo_embedding.embedding.div_term.dtype == torch.float32
    assert net.coarse_point_matching.bg_token.dtype == torch.float32
    tpl = pem_pipeline.onboard(objects[0])
    obs = Observation(img.rgb, img.depth, img.K)
    props = pem_pipeline.segmenter(obs)
    masks = list(props.masks[np.argsort(-props.masks.sum((1, 2)))[:2]])
    out = est.estimate_object(obs, masks, tpl)
    assert len(out) == 2
    for _, R, t, s in out:
        assert np.isfinite(R).all() and np.isfinite(t).all() and 0.0 <= s <= 1.0
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-4)
