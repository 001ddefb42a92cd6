"""sam6d.io: round trips of every file format and the error messages for bad input."""

from __future__ import annotations

import json
import os
import sys

import cv2
import numpy as np
import pytest
import trimesh
from PIL import Image
from pycocotools import mask as mask_utils

from sam6d import checks
from sam6d.errors import InputError, MeshError
from sam6d.io import atomic, bop, camera, images, mesh, observation, rle
from sam6d.types import Detections, ObjectModel, Observation, PoseEstimates

K_DEMO = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]])
K_SMALL = np.array([[60.0, 0, 32], [0, 60, 24], [0, 0, 1]])  # for the 64x48 test images


def _depth(h=48, w=64, seed=0):
    d = np.random.default_rng(seed).uniform(0.3, 2.0, (h, w)).astype(np.float32)
    d[:5, :7] = 0.0
    return d


# ------------------------------------------------------------------ atomic
def test_atomic_write_replaces_and_leaves_no_temp(tmp_path, monkeypatch):
    p = tmp_path / "sub" / "a.json"
    atomic.atomic_write_json(p, {"x": np.float32(1.5), "a": np.arange(3)})
    assert json.loads(p.read_text()) == {"x": 1.5, "a": [0, 1, 2]}
    monkeypatch.setattr(os, "replace", lambda *a: (_ for _ in ()).throw(OSError("disk full")))
    with pytest.raises(OSError):
        atomic.atomic_write_text(p, "partial")
    assert json.loads(p.read_text())["x"] == 1.5  # old content intact
    assert sorted(f.name for f in p.parent.iterdir()) == ["a.json"]  # temp file removed


def test_atomic_npz_and_png(tmp_path):
    atomic.atomic_save_npz(tmp_path / "x.npz", a=np.arange(4), b=np.eye(2))
    z = np.load(tmp_path / "x.npz")
    assert z["a"].tolist() == [0, 1, 2, 3] and z["b"][1, 1] == 1.0
    img = np.random.default_rng(0).integers(0, 255, (5, 6, 4), dtype=np.uint8)
    atomic.atomic_save_png(tmp_path / "rgba.png", img)
    assert np.array_equal(np.asarray(Image.open(tmp_path / "rgba.png")), img)


# ------------------------------------------------------------------ images
@pytest.mark.parametrize("scale", [0.1, 1.0])
def test_depth_png_round_trip_exact_to_quantisation(tmp_path, scale):
    d = _depth()
    images.write_depth_png(tmp_path / "d.png", d, depth_scale=scale)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and np.array_equal(raw, np.round(d.astype(np.float64) * 1000 / scale))
    back = images.read_depth(tmp_path / "d.png", depth_scale=scale)
    assert back.dtype == np.float32 and back.shape == d.shape
    assert np.abs(back - d).max() <= 0.5 * scale / 1000 + 1e-6
    assert (back[:5, :7] == 0).all() and (back[5:] > 0).all()


def test_depth_npy_and_errors(tmp_path):
    d = _depth()
    np.save(tmp_path / "d.npy", d)
    assert np.array_equal(images.read_depth(tmp_path / "d.npy"), d)
    np.save(tmp_path / "i.npy", (d * 1000).astype(np.uint16))
    with pytest.raises(InputError, match="float metres"):
        images.read_depth(tmp_path / "i.npy")
    cv2.imwrite(str(tmp_path / "d8.png"), np.full((4, 4), 100, np.uint8))
    with pytest.raises(InputError, match="16-bit PNG"):
        images.read_depth(tmp_path / "d8.png")
    with pytest.raises(InputError, match="depth_scale >= 0.04578 "):
        images.write_depth_png(tmp_path / "o.png", np.full((2, 2), 3.0), depth_scale=0.01)
    with pytest.raises(InputError, match="missing.png"):
        images.read_depth(tmp_path / "missing.png")
    with pytest.raises(InputError, match="depth_scale must be a positive"):
        images.read_depth(tmp_path / "d.npy", depth_scale=0)


