"""End to end: onboarding cache, the builtin pipeline on a tiny scene, the CLI, clear errors."""

import json

import numpy as np
import pytest

from sam6d import SAM6D
from sam6d.cli import main as cli_main
from sam6d.errors import InputError
from sam6d.geometry.transforms import rotation_about_axis
from sam6d.testing import mspd_reference as mspd
from sam6d.testing import mssd_reference as mssd
from sam6d.types import ObjectModel, Observation


def test_mssd_and_mspd_on_known_offsets():
    pts = np.array([[0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1], [-0.1, 0, 0]])
    R, t = np.eye(3), np.array([0, 0, 1.0])
    assert mssd(R, t, R, t, pts) == 0.0
    assert abs(mssd(R, t + [0.01, 0, 0], R, t, pts) - 0.01) < 1e-12
    Rz = rotation_about_axis([0, 0, 1], np.pi)
    flipped = mssd(Rz, t, R, t, pts)
    assert abs(flipped - 0.2) < 1e-9
    assert mssd(Rz, t, R, t, pts, symmetries=[(np.eye(3), np.zeros(3)), (Rz, np.zeros(3))]) < 1e-9
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    assert abs(mspd(R, t + [0.01, 0, 0], R, t, pts, K) - 5.0) < 1e-6


def test_pipeline_finds_and_poses_every_instance(tiny_scene, tiny_templates, builtin_model):
    objects, img = tiny_scene
    res = builtin_model.run(Observation(img.rgb, img.depth, img.K), tiny_templates)
    assert set(res.timings) >= {"segmentation", "matching", "pose"}
    for g in img.gt:
        obj = next(o for o in objects if o.object_id == g.obj_id)
        cand = np.nonzero(res.poses.object_ids == g.obj_id)[0]
        assert len(cand), f"{obj.label} not found"
        best = min(mssd(res.poses.R[j], res.poses.t[j], g.R, g.t, obj.points) for j in cand)
        assert best < 0.1 * obj.diameter, obj.label
    assert ((res.poses.scores >= 0) & (res.poses.scores <= 1)).all()
    assert len(res.instances) >= len(img.gt)


def test_empty_table_gives_an_empty_valid_result(tiny_scene, tiny_templates, builtin_model, renderer):
    from sam6d.data import procedural

    _, img = tiny_scene
    table = procedural.table()
    from sam6d.geometry.transforms import look_at_rotation
    from sam6d.render import render_views

    eye = np.array([0.3, 0.0, 0.5])
    Rwc = look_at_rotation(-eye, up=[0, 0, 1])
    out = render_views(renderer, table, Rwc.T[None], (-Rwc.T @ eye)[None], img.K, 320, 240)
    res = builtin_model.run(Observation(out.rgb[0], out.depth[0], img.K), tiny_templates)
    assert len(res.poses) == 0 and res.poses.R.shape == (0, 3, 3)


