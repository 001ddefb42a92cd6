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
    assert 0.8 < mug_axis.invariance.min() and mug_axis.invariance.max() < 0.95
    angles = sweep_angles(mug_axis)
    assert len(angles) == 17 and np.allclose(np.diff(np.degrees(angles)), 20.0)


def test_full_symmetry_and_no_symmetry_are_not_swept():
    cyl = trimesh.creation.cylinder(radius=0.04, height=0.09, sections=64)
    axis = _fit(cyl.vertices, cyl.faces)
    assert axis.invariance.min() > AxisSweepConfig().exact_turn  # turning a cylinder changes nothing
    assert len(sweep_angles(axis)) == 0
    b = procedural.bracket(3)
    axis = fit_revolution_axis(b.vertices, b.faces, b.diameter)
    assert axis.invariance.max() < AxisSweepConfig().near_turn_min
    assert len(sweep_angles(axis)) == 0
    box = trimesh.creation.box([0.10, 0.06, 0.04])  # exactly the same flipped: nothing to try
    axis = _fit(box.vertices, box.faces)
    assert axis.invariance[axis.angles_deg.index(180.0)] > 0.99 and len(sweep_angles(axis)) == 0


def test_a_near_symmetric_flip_is_tried_alone():
    # 97 % of the toolbox lands back on itself turned half a turn about its long axis
    m = procedural.toolbox(1)
    axis = fit_revolution_axis(m.vertices, m.faces, m.diameter)
    assert abs(axis.direction[0]) > 0.999
    inv = dict(zip(axis.angles_deg, axis.invariance))
    assert 0.9 < inv[180.0] < 0.99 and inv[90.0] < 0.6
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


@pytest.fixture(scope="module")
def mug_scene(renderer):
    from sam6d.data.demo_scene import DemoSceneConfig, make_demo_images

    cfg = DemoSceneConfig(
        n_images=1, width=320, height=240, fx=286.2, fy=286.8, instances=(2,), n_distractors=1, seed=4
    )
    objects, images = make_demo_images(cfg, renderer=renderer, objects=[procedural.mug(2)])
    return objects[0], images[0]


def test_a_mug_turned_off_its_pose_is_turned_back(builtin_model, mug_scene):
    from sam6d.pose.scene_config import Candidates
    from sam6d.pose.verify import FrameEvidence
    from sam6d.types import Observation

    mug, image = mug_scene
    g = image.gt[0]
    est = builtin_model.pose_estimator
    tpl = builtin_model.onboard(mug)
    frame = FrameEvidence.from_observation(Observation(image.rgb, image.depth, image.K), est.config.verify)
    axis = fit_revolution_axis(mug.vertices, mug.faces, mug.diameter)
    R, t = turned_poses(g.R[None], g.t[None], axis, np.radians([70.0]))  # the handle is 70 deg off
    r, f, conf = est.verify(tpl, R, t, frame)
    base = Candidates(2, R, t, f, conf, r, np.array(["ppf"]), np.array([-1]))
    turned = est.turned_candidates(tpl, base, frame)
    best = int(np.argmax(turned.confidence))
    assert set(turned.source) == {"turn"} and len(turned.R) == AxisSweepConfig().keep
    # correct as the benchmarks count it: MSSD under 0.1 diameter (the turns land 10 deg off, then 3 or 17)
    pts = mug.vertices
    mssd = np.linalg.norm(pts @ turned.R[best].T + turned.t[best] - (pts @ g.R.T + g.t), axis=1).max()
    assert mssd < 0.1 * mug.diameter, mssd / mug.diameter
    assert rotation_angle_deg(turned.R[best], g.R) < 12.0
    assert turned.confidence[best] > conf[0] + 0.2