def test_exr_without_reader_names_the_extra(tmp_path, monkeypatch):
    (tmp_path / "d.exr").write_bytes(b"\x76\x2f\x31\x01")
    monkeypatch.setitem(sys.modules, "OpenEXR", None)
    with pytest.raises(InputError, match=r"pip install sam6d\[exr\]"):
        images.read_depth(tmp_path / "d.exr")


def test_read_rgb_variants(tmp_path):
    rgb = np.random.default_rng(1).integers(0, 255, (6, 7, 3), dtype=np.uint8)
    images.write_rgb(tmp_path / "c.png", rgb)
    assert np.array_equal(images.read_rgb(tmp_path / "c.png"), rgb)
    Image.fromarray(rgb[:, :, 0]).save(tmp_path / "g.png")
    g = images.read_rgb(tmp_path / "g.png")
    assert g.shape == (6, 7, 3) and np.array_equal(g[:, :, 2], rgb[:, :, 0])
    Image.fromarray(np.dstack([rgb, np.zeros((6, 7), np.uint8)])).save(tmp_path / "a.png")
    assert np.array_equal(images.read_rgb(tmp_path / "a.png"), rgb)
    cv2.imwrite(str(tmp_path / "16.png"), (rgb[:, :, ::-1].astype(np.uint16) * 257))
    assert np.array_equal(images.read_rgb(tmp_path / "16.png"), rgb)
    solid = np.tile(np.array([200, 50, 10], np.uint8), (16, 16, 1))
    images.write_rgb(tmp_path / "c.jpg", solid)  # RGB order survives JPEG
    assert np.abs(images.read_rgb(tmp_path / "c.jpg").astype(int) - solid).max() <= 3
    (tmp_path / "bad.png").write_bytes(b"not an image")
    with pytest.raises(InputError, match="bad.png"):
        images.read_rgb(tmp_path / "bad.png")


# ------------------------------------------------------------------ camera
def test_camera_formats(tmp_path):
    camera.write_camera(tmp_path / "camera.json", K_DEMO, 1.0)
    assert json.loads((tmp_path / "camera.json").read_text())["cam_K"][2] == 325.2611
    K, s = camera.read_camera(tmp_path / "camera.json")
    assert np.array_equal(K, K_DEMO) and s == 1.0 and K.dtype == np.float64
    K2 = K_DEMO * [[2, 1, 2], [1, 2, 2], [1, 1, 1]]
    camera.write_scene_camera(tmp_path / "scene_camera.json", {3: (K_DEMO, 0.1), 10: (K2, 1.0)})
    K, s = camera.read_camera(tmp_path / "scene_camera.json", image_id=10)
    assert np.array_equal(K, K2) and s == 1.0
    assert camera.read_camera(tmp_path / "scene_camera.json", image_id=3)[1] == 0.1
    with pytest.raises(InputError, match=r"3, 10.*pass image_id"):
        camera.read_camera(tmp_path / "scene_camera.json")
    with pytest.raises(InputError, match=r"image 5 is not.*3, 10"):
        camera.read_camera(tmp_path / "scene_camera.json", image_id=5)
    camera.write_scene_camera(tmp_path / "one.json", {7: (K_DEMO, 0.1)})
    assert camera.read_camera(tmp_path / "one.json")[1] == 0.1
    (tmp_path / "bad.json").write_text('{"K": [1, 2]}')
    with pytest.raises(InputError, match="cam_K"):
        camera.read_camera(tmp_path / "bad.json")
    (tmp_path / "short.json").write_text('{"cam_K": [1, 2, 3]}')
    with pytest.raises(InputError, match="needs 9"):
        camera.read_camera(tmp_path / "short.json")
    (tmp_path / "broken.json").write_text('{"cam_K": [')
    with pytest.raises(InputError, match="JSON"):
        camera.read_camera(tmp_path / "broken.json")
    with pytest.raises(InputError, match="not found"):
        camera.read_camera(tmp_path / "nope.json")


