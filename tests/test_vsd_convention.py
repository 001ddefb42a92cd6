"""VSD pixel convention: the BOP toolkit's renders sit 0.5 px up-left of OpenCV pixel centres;
"bop-toolkit" (default for BOP datasets) reproduces that, and scores.json records which one was used."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sam6d.errors import InputError
from sam6d.eval.vsd import pixel_offset, render_distance
from sam6d.types import ObjectModel


def test_unknown_convention_is_an_input_error():
    assert pixel_offset("opencv") == 0.0 and pixel_offset("bop-toolkit") == 0.5
    with pytest.raises(InputError, match="unknown VSD pixel convention 'gl'; use one of opencv, bop-toolkit"):
        pixel_offset("gl")


def test_toolkit_convention_moves_the_silhouette_half_a_pixel_up_left(renderer):
    m = trimesh.creation.box((0.1, 0.08, 0.06))
    obj = ObjectModel(vertices=m.vertices.astype(np.float32), faces=m.faces.astype(np.int64), object_id=1)
    K = np.array([[500.0, 0, 80], [0, 500, 60], [0, 0, 1]])
    shifts = []
    for k in range(12):  # sub-pixel positions: a binary centroid moves in steps
        t = np.array([0.0011 * k - 0.006, 0.0007 * k - 0.004, 0.9])
        centroids = []
        for off in (0.0, 0.5):
            (x0, _, y0, _), dist = render_distance(obj, np.eye(3), t, K, 160, 120, renderer, off)
            ys, xs = np.nonzero(dist > 0)
            centroids.append((xs.mean() + x0, ys.mean() + y0))
        shifts.append(np.subtract(centroids[1], centroids[0]))
    du, dv = np.mean(shifts, axis=0)
    assert du == pytest.approx(-0.5, abs=0.15) and dv == pytest.approx(-0.5, abs=0.15)


def test_score_records_the_convention_default_toolkit_for_bop_datasets(tmp_path):
    from sam6d.data.demo_scene import DemoSceneConfig, make_demo_images, write_bop_scene
    from sam6d.eval.report import score_and_report
    from sam6d.io.bop import write_bop_results_csv
    from sam6d.io.bop_dataset import BopDataset

    cfg = DemoSceneConfig(n_images=1, width=120, height=90, fx=110.0, fy=110.0, seed=3)
    objects, images = make_demo_images(cfg)
    write_bop_scene(tmp_path / "tiny", objects, images)
    rows = [
        {"scene_id": 0, "im_id": 0, "obj_id": g.obj_id, "score": 1.0, "R": g.R, "t": g.t, "time": 1.0}
        for g in images[0].gt
    ]
    csv = write_bop_results_csv(tmp_path / "sam6d_tiny-test.csv", rows)
    ds = BopDataset(tmp_path / "tiny")
    toolkit = score_and_report(ds, csv, metrics=("vsd",), progress=False, out_dir=tmp_path / "a")["summary"]["bop19"]
    opencv = score_and_report(
        ds, csv, metrics=("vsd",), progress=False, out_dir=tmp_path / "b", vsd_convention="opencv"
    )["summary"]["bop19"]
    assert toolkit["vsd_pixel_convention"] == "bop-toolkit" and opencv["vsd_pixel_convention"] == "opencv"
    import json

    assert json.loads((tmp_path / "a" / "scores.json").read_text())["bop19"]["vsd_pixel_convention"] == "bop-toolkit"
    # GT poses against the test depth rendered by sam6d (OpenCV centres): exact in opencv, nearly so shifted
    assert opencv["bop19_average_recall_vsd"] == pytest.approx(1.0)
    assert 0.8 < toolkit["bop19_average_recall_vsd"] <= 1.0
