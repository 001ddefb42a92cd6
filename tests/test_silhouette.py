"""RGB-only pose hypotheses from a segment's silhouette (objects without depth)."""

import numpy as np
import pytest

from sam6d.geometry.transforms import rotation_about_axis, rotation_angle_deg
from sam6d.pose.silhouette import SilhouetteBank, SilhouetteConfig, normalise_mask, silhouette_poses
from sam6d.render import render_views


def test_normalise_mask_keeps_the_box_centre_and_side():
    m = np.zeros((60, 80), bool)
    m[10:30, 20:60] = True  # 40 wide, 20 high
    crop, centre, side = normalise_mask(m, 40)
    assert side == 40 and np.allclose(centre, [39.5, 19.5])
    assert crop[:, 0].any() and crop[:, -1].any()  # the long side spans the crop
    assert not crop[:8].any() and not crop[-8:].any()  # the short side is centred
    assert normalise_mask(np.zeros((5, 5), bool), 40) is None


@pytest.fixture(scope="module")
def toolbox_bank(builtin_model, tiny_scene):
    objects, _ = tiny_scene
    tpl = builtin_model.onboard(objects[0])
    return tpl, SilhouetteBank.build(tpl)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_rendered_silhouette_gives_back_its_pose(renderer, toolbox_bank, seed):
    tpl, bank = toolbox_bank
    obj = tpl.object
    assert len(bank.masks) == tpl.n_views * SilhouetteConfig().in_plane_steps
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])
    rng = np.random.default_rng(seed)
    R = rotation_about_axis(rng.normal(size=3), rng.uniform(0, np.pi))
    t = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), rng.uniform(0.6, 0.9)])
    mask = render_views(renderer, obj, R[None], t[None], K, 640, 480).mask[0]
    Rh, th, iou = silhouette_poses(mask, bank, tpl, K, SilhouetteConfig())
    assert len(Rh) == 4 and iou[0] > 0.8 and np.all(np.diff(iou) <= 0)
    # a silhouette is ambiguous (front and back look alike): one of the best few is near the truth
    rot = [float(rotation_angle_deg(r, R)) for r in Rh]
    k = int(np.argmin(rot))
    assert rot[k] < 25, rot
    assert abs(th[k][2] - t[2]) < 0.06 * t[2]  # distance from the apparent size
    centre = lambda R_, t_: R_ @ obj.center + t_  # noqa: E731
    assert np.linalg.norm((centre(Rh[k], th[k]) - centre(R, t))[:2]) < 0.02