# ------------------------------------------------------------------ validate
def test_validate_observation_normalises():
    rgb = np.full((48, 64), 7, np.uint8)
    d = _depth()
    d[0, 0] = np.nan
    r, dd, K = checks.validate_observation(rgb, d, K_SMALL.ravel().tolist())
    assert r.shape == (48, 64, 3) and r.flags.c_contiguous and dd.dtype == np.float32 and dd[0, 0] == 0
    assert K.shape == (3, 3) and K.dtype == np.float64


@pytest.mark.parametrize(
    "rgb,depth,K,hint",
    [
        (np.zeros((3, 48, 64), np.uint8), _depth(), K_SMALL, "channel-first"),
        (np.zeros((48, 64, 3), np.float32), _depth(), K_SMALL, r"\* 255"),
        (np.zeros((48, 64, 3), np.uint8), _depth(24, 32), K_SMALL, "32x24.*64x48"),
        (np.zeros((48, 64, 3), np.uint8), _depth(), None, "--camera camera.json or K"),
        (np.zeros((48, 64, 3), np.uint8), _depth(), np.eye(2), "needs 9"),
        (np.zeros((48, 64, 3), np.uint8), _depth(), np.diag([-5.0, 5, 1]), "must be > 0"),
        (
            np.zeros((48, 64, 3), np.uint8),
            _depth(),
            np.array([[5, 0, 300], [0, 5, 20], [0, 0, 1.0]]),
            "outside the 64x48",
        ),
        (np.zeros((48, 64, 3), np.uint8), _depth(), np.full((3, 3), np.nan), "NaN"),
        (np.zeros((48, 64, 3), np.uint8), _depth(), K_SMALL.T, "transposed"),
        (np.zeros((48, 64, 3), np.uint8), np.zeros((48, 64)), K_SMALL, "no valid pixels"),
        (np.zeros((48, 64, 3), np.uint8), -_depth(), K_SMALL, "negative"),
        (np.zeros((48, 64, 3), np.uint8), _depth() * 1000, K_SMALL, "looks like millimetres; pass depth_scale"),
        (np.zeros((48, 64, 3), np.uint8), _depth() / 1000, K_SMALL, "scale looks wrong"),
        (np.zeros((48, 64, 3), np.uint8), (_depth() * 1000).astype(np.uint16), K_SMALL, r"/ 1000"),
    ],
)
def test_validate_observation_errors(rgb, depth, K, hint):
    with pytest.raises(InputError, match=hint):
        Observation(rgb, depth, K)


def _box_model(extent_m: float) -> ObjectModel:
    b = trimesh.creation.box(extents=[extent_m] * 3)
    return ObjectModel(b.vertices, b.faces, n_points=64)


def test_check_mesh_units():
    checks.check_mesh_units(_box_model(0.1), 1.0)
    with pytest.raises(InputError, match='units="mm"'):
        checks.check_mesh_units(_box_model(100.0))
    with pytest.raises(InputError, match='units="m"'):
        checks.check_mesh_units(_box_model(1e-4))
    with pytest.raises(InputError, match='units="m"'):
        checks.check_mesh_units(_box_model(0.003), 5.0)  # 3 m car loaded as mm
    with pytest.raises(InputError, match='units="mm"'):
        checks.check_mesh_units(_box_model(2.0), 0.05)


