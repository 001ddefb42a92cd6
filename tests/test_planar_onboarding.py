"""Planar meshes (one triangle, a card) onboard: the views that would see them exactly edge-on are
tilted a few degrees, and every template view then shows the object with a consistent pose."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sam6d.onboarding.templates import TILT_DEG, OnboardingConfig, render_templates
from sam6d.onboarding.viewpoints import object_poses
from sam6d.types import ObjectModel


def _model(mesh, label):
    return ObjectModel(
        vertices=np.asarray(mesh.vertices, np.float32), faces=np.asarray(mesh.faces, np.int64), object_id=1, label=label
    )


@pytest.mark.parametrize(
    "label,mesh",
    [
        ("triangle", trimesh.Trimesh([[0, 0, 0], [0.1, 0, 0], [0, 0.08, 0]], [[0, 1, 2]], process=False)),
        ("card", trimesh.creation.box((0.085, 0.054, 0.0))),
    ],
)
def test_planar_mesh_onboards_with_every_view_visible(renderer, label, mesh):
    obj = _model(mesh, label)
    tpl = render_templates(obj, renderer, OnboardingConfig())
    assert tpl.n_views == 42 and tpl.mask.any(axis=(1, 2)).all()
    ref = object_poses(0)[:, :3, :3]
    angle = np.degrees(np.arccos(np.clip((np.einsum("vij,vij->v", tpl.rotations, ref) - 1) / 2, -1, 1)))
    tilted = angle > 1e-3
    assert 1 <= tilted.sum() < 42 and (angle[tilted] <= TILT_DEG[-1] + 1e-3).all()
    for v in np.nonzero(tilted)[0]:  # stored pose = the pose the view was rendered with
        R, t = tpl.rotations[v].astype(np.float64), tpl.translations[v].astype(np.float64)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-5)
        m = tpl.mask[v]
        z = (tpl.xyz[v][m] @ R.T + t)[:, 2]
        assert np.abs(z - tpl.depth[v][m]).max() < 1e-4


def test_planar_mesh_onboards_through_the_pipeline(builtin_model, tmp_path):
    obj = _model(trimesh.creation.box((0.085, 0.054, 0.0)), "card")
    tpl = builtin_model.onboard(obj, cache_dir=tmp_path)
    assert tpl.n_views == 42 and tpl.descriptors is not None and len(list(tmp_path.glob("card-*.npz"))) == 1