def test_onboarding_cache_round_trip_and_key(tmp_path, tiny_scene, builtin_model):
    objects, _ = tiny_scene
    a = builtin_model.onboard(objects[0], cache_dir=tmp_path)
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1
    b = builtin_model.onboard(objects[0], cache_dir=tmp_path)
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.mask, b.mask)
    assert np.allclose(a.descriptors.global_.numpy(), b.descriptors.global_.numpy())
    assert np.abs(a.xyz - b.xyz).max() < 1e-4  # float16 storage of metres
    assert set(b.extras) == set(a.extras)
    moved = ObjectModel(
        objects[0].vertices * 1.01, objects[0].faces, vertex_colors=objects[0].vertex_colors, label=objects[0].label
    )
    builtin_model.onboard(moved, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 2  # a changed mesh never reuses the cache


def test_templates_match_the_official_views(tiny_templates):
    tpl = tiny_templates[0]
    assert tpl.n_views == 42 and tpl.rgb.shape == (42, 512, 512, 3)
    assert tpl.mask.any(axis=(1, 2)).all()
    # object coordinates of the visible surface project back onto their own pixels
    v, u = np.nonzero(tpl.mask[5])
    p = tpl.xyz[5][v, u] @ tpl.rotations[5].T + tpl.translations[5]
    uv = p @ tpl.K.T
    assert np.abs(uv[:, 0] / uv[:, 2] - u).max() < 0.05 and np.abs(uv[:, 1] / uv[:, 2] - v).max() < 0.05


def test_pipeline_rejects_bad_input(tiny_scene, tiny_templates, builtin_model):
    _, img = tiny_scene
    obs = Observation(img.rgb, img.depth, img.K)
    with pytest.raises(InputError, match="onboard"):
        builtin_model.run(obs, [])
    huge = ObjectModel(tiny_templates[0].object.vertices * 1000, tiny_templates[0].object.faces, label="huge")
    tpl = tiny_templates[0]
    bad = type(tpl)(**{**tpl.__dict__, "object": huge})
    with pytest.raises(InputError, match="units"):
        builtin_model.run(obs, [bad])
    with pytest.raises(InputError, match="preset"):
        SAM6D.from_preset("no-such-preset")


def _write_inputs(tmp_path, img, objects):
    from sam6d.io.camera import write_camera
    from sam6d.io.images import write_depth_png, write_rgb
    from sam6d.io.mesh import save_mesh_ply

    write_rgb(tmp_path / "rgb.png", img.rgb)
    write_depth_png(tmp_path / "depth.png", img.depth, depth_scale=0.1)
    write_camera(tmp_path / "camera.json", img.K, depth_scale=0.1)
    for o in objects:
        save_mesh_ply(tmp_path / f"{o.label}.ply", o, units="mm")


def test_cli_run_writes_every_output(tmp_path, tiny_scene, capsys):
    objects, img = tiny_scene
    _write_inputs(tmp_path, img, objects)
    out = tmp_path / "out"
    rc = cli_main(
        [
            "run",
            "--rgb",
            str(tmp_path / "rgb.png"),
            "--depth",
            str(tmp_path / "depth.png"),
            "--camera",
            str(tmp_path / "camera.json"),
            "--mesh",
            str(tmp_path / "toolbox.ply"),
            "--mesh",
            str(tmp_path / "bracket.ply"),
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    for name in [
        "detection_ism.json",
        "detection_pem.json",
        "detections_coco.json",
        "sam6d_custom-test.csv",
        "vis_ism.png",
        "vis_pem.png",
    ]:
        assert (out / name).stat().st_size > 0, name
    pem = json.loads((out / "detection_pem.json").read_text())
    assert len(pem) >= 2 and all(len(r["t"]) == 3 and r["t"][2] > 300 for r in pem)  # mm
    rows = (out / "sam6d_custom-test.csv").read_text().splitlines()
    assert rows[0] == "scene_id,im_id,obj_id,score,R,t,time" and len(rows) == len(pem) + 1


def test_cli_reports_bad_input_with_exit_code_2(tmp_path, tiny_scene, capsys):
    objects, img = tiny_scene
    _write_inputs(tmp_path, img, objects)
    (tmp_path / "camera.json").write_text(json.dumps({"cam_K": [0, 0, 0, 0, 0, 0, 0, 0, 1], "depth_scale": 1.0}))
    rc = cli_main(
        [
            "run",
            "--rgb",
            str(tmp_path / "rgb.png"),
            "--depth",
            str(tmp_path / "depth.png"),
            "--camera",
            str(tmp_path / "camera.json"),
            "--mesh",
            str(tmp_path / "toolbox.ply"),
            "--out",
            str(tmp_path / "out"),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "error" in err and "K" in err
    assert not (tmp_path / "out" / "detection_pem.json").exists()
    rc = cli_main(
        [
            "run",
            "--rgb",
            str(tmp_path / "missing.png"),
            "--depth",
            str(tmp_path / "depth.png"),
            "--camera",
            str(tmp_path / "camera.json"),
            "--mesh",
            str(tmp_path / "toolbox.ply"),
            "--out",
            str(tmp_path / "out"),
        ]
    )
    assert rc == 2 and "missing.png" in capsys.readouterr().err


def test_component_key_rule():
    from sam6d.onboarding.templates import component_key

    class Plain:
        name, config = "x", (1, 2)

    class Keyed(Plain):
        cache_key = "custom"

    assert component_key(Plain()) == "x:(1, 2)" and component_key(Keyed()) == "custom"