# ------------------------------------------------------------------ mesh
def _coloured_box_mm() -> trimesh.Trimesh:
    b = trimesh.creation.box(extents=[100.0, 60.0, 40.0])
    b.visual.vertex_colors = np.random.default_rng(2).integers(0, 255, (8, 4), dtype=np.uint8)
    return b


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_mesh_vertex_colours_and_units(tmp_path, suffix):
    b = _coloured_box_mm()
    b.export(tmp_path / f"obj_000005{suffix}")
    m = mesh.load_mesh(tmp_path / f"obj_000005{suffix}", units="mm", object_id=5)
    order = np.lexsort(m.vertices.T)
    ref = np.lexsort(b.vertices.T)
    assert np.allclose(m.vertices[order], b.vertices[ref] / 1000, atol=1e-7)
    assert np.array_equal(m.vertex_colors[order], b.visual.vertex_colors[ref, :3])
    assert m.label == "obj_000005" and m.object_id == 5
    assert m.diameter == pytest.approx(np.linalg.norm([0.1, 0.06, 0.04]), rel=1e-6)
    m_m = ObjectModel.from_mesh(tmp_path / f"obj_000005{suffix}", units="m", label="can", n_points=32)
    assert m_m.diameter == pytest.approx(1000 * m.diameter, rel=1e-6) and m_m.label == "can"


def _textured_box(tmp_path, name="box.obj"):
    b = trimesh.creation.box(extents=[50.0, 50.0, 50.0])
    uv = np.random.default_rng(3).random((8, 2))
    tex = (np.arange(4 * 5 * 3).reshape(4, 5, 3) * 4).astype(np.uint8)
    b.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(tex))
    b.export(tmp_path / name)
    return uv, tex


def test_mesh_texture_obj(tmp_path):
    uv, tex = _textured_box(tmp_path)
    m = mesh.load_mesh(tmp_path / "box.obj")
    assert m.vertex_colors is None and np.array_equal(m.texture, tex)
    assert np.abs(m.uv - uv).max() < 1e-6
    # map_Kd pointing outside the .obj folder (trimesh refuses it): resolved relative to the .obj
    (tmp_path / "tex").mkdir()
    (tmp_path / "material_0.png").rename(tmp_path / "tex" / "material_0.png")
    (tmp_path / "sub").mkdir()
    for f in ("box.obj", "material.mtl"):
        (tmp_path / f).rename(tmp_path / "sub" / f)
    mtl = tmp_path / "sub" / "material.mtl"
    mtl.write_text(mtl.read_text().replace("map_Kd material_0.png", "map_Kd ..\\tex\\material_0.png"))
    assert np.array_equal(mesh.load_mesh(tmp_path / "sub" / "box.obj").texture, tex)
    # image missing altogether: the material's main colour (Kd) becomes the vertex colour
    (tmp_path / "tex" / "material_0.png").unlink()
    m = mesh.load_mesh(tmp_path / "sub" / "box.obj")
    assert m.texture is None and (m.vertex_colors == 102).all()  # Kd 0.4 -> 102


def test_mesh_texture_glb(tmp_path):
    uv, tex = _textured_box(tmp_path, "box.glb")  # PBR material, baseColorTexture
    m = mesh.load_mesh(tmp_path / "box.glb")
    assert np.array_equal(m.texture, tex) and np.abs(m.uv - uv).max() < 1e-6


def test_multi_material_obj_merged_missing_image_gets_main_colour(tmp_path):
    parts = []
    for i, grey in enumerate((50, 150)):
        b = trimesh.creation.box(extents=[40.0] * 3)
        b.apply_translation([60.0 * i, 0, 0])
        b.visual = trimesh.visual.TextureVisuals(
            uv=np.full((8, 2), 0.5), image=Image.fromarray(np.full((4, 4, 3), grey, np.uint8))
        )
        parts.append(b)
    trimesh.Scene(parts).export(tmp_path / "two.obj")
    (tmp_path / "material_1.png").unlink()  # the second part's image is gone
    m = mesh.load_mesh(tmp_path / "two.obj")
    assert m.vertices.shape == (16, 3) and m.texture is not None
    grey = mesh._bake_texture(m.uv, m.texture)[:, 0]
    x = m.vertices[:, 0]
    assert (grey[x > 0.03] == 102).all() and (grey[x < 0.03] == 50).all()  # Kd 0.4 -> 102


