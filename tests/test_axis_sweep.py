"""Near-symmetry axes of meshes and the pose stage's turns about them."""

import numpy as np
import pytest
import trimesh

from sam6d.data import procedural
from sam6d.geometry.mesh_ops import mesh_diameter
from sam6d.geometry.revolution import fit_revolution_axis
from sam6d.geometry.transforms import rotation_about_axis, rotation_angle_deg
from sam6d.pose.axis_sweep import AxisSweepConfig, sweep_angles, turned_poses


def _fit(vertices, faces):
    return fit_revolution_axis(np.asarray(vertices), np.asarray(faces), mesh_diameter(np.asarray(vertices)))


@pytest.fixture(scope="module")
def mug_axis():
    m = procedural.mug(2)
    return fit_revolution_axis(m.vertices, m.faces, m.diameter)


def test_a_mug_is_a_body_of_revolution_its_handle_breaks(mug_axis):
    # the procedural mug's body is a cylinder about z through the origin; the handle sticks out along +x
    assert abs(mug_axis.direction[2]) > 0.999
    assert np.linalg.norm(mug_axis.point[:2]) < 0.002
    assert 0.7 < mug_axis.invariance.min() and mug_axis.invariance.max() < 0.95
    angles = sweep_angles(mug_axis)
    assert len(angles) == 17 and np.allclose(np.diff(np.degrees(angles)), 20.0)


def test_full_symmetry_and_no_symmetry_are_not_swept():
    cyl = trimesh.creation.cylinder(radius=0.04, height=0.09, sections=64)
    axis = _fit(cyl.vertices, cyl.faces)
    assert axis.invariance.min() > AxisSweepConfig().full_turn_max  # turning a cylinder changes nothing
    assert len(sweep_angles(axis)) == 0
    b = procedural.bracket(3)
    axis = fit_revolution_axis(b.vertices, b.faces, b.diameter)
    assert axis.invariance.max() < AxisSweepConfig().discrete_min
    assert len(sweep_angles(axis)) == 0


def test_a_box_is_flipped_half_a_turn_only():
    box = trimesh.creation.box([0.10, 0.06, 0.04])
    axis = _fit(box.vertices, box.faces)
    inv = dict(zip(axis.angles_deg, axis.invariance))
    assert inv[180.0] > 0.95 and inv[90.0] < 0.6
    assert np.allclose(np.degrees(sweep_angles(axis)), [180.0])


def test_turned_poses_turn_about_the_axis_in_the_camera(mug_axis):
    R = rotation_about_axis([0.3, 1.0, 0.2], 0.8)[None]
    t = np.array([[0.05, -0.02, 0.7]])
    angles = np.radians([0.0, 90.0, 200.0])
    R2, t2 = turned_poses(R, t, mug_axis, angles)
    assert R2.shape == (3, 3, 3) and t2.shape == (3, 3)
    assert np.allclose(R2[0], R[0]) and np.allclose(t2[0], t[0])
    on_axis = mug_axis.point + np.outer([-0.03, 0.0, 0.04], mug_axis.direction)  # points of the axis stay put
    for k in range(3):
        assert np.allclose(on_axis @ R2[k].T + t2[k], on_axis @ R[0].T + t[0], atol=1e-9)
    assert np.allclose(rotation_angle_deg(R2[1], R[0]), 90.0, atol=1e-6)
    assert np.allclose(rotation_angle_deg(R2[2], R[0]), 160.0, atol=1e-6)  # 200 deg one way is 160 the other
