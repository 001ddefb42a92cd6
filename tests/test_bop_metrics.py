"""Known-answer tests of the BOP pose errors: symmetries, MSSD, MSPD, VSD."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from sam6d.errors import InputError
from sam6d.eval.pose_errors import SymmetricPoints, mspd_errors, mspd_matrix, mssd_errors, mssd_matrix
from sam6d.eval.symmetry import continuous_steps, symmetry_transforms
from sam6d.eval.vsd import VSD_TAUS, vsd_error
from sam6d.geometry.transforms import rotation_about_axis
from sam6d.testing import mspd_reference as mspd
from sam6d.testing import mssd_reference as mssd
from sam6d.types import ObjectModel

K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])


def box_model(ext=(0.10, 0.06, 0.02), object_id: int = 1) -> ObjectModel:
    """Axis-aligned box centred at the origin (8 vertices, 12 outward triangles)."""
    a, b, c = (e / 2 for e in ext)
    v = np.array([[x, y, z] for x in (-a, a) for y in (-b, b) for z in (-c, c)])
    f = [
        [0, 1, 3],
        [0, 3, 2],
        [4, 6, 7],
        [4, 7, 5],
        [0, 4, 5],
        [0, 5, 1],
        [2, 3, 7],
        [2, 7, 6],
        [0, 2, 6],
        [0, 6, 4],
        [1, 5, 7],
        [1, 7, 3],
    ]
    return ObjectModel(v, np.array(f), object_id=object_id)


def rz(deg: float) -> np.ndarray:
    return rotation_about_axis([0, 0, 1], np.radians(deg))


def test_symmetry_transforms_discrete_and_continuous():
    none = symmetry_transforms(SimpleNamespace(symmetries_discrete=[], symmetries_continuous=[]))
    assert none.shape == (1, 4, 4) and np.allclose(none[0], np.eye(4))
    T = np.eye(4)
    T[:3, :3] = rz(180)
    disc = symmetry_transforms(SimpleNamespace(symmetries_discrete=[T], symmetries_continuous=[]))
    assert disc.shape == (2, 4, 4) and np.allclose(disc[0], np.eye(4)) and np.allclose(disc[1], T)
    info = SimpleNamespace(
        symmetries_discrete=[T], symmetries_continuous=[{"axis": [0, 0, 1], "offset": [0.0, 0.0, 0.0]}]
    )
    syms = symmetry_transforms(info, max_disc_step=0.01)
    n = continuous_steps(0.01)
    assert n == 315 and syms.shape == (2 * n, 4, 4) and np.allclose(syms[0], np.eye(4))
    # neighbouring continuous samples move a point at radius d/2 by <= 0.01 d
    p = np.array([0.5, 0.0, 0.0])  # diameter 1
    moved = np.linalg.norm(syms[2, :3, :3] @ p - syms[0, :3, :3] @ p)
    assert 0.009 < moved <= 0.01
    # offset axis: a rotation about the axis through (1, 0, 0) keeps that point fixed
    off = symmetry_transforms(
        SimpleNamespace(symmetries_discrete=[], symmetries_continuous=[{"axis": [0, 0, 1], "offset": [1.0, 0.0, 0.0]}])
    )
    assert np.allclose(off[:, :3, :3] @ [1.0, 0, 0] + off[:, :3, 3], [1.0, 0, 0])
    bad = np.eye(4)
    bad[0, 0] = 2
    with pytest.raises(InputError):
        symmetry_transforms(SimpleNamespace(symmetries_discrete=[bad], symmetries_continuous=[]))


def test_mssd_mspd_identity_and_translation():
    m = box_model()
    R, t = rz(30), np.array([0.01, -0.02, 0.5])
    assert mssd_errors(R, t, R, t, m.vertices) < 1e-7
    assert mspd_errors(R, t, R, t, m.vertices, K) < 1e-4
    d = np.array([0.013, 0.0, 0.0])
    assert mssd_errors(R, t + d, R, t, m.vertices) == pytest.approx(0.013, abs=1e-7)
    assert mssd_errors(R, t + [0, 0.003, -0.004], R, t, m.vertices) == pytest.approx(0.005, abs=1e-7)
    # a shift dx along camera x moves each vertex by fx dx / Z pixels; the max is at the nearest vertex
    z_min = float((m.vertices @ R.T + t)[:, 2].min())
    assert mspd_errors(R, t + d, R, t, m.vertices, K) == pytest.approx(200 * 0.013 / z_min, rel=1e-5)
    # the float64 reference implementation agrees
    assert mssd(R, t + d, R, t, m.vertices) == pytest.approx(0.013, abs=1e-9)
    assert mspd(R, t + d, R, t, m.vertices, K) == pytest.approx(200 * 0.013 / z_min, rel=1e-9)


def test_discrete_symmetry_makes_flipped_box_correct():
    m = box_model()  # 0.10 x 0.06 x 0.02: symmetric under 180 deg about z
    T = np.eye(4)
    T[:3, :3] = rz(180)
    syms = symmetry_transforms(SimpleNamespace(symmetries_discrete=[T], symmetries_continuous=[]))
    R_gt, t = rz(20), np.array([0.0, 0.0, 0.6])
    R_est = R_gt @ rz(180)
    assert mssd_errors(R_est, t, R_gt, t, m.vertices, syms) < 1e-6
    assert mspd_errors(R_est, t, R_gt, t, m.vertices, K, syms) < 1e-3
    # without the symmetry every corner moves by 2 sqrt(x^2 + y^2) = sqrt(0.1^2 + 0.06^2)
    assert mssd_errors(R_est, t, R_gt, t, m.vertices) == pytest.approx(np.hypot(0.10, 0.06), abs=1e-6)


def test_continuous_symmetry_cylinder():
    ang = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    r, h = 0.04, 0.1
    pts = np.concatenate(
        [np.stack([r * np.cos(ang), r * np.sin(ang), np.full_like(ang, z)], 1) for z in (-h / 2, h / 2)]
    )
    diameter = np.hypot(2 * r, h)
    info = SimpleNamespace(symmetries_discrete=[], symmetries_continuous=[{"axis": [0, 0, 1], "offset": [0, 0, 0]}])
    syms = symmetry_transforms(info, 0.01)
    R_gt, t = rotation_about_axis([1, 0, 0], 0.5), np.array([0.0, 0.0, 0.7])
    R_est = R_gt @ rz(37.3)
    e_sym = mssd_errors(R_est, t, R_gt, t, pts, syms)
    assert e_sym <= 0.01 * diameter
    assert mssd_errors(R_est, t, R_gt, t, pts) == pytest.approx(2 * r * np.sin(np.radians(37.3) / 2), rel=1e-3)


def test_matrix_versions_match_pairwise():
    m = box_model()
    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, :3] = rz(180)
    syms = symmetry_transforms(SimpleNamespace(symmetries_discrete=[T], symmetries_continuous=[]))
    sp = SymmetricPoints(m.vertices, syms)
    R_e = np.stack([rz(a) for a in rng.uniform(0, 360, 3)])
    t_e = rng.normal(0, 0.02, (3, 3)) + [0, 0, 0.5]
    R_g = np.stack([rz(a) for a in rng.uniform(0, 360, 2)])
    t_g = rng.normal(0, 0.02, (2, 3)) + [0, 0, 0.5]
    A, B = mssd_matrix(R_e, t_e, R_g, t_g, sp), mspd_matrix(R_e, t_e, R_g, t_g, sp, K)
    sym_pairs = [(s[:3, :3], s[:3, 3]) for s in syms]
    for e in range(3):
        for g in range(2):
            assert A[e, g] == pytest.approx(mssd(R_e[e], t_e[e], R_g[g], t_g[g], m.vertices, sym_pairs), abs=1e-6)
            assert B[e, g] == pytest.approx(mspd(R_e[e], t_e[e], R_g[g], t_g[g], m.vertices, K, sym_pairs), abs=1e-3)


@pytest.fixture(scope="module")
def renderer():
    from sam6d.render import make_renderer

    return make_renderer("auto")


def test_vsd_perfect_and_shifted(renderer):
    from sam6d.render import render_views

    m = box_model((0.10, 0.10, 0.02))
    d = m.diameter
    R, t = np.eye(3), np.array([0.0, 0.0, 0.5])
    depth = render_views(renderer, m, R, t, K, 160, 120).depth[0]
    assert (depth > 0).sum() > 1000
    assert np.all(vsd_error(R, t, R, t, depth, K, m, d, VSD_TAUS, renderer=renderer) == 0)
    for dz in (0.6 * d, -0.6 * d):  # behind / in front by more than the largest tau
        e = vsd_error(R, t + [0, 0, dz], R, t, depth, K, m, d, VSD_TAUS, renderer=renderer)
        assert np.all(e == 1.0), (dz, e)
    # behind by 0.25 d: taus <= 0.25 see every overlapping pixel as wrong; larger taus only the
    # part of the GT that the (smaller, farther) estimate does not cover
    e = vsd_error(R, t + [0, 0, 0.25 * d], R, t, depth, K, m, d, VSD_TAUS, renderer=renderer)
    assert np.all(e[VSD_TAUS <= 0.25] == 1.0)
    far = e[VSD_TAUS >= 0.3]
    assert np.all(far == far[0]) and 0.05 < far[0] < 0.4
    # missing test depth: every rendered pixel counts as visible, a perfect pose is still 0
    assert np.all(vsd_error(R, t, R, t, np.zeros_like(depth), K, m, d, renderer=renderer) == 0)


def test_vsd_occluded_gt_ignores_hidden_part(renderer):
    from sam6d.render import render_views

    m = box_model((0.10, 0.10, 0.02))
    R, t = np.eye(3), np.array([0.0, 0.0, 0.5])
    depth = render_views(renderer, m, R, t, K, 160, 120).depth[0].copy()
    depth[:, :80][depth[:, :80] > 0] = 0.3  # an occluder covers the left half
    # an estimate shifted right by 0.05 m mostly overlaps the hidden half: still not perfect
    e_occ = vsd_error(R, t, R, t, depth, K, m, m.diameter, [0.1], renderer=renderer)
    assert e_occ[0] == 0.0
    e_x = vsd_error(R, t + [0.05, 0, 0], R, t, depth, K, m, m.diameter, [0.1], renderer=renderer)
    assert 0.3 < e_x[0] <= 1.0