def test_save_mesh_ply_round_trip(tmp_path):
    b = _coloured_box_mm()
    b.export(tmp_path / "a.ply")
    m = mesh.load_mesh(tmp_path / "a.ply")
    mesh.save_mesh_ply(tmp_path / "out" / "b.ply", m, units="mm")
    m2 = mesh.load_mesh(tmp_path / "out" / "b.ply", units="mm")
    assert np.array_equal(m2.vertices, m.vertices) and np.array_equal(m2.vertex_colors, m.vertex_colors)
    uv, tex = _textured_box(tmp_path, "t.obj")
    mt = mesh.load_mesh(tmp_path / "t.obj")
    mesh.save_mesh_ply(tmp_path / "t.ply", mt, units="m")
    mb = mesh.load_mesh(tmp_path / "t.ply", units="m")
    assert mb.vertex_colors.shape == (8, 3) and np.allclose(mb.vertices, mt.vertices)
    i = 0
    row, col = round((1 - uv[i, 1]) * 3), round(uv[i, 0] * 4)
    assert np.array_equal(mb.vertex_colors[i], tex[row, col])


def test_mesh_stl_has_no_colours(tmp_path):
    trimesh.creation.box(extents=[0.1, 0.1, 0.1]).export(tmp_path / "b.stl")
    m = mesh.load_mesh(tmp_path / "b.stl", units="m")
    assert m.vertex_colors is None and m.texture is None
    assert m.diameter == pytest.approx(0.1 * np.sqrt(3), rel=1e-6)


def test_mesh_errors(tmp_path):
    with pytest.raises(MeshError, match="not found"):
        mesh.load_mesh(tmp_path / "nope.ply")
    trimesh.PointCloud(np.random.default_rng(0).random((20, 3))).export(tmp_path / "pc.ply")
    with pytest.raises(MeshError, match="point cloud.*reconstruct"):
        mesh.load_mesh(tmp_path / "pc.ply")
    (tmp_path / "bad.ply").write_bytes(b"garbage, not a ply")
    with pytest.raises(MeshError, match="cannot read mesh.*convert"):
        mesh.load_mesh(tmp_path / "bad.ply")
    with pytest.raises(InputError, match='units="mm"'):
        mesh.load_mesh(tmp_path / "bad.ply", units="cm")


# ------------------------------------------------------------------ observation
def test_load_observation(tmp_path):
    d, rgb = _depth(), np.zeros((48, 64, 3), np.uint8)
    images.write_rgb(tmp_path / "rgb.png", rgb)
    images.write_depth_png(tmp_path / "depth.png", d, depth_scale=0.1)
    K = np.array([[60.0, 0, 32], [0, 60, 24], [0, 0, 1]])
    camera.write_scene_camera(tmp_path / "scene_camera.json", {4: (K, 0.1)})
    obs = Observation.from_files(
        tmp_path / "rgb.png", tmp_path / "depth.png", tmp_path / "scene_camera.json", scene_id=2, image_id=4
    )
    assert np.abs(obs.depth - d).max() <= 0.5e-4 + 1e-6 and np.array_equal(obs.K, K) and obs.image_id == 4
    K2 = K.copy()
    K2[0, 0] = 70
    obs = observation.load_observation(tmp_path / "rgb.png", tmp_path / "depth.png", K=K2, depth_scale=0.1)
    assert obs.K[0, 0] == 70 and np.abs(obs.depth - d).max() < 1e-4
    with pytest.raises(InputError, match="--camera camera.json or K"):
        observation.load_observation(tmp_path / "rgb.png", tmp_path / "depth.png")
    with pytest.raises(InputError, match="millimetres"):  # PNG at 0.1 mm read with scale 1000
        observation.load_observation(tmp_path / "rgb.png", tmp_path / "depth.png", K=K, depth_scale=1000)


