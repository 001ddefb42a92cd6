"""Scene-level pose stage: render-based verification, calibrated confidence, scene interpretation."""

import numpy as np
import pytest

from sam6d.geometry.transforms import rotation_about_axis
from sam6d.pose.confidence import DEFAULT_CONFIDENCE, FEATURES, fit_confidence, reliability_table
from sam6d.pose.verify import FrameEvidence, VerifyConfig, hypothesis_features, render_hypotheses
from sam6d.types import Observation


@pytest.fixture(scope="module")
def frame(tiny_scene):
    _, image = tiny_scene
    return FrameEvidence.from_observation(Observation(image.rgb, image.depth, image.K))


def _gt(tiny_scene, object_id):
    objects, image = tiny_scene
    obj = next(o for o in objects if o.object_id == object_id)
    return obj, next(g for g in image.gt if g.obj_id == object_id)


def test_gt_pose_agrees_and_wrong_poses_do_not(renderer, tiny_scene, frame):
    obj, g = _gt(tiny_scene, 1)
    R = np.stack([g.R, g.R, rotation_about_axis(np.array([1.0, 0.3, 0.0]), np.radians(90)) @ g.R, g.R])
    t = np.stack([g.t, g.t + [0, 0, -0.05], g.t, g.t + [0.0, 0.0, 0.3]])  # 5 cm closer; turned; far behind
    f = hypothesis_features(render_hypotheses(renderer, obj, R, t, frame), obj.diameter)
    assert f["agree"][0] > 0.95 and f["violation"][0] < 0.03 and f["support"][0] > 0.85
    assert f["edge_depth"][0] > 0.6
    assert f["violation"][1] > 0.8  # floating in front of the observed surface
    assert f["agree"][2] < 0.5
    assert f["occluded"][3] > 0.9 and f["agree"][3] < 0.05  # everything observed is in front of it
    conf = DEFAULT_CONFIDENCE(f)  # calibrated: ~0.7 is as sure as it gets on the hard synthetic sets
    assert conf[0] > 0.6 and conf[1:].max() < 0.1


def test_crop_maps_back_to_the_full_image(renderer, tiny_scene, frame):
    from sam6d.render import render_views

    obj, g = _gt(tiny_scene, 3)
    r = render_hypotheses(renderer, obj, g.R[None], g.t[None], frame, VerifyConfig(crop_px=128))
    full = render_views(renderer, obj, g.R[None], g.t[None], frame.K, frame.shape[1], frame.shape[0]).mask[0]
    back = r.full_image_pixels(0, r.mask[0], frame.shape)
    iou = (back & full).sum() / (back | full).sum()
    assert iou > 0.85, iou
    # crop pixel centres sample the observation where the object is
    assert np.median(np.abs(r.obs_depth[0][r.mask[0]] - r.depth[0][r.mask[0]])) < 0.003


def test_occluders_are_not_evidence(renderer, tiny_scene, frame):
    obj, g = _gt(tiny_scene, 1)
    r = render_hypotheses(renderer, obj, g.R[None], g.t[None] + [0, 0, 0.1], frame)  # hidden behind the scene
    plain = hypothesis_features(r, obj.diameter)
    occl = r.mask & (r.obs_depth > 0) & (r.obs_depth < r.depth - 0.01)
    excused = hypothesis_features(r, obj.diameter, occluders=occl)
    assert plain["occluded"][0] > 0.9
    assert excused["occluded"][0] == 0.0 and excused["visible"][0] < 0.1


def test_occlusion_by_the_surface_the_model_is_buried_in_is_smooth():
    from sam6d.pose.verify import smooth_occlusion

    S = 40
    zr = np.full((2, S, S), 1.0, np.float32)  # the model's surface, 1 m away, all over the crop
    zo = np.full((2, S, S), 1.0, np.float32)
    # buried: the observed wall rises smoothly in front of the right half of the model
    zo[0] = 1.0 - np.clip(np.arange(S) - 20, 0, None)[None, :] * 0.004
    zo[1, :, 20:] = 0.85  # occluded: something 15 cm in front of the right half
    zo[1, 5:9, 5:9] = 0.0  # holes are not compared
    tol = 0.01
    inl = np.abs(zr - zo) <= tol
    front = (zo > 0) & (zo < zr - tol)
    got = smooth_occlusion(inl, front, zo, VerifyConfig())
    assert front[0].sum() > 300 and front[1].sum() > 300
    assert got[0] > 0.8 and got[1] == 0.0
    # one occluded pixel at the border is no evidence either way
    one = np.zeros_like(front)
    one[0, 20, 20] = True
    assert smooth_occlusion(inl & ~one, one, zr, VerifyConfig())[0] < 0.15


