"""Every bad input of issue 13 gets one clear line (exit 2 from the CLI, no traceback) or a warning
that names the fix: devices, demo image count, duplicate meshes and object ids, truncated files,
an RGB that is a depth map, damaged checkpoints, wrong depth scales and mesh units, API misuse."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from sam6d import SAM6D
from sam6d.cli import check_device, mesh_object_ids
from sam6d.cli import main as cli_main
from sam6d.errors import InputError, MeshError
from sam6d.io.validate import check_depth_scale, check_run_inputs
from sam6d.types import ObjectModel, Observation


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sam6d ") and "Traceback" not in err[0], err
    return err[0]


def _box(size_m=(0.1, 0.06, 0.04), object_id=1, label="box") -> ObjectModel:
    import trimesh

    m = trimesh.creation.box(size_m)
    return ObjectModel(
        vertices=m.vertices.astype(np.float32), faces=m.faces.astype(np.int64), object_id=object_id, label=label
    )


# ---- --device, demo --images, duplicate meshes, object ids ------------------------------------


def test_device_errors_name_the_fix(monkeypatch, capsys, tmp_path):
    with pytest.raises(InputError, match="unknown --device 'banana'; use cpu, cuda or cuda:N"):
        check_device("banana")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(InputError, match="no CUDA GPU is visible here .* use --device cpu"):
        check_device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(InputError, match="only 1 CUDA GPU"):
        check_device("cuda:3")
    assert check_device("cpu") == "cpu" and check_device("cuda:0") == "cuda:0"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    (tmp_path / "m.ply").write_text("x")
    assert cli_main(["onboard", str(tmp_path / "m.ply"), "--out", str(tmp_path / "c"), "--device", "cuda"]) == 2
    assert "no CUDA GPU" in _one_error_line(capsys)


def test_demo_with_zero_images_stops_at_once(capsys, monkeypatch):
    import sam6d.demo

    monkeypatch.setattr(sam6d.demo, "run_demo", lambda *a, **k: pytest.fail("ran the demo"))
    assert cli_main(["demo", "--images", "0"]) == 2
    assert "needs at least 1 image" in _one_error_line(capsys)


def test_mesh_ids_from_path_suffix_option_and_bop_names(tmp_path):
    for n in ("obj_000005.ply", "obj_000012.ply", "mug.ply", "cup.ply"):
        (tmp_path / n).write_text("x")
    p = lambda n: str(tmp_path / n)  # noqa: E731
    assert mesh_object_ids([p("obj_000005.ply"), p("obj_000012.ply")])[1] == [5, 12]  # BOP names
    assert mesh_object_ids([p("mug.ply") + ":7", p("obj_000005.ply")])[1] == [7, 5]  # PATH:ID
    assert mesh_object_ids([p("mug.ply"), p("cup.ply")], [3, 4])[1] == [3, 4]  # --object-id
    paths, ids = mesh_object_ids([p("mug.ply"), p("obj_000001.ply").replace("1.ply", "5.ply"), p("cup.ply")])
    assert ids == [1, 5, 2] and paths[0].name == "mug.ply"  # next free ids
    with pytest.raises(InputError, match="is given twice"):
        mesh_object_ids([p("mug.ply"), str(tmp_path / "." / "mug.ply")])
    with pytest.raises(InputError, match="all have object id 5"):
        mesh_object_ids([p("obj_000005.ply"), p("mug.ply") + ":5"])
    with pytest.raises(InputError, match="1 --object-id for 2 meshes"):
        mesh_object_ids([p("mug.ply"), p("cup.ply")], [3])


def test_cli_run_rejects_the_same_mesh_twice_before_any_work(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(SAM6D, "from_preset", lambda *a, **k: pytest.fail("built a model"))
    (tmp_path / "m.ply").write_text("x")
    rc = cli_main(
        [
            "run",
            "--rgb",
            "r.png",
            "--depth",
            "d.png",
            "--camera",
            "c.json",
            "--mesh",
            str(tmp_path / "m.ply"),
            "--mesh",
            str(tmp_path / "m.ply"),
            "--out",
            str(tmp_path / "out"),
        ]
    )
    assert rc == 2 and "is given twice" in _one_error_line(capsys)


# ---- corrupt files, RGB that is depth, damaged checkpoints -------------------------------------


def test_truncated_png_jpg_and_ply_are_named_as_such(tmp_path, capsys):
    import cv2
    import trimesh

    from sam6d.io.images import read_depth, read_rgb
    from sam6d.io.mesh import load_mesh

    rgb = (np.random.default_rng(0).random((60, 80, 3)) * 255).astype(np.uint8)
    for ext in (".png", ".jpg"):
        cv2.imwrite(str(tmp_path / f"a{ext}"), rgb)
        data = (tmp_path / f"a{ext}").read_bytes()
        (tmp_path / f"t{ext}").write_bytes(data[: len(data) // 2])
        with pytest.raises(InputError, match=rf"RGB image file '.*t{ext}' is truncated or corrupt"):
            read_rgb(tmp_path / f"t{ext}")
    cv2.imwrite(str(tmp_path / "d.png"), (rgb[..., 0].astype(np.uint16) + 500))
    data = (tmp_path / "d.png").read_bytes()
    (tmp_path / "td.png").write_bytes(data[:-30])
    with pytest.raises(InputError, match="depth file '.*td.png' is truncated or corrupt"):
        read_depth(tmp_path / "td.png")
    trimesh.creation.box((10, 20, 30)).export(tmp_path / "b.ply")
    data = (tmp_path / "b.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(data[: len(data) // 2])
    with pytest.raises(MeshError, match="cannot read mesh '.*t.ply': the file is truncated or corrupt"):
        load_mesh(tmp_path / "t.ply")
    assert capsys.readouterr().err == ""  # no decoder or trimesh noise before it


def test_rgb_that_looks_like_depth_warns(tmp_path):
    import cv2

    from sam6d.io.images import read_rgb

    cv2.imwrite(str(tmp_path / "depth.png"), np.full((20, 30), 800, np.uint16))
    with pytest.warns(UserWarning, match="one-channel 16-bit image, which looks like a depth map"):
        read_rgb(tmp_path / "depth.png")
    cv2.imwrite(str(tmp_path / "grey.png"), np.full((20, 30), 80, np.uint8))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_rgb(tmp_path / "grey.png")  # 8-bit grey is a valid (grey) photo


def test_damaged_checkpoint_says_damaged_first_then_how_to_get_it(tmp_path):
    from sam6d.state_dict import read_checkpoint

    path = tmp_path / "sam_vit_b_01ec64.pth"
    torch.save({"w": torch.zeros(4096)}, path)
    path.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(InputError) as e:
        read_checkpoint(path, "SAM")
    msg = str(e.value)
    assert msg.startswith(f"cannot read SAM checkpoint '{path}': the file is damaged or incomplete (")
    assert msg.endswith("get it again with `sam6d weights download sam-vit-b` (`sam6d weights verify` checks it)")
    assert "\n" not in msg and "weights_only" not in msg and "issue" not in msg
    other = tmp_path / "mine.pth"
    other.write_bytes(b"junk" * 10)
    with pytest.raises(InputError, match="damaged or incomplete .*`sam6d weights list`"):
        read_checkpoint(other, "DINOv2")


# ---- depth scale, mesh units -------------------------------------------------------------------


def _scene(depth_m: float, H=480, W=640, f=600.0):
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    return Observation(np.zeros((H, W, 3), np.uint8), np.full((H, W), depth_m, np.float32), K)


def test_depth_scale_sanity_says_which_scale_is_likely_right():
    box = _box((0.2, 0.1, 0.05))  # 229 mm diameter
    with pytest.warns(
        UserWarning,
        match=r"depth looks 10x too large: the median depth is 12 m .*multiply "
        r"depth_scale by 0\.1",
    ):
        check_depth_scale(_scene(12.0), [box])  # mm PNG read with depth_scale 10
    with pytest.warns(UserWarning, match=r"depth looks 10x too small: .*multiply depth_scale by 10\b"):
        check_depth_scale(_scene(0.12), [box])  # depth_scale 0.1 on mm depth
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_depth_scale(_scene(1.2), [box])  # ordinary scene: silent
        check_depth_scale(_scene(8.0), [_box((3.0, 2.0, 1.0))])  # a far, large object: plausible


def test_mesh_units_warn_on_load_and_stop_run_before_rendering(tmp_path, capsys, monkeypatch):
    import trimesh

    from sam6d.io.camera import write_camera
    from sam6d.io.images import write_depth_png, write_rgb

    trimesh.creation.box((0.1, 0.06, 0.04)).export(tmp_path / "metres.ply")  # a mesh in metres
    with pytest.warns(UserWarning, match="in metres but was loaded with units='mm'"):
        ObjectModel.from_mesh(tmp_path / "metres.ply", units="mm")
    import sam6d.onboarding.templates as T

    monkeypatch.setattr(T, "render_templates", lambda *a, **k: pytest.fail("rendered before the unit check"))
    write_rgb(tmp_path / "rgb.png", np.zeros((48, 64, 3), np.uint8))
    write_depth_png(tmp_path / "depth.png", np.full((48, 64), 0.8, np.float32))
    write_camera(tmp_path / "cam.json", np.array([[60.0, 0, 32], [0, 60, 24], [0, 0, 1]]))
    rc = cli_main(
        [
            "run",
            "--rgb",
            str(tmp_path / "rgb.png"),
            "--depth",
            str(tmp_path / "depth.png"),
            "--camera",
            str(tmp_path / "cam.json"),
            "--mesh",
            str(tmp_path / "metres.ply"),
            "--out",
            str(tmp_path / "o"),
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("sam6d run: error: mesh 'metres' has diameter")
    assert all(e.startswith("sam6d run: ") for e in err)  # the load warning is one line too


# ---- Python API entry checks -------------------------------------------------------------------


def test_run_entry_checks_say_what_to_pass(tiny_scene, tiny_templates, builtin_model):
    objects, img = tiny_scene
    obs = Observation(img.rgb, img.depth, img.K)
    cases = [
        ((None, tiny_templates), "observation is None; pass an Observation"),
        ((img.rgb, tiny_templates), "observation is a ndarray, not an Observation"),
        ((obs, tiny_templates[0]), r"templates is one ObjectTemplates, not a list; pass \[templates\]"),
        ((obs, objects), r"templates\[0\] is an ObjectModel, not onboarded templates"),
        ((obs, objects[0]), "templates is an ObjectModel; onboard it first"),
        ((obs, None), "templates is a NoneType; pass a list of ObjectTemplates"),
        ((obs, []), "no object templates given"),
    ]
    for args, msg in cases:
        with pytest.raises(InputError, match=msg):
            check_run_inputs(*args)
        with pytest.raises(InputError, match=msg):
            builtin_model.run(*args)
        with pytest.raises(InputError, match=msg):
            builtin_model(*args)