# ------------------------------------------------------------------ RLE
def _loop_rle(mask):  # the per-pixel reference the spec describes (column-major, first run = 0s)
    counts, prev, n = [], False, 0
    for v in mask.ravel(order="F"):
        if v != prev:
            counts.append(n)
            n, prev = 0, v
        n += 1
    return counts + [n]


def _masks():
    g = np.random.default_rng(4)
    ms = [g.random((13, 17)) > 0.5, np.zeros((5, 6), bool), np.ones((5, 6), bool)]
    m = np.zeros((30, 40), bool)
    m[3:20, 5:9] = True
    m[0, 0] = True
    return ms + [m]


@pytest.mark.parametrize("i", range(4))
def test_rle_matches_reference_and_pycocotools(i):
    m = _masks()[i]
    r = rle.mask_to_rle(m)
    assert r["counts"] == _loop_rle(m) and r["size"] == list(m.shape)
    assert np.array_equal(rle.rle_to_mask(r), m)
    coco = mask_utils.frPyObjects(r, *m.shape)
    assert np.array_equal(mask_utils.decode(coco).astype(bool), m)
    c = rle.mask_to_compressed_rle(m)
    assert c["counts"] == mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))["counts"].decode()
    assert np.array_equal(rle.rle_to_mask(c), m) and rle.rle_area(r) == rle.rle_area(c) == m.sum()


def test_rle_bad_counts():
    with pytest.raises(InputError, match="does not match the image size"):
        rle.rle_to_mask({"counts": [3, 4], "size": [4, 4]})


# ------------------------------------------------------------------ BOP / SAM-6D files
def _poses(h=30, w=40):
    R = np.stack([np.eye(3), [[0, -1, 0], [1, 0, 0], [0, 0, 1]]]).astype(np.float32)
    t = np.array([[0.1234, -0.05, 0.9], [0.001, 0.2, 1.5]], np.float32)
    masks = np.stack(_masks()[3:] * 2)
    return PoseEstimates(
        np.array([5, 8]),
        R,
        t,
        np.array([0.9, 0.3], np.float32),
        np.array([0.95, 0.5], np.float32),
        np.array([1, -1]),
        masks,
    )


def _dets():
    m = np.stack([_masks()[3], np.roll(_masks()[3], 10, axis=1)])
    z = np.zeros(2, np.float32)
    return Detections(
        np.array([5, 8]),
        m,
        np.array([[0, 0, 9, 20], [10, 0, 19, 20]], np.float32),
        np.array([0.7, 0.6], np.float32),
        z,
        z,
        z,
        z,
        np.zeros(2, int),
        np.arange(2),
    )


def test_bop_csv_round_trip_mm(tmp_path):
    rows = bop.pose_rows(_poses(), scene_id=2, im_id=7, time_s=1.25)
    p = bop.write_bop_results_csv(tmp_path / "sam6d_lmo-test.csv", rows + bop.pose_rows(_poses(), 2, 8, 0.5))
    lines = p.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    assert lines[1] == "2,7,5,0.9,1.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 1.0,123.4 -50.0 900.0,1.25"
    back = bop.read_bop_results_csv(p)
    assert len(back) == 4 and back[1]["obj_id"] == 8 and back[3]["time"] == 0.5
    assert np.array_equal(back[1]["R"], _poses().R[1]) and back[1]["t"].tolist() == [0.001, 0.2, 1.5]
    assert np.array_equal(back[0]["t"], np.array([123.4, -50.0, 900.0]) / 1000)
    assert bop.check_result_filename(p) == {"method": "sam6d", "dataset": "lmo", "split": "test", "split_type": None}
    with pytest.warns(UserWarning, match="METHOD_DATASET-SPLIT"):
        assert bop.check_result_filename(tmp_path / "results.csv") is None


