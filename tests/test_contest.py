"""Two turns of a mug judged on the pixels where their renders differ (pose/contest.py)."""

import numpy as np
import pytest

from sam6d.data import procedural
from sam6d.geometry.revolution import fit_revolution_axis
from sam6d.geometry.transforms import rotation_about_axis
from sam6d.pose.axis_sweep import strongest_alternatives, turned_poses
from sam6d.pose.contest import depth_contest, paste_depth
from sam6d.pose.verify import FrameEvidence, render_hypotheses
from sam6d.render.base import render_views
from sam6d.types import Observation

K = np.array([[570.0, 0, 160], [0, 570.0, 120], [0, 0, 1]])


@pytest.fixture(scope="module")
def mug_view(renderer):
    """The mug 0.6 m away, its handle to the side, in front of a wall at 0.9 m; two poses: the true
    one and the same turned 90 deg about the body axis (the handle moved behind the body's side)."""
    mug = procedural.mug(2)
    R = rotation_about_axis(np.array([1.0, 0, 0]), np.radians(-110.0)) @ rotation_about_axis(
        np.array([0, 0, 1.0]), np.radians(10.0)
    )
    t = np.array([0.0, 0.0, 0.6])
    out = render_views(renderer, mug, R[None], t[None], K, 320, 240)
    depth = np.where(out.depth[0] > 0, out.depth[0], 0.9).astype(np.float32)
    axis = fit_revolution_axis(mug.vertices, mug.faces, mug.diameter)
    Rs, ts = turned_poses(R[None], t[None], axis, np.radians([0.0, 90.0]))
    return mug, depth, out.rgb[0], Rs, ts


def _frame(depth, rgb):
    return FrameEvidence.from_observation(Observation(rgb, depth, K))


def test_the_true_turn_wins_the_contest_and_the_verdict_is_antisymmetric(renderer, mug_view):
    mug, depth, rgb, Rs, ts = mug_view
    frame = _frame(depth, rgb)
    r = render_hypotheses(renderer, mug, Rs, ts, frame)
    # the rendered crop lands where the full image render is
    pasted = paste_depth(r, 0, frame.shape) > 0
    assert (pasted & (depth < 0.85)).sum() > 0.9 * (depth < 0.85).sum()
    right = depth_contest(r, 0, r, 1, frame, mug.diameter)
    wrong = depth_contest(r, 1, r, 0, frame, mug.diameter)
    assert right > 0.8
    assert wrong == pytest.approx(-right, abs=1e-6)
    assert depth_contest(r, 0, r, 0, frame, mug.diameter) == 0.0


def test_without_depth_where_the_turns_differ_there_is_no_verdict(renderer, mug_view):
    mug, depth, rgb, Rs, ts = mug_view
    r = render_hypotheses(renderer, mug, Rs, ts, _frame(depth, rgb))
    za = paste_depth(r, 0, depth.shape)
    zb = paste_depth(r, 1, depth.shape)
    differ = ((za > 0) != (zb > 0)) | ((za > 0) & (zb > 0) & (np.abs(za - zb) > 0.003))
    holed = np.where(differ, 0.0, depth).astype(np.float32)  # the handle and where it would be: no depth
    frame = _frame(holed, rgb)
    r = render_hypotheses(renderer, mug, Rs, ts, frame)
    assert abs(depth_contest(r, 0, r, 1, frame, mug.diameter)) < 0.25


def test_the_strongest_alternative_is_the_best_scoring_turn_far_enough_away():
    alt_angles = np.radians([0.0, 20.0, 40.0, 180.0, 340.0])
    alt = np.array([[0.9, 0.85, 0.3, 0.6, 0.88], [0.9, 0.85, 0.3, 0.6, 0.88], [0.5, 0.4, 0.0, 0.0, 0.0]])
    k = strongest_alternatives(np.radians([0.0, 40.0, 0.0]), alt, alt_angles, 40.0)
    # base: 180 deg (0.6) beats 40 deg (0.3); the 40 deg turn: the base (0.9) beats 340 (60 deg away, 0.88)
    assert k[0] == 3 and k[1] == 0
    alt_near = np.radians([0.0, 20.0])
    assert strongest_alternatives(np.zeros(1), np.array([[0.5, 0.4]]), alt_near, 40.0)[0] == -1
    assert k[2] in (2, 3)  # every far one scores 0: still one of them, not "none"


def test_the_interpretation_takes_the_turn_that_wins_the_contest_first(renderer, mug_view):
    from types import SimpleNamespace

    from sam6d.pose.confidence import DEFAULT_CONFIDENCE
    from sam6d.pose.interpret import interpret_scene
    from sam6d.pose.scene_config import Candidates, ScenePoseConfig

    mug, depth, rgb, Rs, ts = mug_view
    frame = _frame(depth, rgb)
    r = render_hypotheses(renderer, mug, Rs, ts, frame)
    margin = np.array([depth_contest(r, 0, r, 1, frame, mug.diameter), depth_contest(r, 1, r, 0, frame, mug.diameter)])
    # the wrong turn (1) scores a little higher on the whole-silhouette features
    cands = [
        Candidates(
            2, Rs, ts, {"turn_margin": margin}, np.array([0.80, 0.82]), r, np.array(["turn", "turn"]), np.full(2, -1)
        )
    ]
    templates = {2: SimpleNamespace(object=mug)}
    by_confidence = interpret_scene(
        cands, templates, frame, ScenePoseConfig(margin_rank_weight=0.0), DEFAULT_CONFIDENCE
    )
    by_contest = interpret_scene(cands, templates, frame, ScenePoseConfig(margin_rank_weight=2.0), DEFAULT_CONFIDENCE)
    assert len(by_confidence) == 1 and len(by_contest) == 1  # one mug: the other turn explains the same pixels
    np.testing.assert_allclose(by_confidence.R[0], Rs[1], atol=1e-5)
    np.testing.assert_allclose(by_contest.R[0], Rs[0], atol=1e-5)