def test_sensor_speckle_is_no_depth_edge_but_a_hole_is(tiny_scene):
    _, image = tiny_scene
    depth = np.full(image.depth.shape, 1.0, np.float32)
    rng = np.random.default_rng(0)
    speckle = rng.random(depth.shape) < 0.15
    speckle[:, : depth.shape[1] // 2] = False
    depth[speckle] = 0.0  # dropout of single pixels on the right half
    depth[40:80, 40:80] = 0.0  # a dark object: one big hole on the left
    depth[120:, :60] = 0.8  # a box in front, bottom left ...
    depth[120:, 60:62] = 0.0  # ... with a 2-pixel dropout strip along its edge, cut in short pieces
    depth[120::4, 60:62] = 1.0
    f = FrameEvidence.from_observation(Observation(image.rgb, depth, image.K))
    right = f.depth_edges[:, depth.shape[1] // 2 + 5 :]
    assert right.mean() < 0.01  # speckle is not an edge
    assert f.depth_edges[38:42, 50:70].all() and not f.depth_edges[60, 20]  # the hole's border is
    assert f.depth_edges[130:230, 57:66].any(1).all()  # and so is the dropout along the occluding edge


def test_fit_confidence_recovers_a_logistic_law():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(4000, 3))
    p_true = 1 / (1 + np.exp(-(2.0 * X[:, 0] - 1.0 * X[:, 1] + 0.5)))
    y = rng.random(4000) < p_true
    m = fit_confidence(X, y, ("a", "b", "c"), l2=1e-4)
    p = m({"a": X[:, 0], "b": X[:, 1], "c": X[:, 2]})
    assert np.abs(p - p_true).mean() < 0.03
    for row in reliability_table(p, y):
        if row["n"] >= 100:
            assert row["gap"] < 0.08, row


def test_default_confidence_uses_every_feature_and_is_monotone_in_agreement():
    assert DEFAULT_CONFIDENCE.features == FEATURES
    base = {k: np.full(5, v) for k, v in zip(FEATURES, DEFAULT_CONFIDENCE.mean)}
    base["agree"] = np.linspace(0.1, 1.0, 5)
    base["support"] = np.linspace(0.1, 0.9, 5)
    assert np.all(np.diff(DEFAULT_CONFIDENCE(base)) > 0)


def test_reported_confidence_adds_source_and_turn_margin_terms_and_survives_a_round_trip(tmp_path):
    import json
    from dataclasses import replace

    from sam6d.pose.confidence import load_confidence

    model = replace(DEFAULT_CONFIDENCE, source_offsets=(("turn", -2.0),))
    conf = np.array([0.2, 0.5, 0.9])
    logit = lambda p: np.log(p / (1 - p))  # noqa: E731
    shown = model.reported(conf, np.array(["ppf", "turn", "segments"]))
    np.testing.assert_allclose(logit(shown) - logit(conf), [0.0, -2.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(model.reported(conf, "turn"), 1 / (1 + np.exp(-(logit(conf) - 2.0))))
    np.testing.assert_allclose(DEFAULT_CONFIDENCE.reported(conf, "nowhere"), conf)  # no offset of its own
    # a known turn margin adds offset + weight x margin (clipped at 3); NaN: no margin, no term
    model = replace(model, margin_offset=-0.5, margin_weight=1.5)
    margins = np.array([1.0, np.nan, 10.0])
    shift = logit(model.reported(conf, "ppf", margins)) - logit(conf)
    np.testing.assert_allclose(shift, [-0.5 + 1.5, 0.0, -0.5 + 1.5 * 3.0], atol=1e-9)
    path = tmp_path / "conf.json"
    path.write_text(json.dumps(model.to_dict()))
    again = load_confidence(path)
    assert again.source_offsets == (("turn", -2.0),) and again.weights == model.weights
    assert (again.margin_offset, again.margin_weight) == (-0.5, 1.5)
    np.testing.assert_allclose(again.reported(conf, "turn", margins), model.reported(conf, "turn", margins))


def test_scene_preset_finds_present_objects_and_not_an_absent_one(tiny_scene, tiny_templates):
    import trimesh

    from sam6d import SAM6D
    from sam6d.testing import mssd_reference as mssd
    from sam6d.types import ObjectModel

    objects, image = tiny_scene
    model = SAM6D.from_preset("builtin-scene")
    cube = trimesh.creation.box((0.05, 0.05, 0.05))
    absent = model.onboard(
        ObjectModel(np.asarray(cube.vertices, np.float32), np.asarray(cube.faces), object_id=9, label="cube")
    )
    templates = [model.onboard(o) for o in objects] + [absent]
    res = model.run(Observation(image.rgb, image.depth, image.K), templates)
    assert 9 not in set(res.poses.object_ids.tolist())
    by_id = {o.object_id: o for o in objects}
    for g in image.gt:
        cand = np.nonzero(res.poses.object_ids == g.obj_id)[0]
        assert len(cand), f"object {g.obj_id} not found"
        err = min(mssd(res.poses.R[j], res.poses.t[j], g.R, g.t, by_id[g.obj_id].points) for j in cand)
        assert err < 0.1 * by_id[g.obj_id].diameter
    # the accepted instances are the result's detections, with their visible masks
    assert len(res.instance_detections) == len(res.poses)
    assert np.all(res.poses.scores >= model.config.pose_threshold)
    assert all(m.sum() > 50 for m in res.poses.masks)
    # the raw hypotheses of every object are kept for debugging (benchmarks/miss_breakdown.py)
    raw = model.pose_estimator.last_hypotheses
    assert sorted(raw) == sorted([o.object_id for o in objects] + [9])
    for g in image.gt:
        R, t, src = raw[g.obj_id]
        assert R.shape == (len(t), 3, 3) and len(src) == len(t) > 0
        assert min(np.linalg.norm(t - g.t, axis=1)) < 0.15 * by_id[g.obj_id].diameter


def test_object_without_depth_is_posed_from_its_silhouette_under_the_threshold(tiny_scene, tiny_templates):
    """A black or shiny object returns no depth: its pose comes from RGB alone, with a confidence
    that keeps it from being shown as found; the objects with depth are still found; no crash."""
    from dataclasses import replace

    from sam6d import SAM6D
    from sam6d.geometry.transforms import rotation_angle_deg
    from sam6d.testing import mssd_reference as mssd

    objects, image = tiny_scene
    toolbox = next(g for g in image.gt if g.obj_id == 1)
    depth = image.depth.copy()
    depth[toolbox.mask_visib] = 0.0  # the toolbox's visible pixels lose their depth
    model = SAM6D.from_preset("builtin-scene")
    templates = [model.onboard(o) for o in objects]
    threshold = model.config.pose_threshold
    res = model.run(Observation(image.rgb, depth, image.K), templates)
    assert 1 not in set(res.poses.object_ids.tolist())  # not shown: its distance is a guess
    bracket = next(o for o in objects if o.object_id == 3)
    for g in (g for g in image.gt if g.obj_id == 3):
        cand = np.nonzero(res.poses.object_ids == 3)[0]
        assert len(cand), "the bracket, which has depth, is still found"
        err = min(mssd(res.poses.R[j], res.poses.t[j], g.R, g.t, bracket.points) for j in cand)
        assert err < 0.1 * bracket.diameter
    model.config = replace(model.config, pose_threshold=0.0)  # what `sam6d eval` writes
    every = model.run(Observation(image.rgb, depth, image.K), templates).poses
    mine = np.nonzero(every.object_ids == 1)[0]
    assert len(mine) >= 1 and every.scores[mine].max() < threshold
    best = mine[np.argmax(every.scores[mine])]
    assert float(rotation_angle_deg(every.R[best], toolbox.R)) < 20
    assert np.linalg.norm(every.t[best] - toolbox.t) < 0.03  # m


def test_look_alike_objects_have_ppf_vote_in_more_segments(tiny_scene, tiny_templates, monkeypatch):
    """An object whose ISM label is near chance (label margin under ``lookalike_margin``) has PPF
    vote in more other-label segments and verify more clusters; a distinct one does not."""
    from dataclasses import replace

    import sam6d.pose.ppf_source as ppf_source
    from sam6d import SAM6D
    from sam6d.pose.builtin import frame_tensors

    objects, image = tiny_scene
    model = SAM6D.from_preset("builtin-scene")
    templates = [model.onboard(o) for o in objects]
    obs = Observation(image.rgb, image.depth, image.K)
    det = model.run(obs, templates).detections
    est = model.pose_estimator
    est.config = replace(
        est.config,
        sources=("ppf",),
        ppf_other_segments_per_object=0,
        ppf_hypotheses=3,
        lookalike_ppf_other_segments=5,
        lookalike_ppf_hypotheses=7,
    )
    calls = []

    def record(obs, tpl, cache, n, segments, *args):
        calls.append((n, len(segments)))
        return np.zeros((0, 3, 3)), np.zeros((0, 3))

    monkeypatch.setattr(ppf_source, "ppf_pose_hypotheses", record)
    depth, K = frame_tensors(obs, est.device)
    tpl = templates[0]
    for margin in (1.0, 0.0):
        est.hypotheses(obs, det, tpl, {"label_margins": {tpl.object_id: margin}}, depth, K)
    n_own = est.config.ppf_segments_per_object
    narrow, wide = (len(est.segments_for(obs, det, tpl, {}, n_own, k)) for k in (0, 5))
    assert wide > narrow  # the tiny scene has other segments that fit the object
    assert calls == [(3, narrow), (7, wide)]
    # the real margins of the tiny scene's distinct objects leave them out of it
    assert min(est.label_margins({t.object_id: t for t in templates}).values()) > est.config.lookalike_margin