def test_bop_csv_time_per_image(tmp_path):
    rows = bop.pose_rows(_poses(), 0, 1, 1.0)
    rows[1]["time"] = 2.0
    with pytest.raises(InputError, match="unify_time=True"):
        bop.write_bop_results_csv(tmp_path / "a.csv", rows)
    bop.write_bop_results_csv(tmp_path / "a.csv", rows, unify_time=True)
    assert [r["time"] for r in bop.read_bop_results_csv(tmp_path / "a.csv")] == [2.0, 2.0]
    (tmp_path / "b.csv").write_text("obj,score\n1,2\n")
    with pytest.raises(InputError, match="BOP19 header"):
        bop.read_bop_results_csv(tmp_path / "b.csv")


@pytest.mark.parametrize("name", ["sam6d_lmo-test.json", "sam6d_lmo-test.json.gz"])
def test_coco_detections_round_trip(tmp_path, name):
    dets = _dets()
    recs = bop.detection_records(dets, scene_id=3, image_id=9, time_s=0.25)
    bop.write_coco_detections(tmp_path / name, recs)
    back = bop.read_coco_detections(tmp_path / name)
    assert [r["bbox"] for r in back] == [[0.0, 0.0, 9.0, 20.0], [10.0, 0.0, 9.0, 20.0]]
    assert back[1]["category_id"] == 8 and back[0]["time"] == 0.25 and back[0]["score"] == 0.7
    for r, m in zip(back, dets.masks):
        assert isinstance(r["segmentation"]["counts"], str)
        assert np.array_equal(
            mask_utils.decode({"size": r["segmentation"]["size"], "counts": r["segmentation"]["counts"].encode()}), m
        )
    with pytest.raises(InputError, match="lacks"):
        bop.write_coco_detections(tmp_path / "x.json", [{"scene_id": 0}])


def test_detection_ism_pem_json(tmp_path):
    dets, poses = _dets(), _poses()
    bop.write_detection_ism_json(tmp_path / "detection_ism.json", dets, 0, 0, 0.5)
    raw = json.loads((tmp_path / "detection_ism.json").read_text())
    assert raw[0]["segmentation"]["counts"] == _loop_rle(dets.masks[0]) and raw[0]["category_id"] == 5
    recs = bop.read_detection_ism_json(tmp_path / "detection_ism.json", 30, 40)
    assert np.array_equal(recs[1]["mask"], dets.masks[1]) and np.array_equal(recs[1]["box"], dets.boxes[1])
    d2 = bop.detections_from_records(recs, 30, 40, scene_id=0, image_id=0)
    assert np.array_equal(d2.masks, dets.masks) and d2.object_ids.tolist() == [5, 8] and np.isnan(d2.semantic).all()
    assert len(bop.detections_from_records(recs, 30, 40, image_id=1)) == 0
    with pytest.raises(InputError, match="40x30 image but the observation is 64x48"):
        bop.read_detection_ism_json(tmp_path / "detection_ism.json", 48, 64)
    bop.write_detection_pem_json(tmp_path / "detection_pem.json", poses, dets)
    raw = json.loads((tmp_path / "detection_pem.json").read_text())
    assert raw[0]["t"] == [123.4, -50.0, 900.0] and raw[0]["score"] == 0.9 and raw[1]["R"][0] == [0.0, -1.0, 0.0]
    assert raw[0]["bbox"] == [10.0, 0.0, 9.0, 20.0]  # detection_index 1
    assert raw[1]["bbox"] == [0.0, 0.0, 9.0, 20.0]  # no detection: box of poses.masks[1]
    pem = bop.read_detection_pem_json(tmp_path / "detection_pem.json", 30, 40)
    assert np.allclose(pem[1]["t"], [0.001, 0.2, 1.5], atol=1e-12) and np.array_equal(pem[0]["mask"], dets.masks[1])
