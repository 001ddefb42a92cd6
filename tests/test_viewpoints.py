"""Icosphere template viewpoints against SAM-6D's predefined poses (values and order)."""

from pathlib import Path

import numpy as np
import pytest

from sam6d.errors import InputError
from sam6d.onboarding.viewpoints import N_VIEWS, camera_poses, level_indices_in_level2, object_poses, view_directions

POSES = Path(__file__).resolve().parent / "data" / "predefined_poses"


@pytest.mark.parametrize("level", [0, 1, 2])
def test_camera_poses_equal_official(level):
    ref = np.load(POSES / f"cam_poses_level{level}.npy")
    ours = camera_poses(level)
    assert ours.shape == ref.shape == (N_VIEWS[level], 4, 4)
    assert np.abs(ours[:, :3, :3] - ref[:, :3, :3]).max() < 1e-6
    assert np.abs(ours[:, :3, 3] - ref[:, :3, 3] / 1000.0).max() < 1e-6
    assert np.array_equal(ours[:, 3], ref[:, 3])


@pytest.mark.parametrize("level", [0, 1, 2])
def test_object_poses_equal_official(level):
    ref = np.load(POSES / f"obj_poses_level{level}.npy")
    ours = object_poses(level)
    assert np.abs(ours[:, :3, :3] - ref[:, :3, :3]).max() < 1e-6
    assert np.abs(ours[:, :3, 3] - ref[:, :3, 3] / 1000.0).max() < 1e-6
    # SAM-6D's template poses (Official: ISM/run_inference_custom.py:run_inference): level-2 poses
    # picked by the level-0 index equal level 0
    if level == 0:
        sel = object_poses(2)[level_indices_in_level2(0)]
        assert np.abs(sel - ours).max() < 1e-4


@pytest.mark.parametrize("level", [0, 1, 2])
def test_level_indices_equal_official(level):
    ref = np.load(POSES / f"idx_all_level{level}_in_level2.npy")
    assert np.array_equal(level_indices_in_level2(level), ref)


@pytest.mark.parametrize("level", [0, 1, 2])
def test_rotations_orthonormal_and_looking_at_origin(level):
    T = camera_poses(level, distance=0.7)
    R, t = T[:, :3, :3], T[:, :3, 3]
    eye = np.broadcast_to(np.eye(3), R.shape)
    assert np.abs(np.einsum("vji,vjk->vik", R, R) - eye).max() < 1e-12
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-12)
    assert np.allclose(np.linalg.norm(t, axis=1), 0.7, atol=1e-6)
    # the optical axis (third column) points from the camera to the origin
    assert np.abs(R[:, :, 2] + t / np.linalg.norm(t, axis=1, keepdims=True)).max() < 1e-12
    # the object origin projects to the image centre in the object->camera poses
    obj = object_poses(level, distance=0.7)
    assert np.abs(obj[:, :3, 3] - [0, 0, 0.7]).max() < 1e-6
    assert np.abs(np.einsum("vij,vjk->vik", obj, T) - np.eye(4)).max() < 1e-12


def test_level0_spacing_and_poles():
    d = view_directions(0)
    cos = np.clip(d @ d.T, -1, 1)
    np.fill_diagonal(cos, -1)
    nearest = np.degrees(np.arccos(cos.max(1)))
    assert nearest.min() == pytest.approx(31.72, abs=0.05)
    assert nearest.max() < 36.1
    # sorted by elevation: the first view looks up from the south pole, the last down from the north
    assert np.allclose(d[0], [0, 0, -1]) and np.allclose(d[-1], [0, 0, 1])
    assert np.all(np.diff(np.arcsin(np.clip(d[:, 2], -1, 1))) > -1e-5)
    assert np.allclose(camera_poses(0)[0, :3, :3], np.diag([-1.0, -1.0, 1.0]))


def test_bad_level_and_distance():
    with pytest.raises(InputError, match="level"):
        camera_poses(3)
    with pytest.raises(InputError, match="distance"):
        camera_poses(0, distance=0.0)
