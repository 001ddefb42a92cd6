"""`sam6d score` rejects unusable result rows as the BOP toolkit's check does, naming the CSV lines."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from sam6d.errors import InputError
from sam6d.eval.result_check import check_result_rows


def _rows(n=4):
    Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    return [
        {
            "scene_id": 1,
            "im_id": i,
            "obj_id": 1 + i % 2,
            "score": 0.9,
            "R": Rz if i % 2 else np.eye(3),
            "t": np.array([0.01 * i, -0.02, 0.8]),
            "time": 1.0,
        }
        for i in range(n)
    ]


def _check(rows, **kw):
    check_result_rows(rows, object_ids=[1, 2], target_images=[(1, i) for i in range(4)], where="'r.csv'", **kw)


def test_good_rows_pass_silently():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _check(_rows())
        _check([])


@pytest.mark.parametrize(
    "field,value,msg",
    [
        ("R", np.full((3, 3), np.nan), "line 4 have NaN or infinite values"),
        ("score", float("nan"), "line 4 have NaN or infinite values"),
        ("t", np.array([0.0, np.inf, 1.0]), "line 4 have NaN or infinite values"),
        ("R", 2 * np.eye(3), r"R of line 4 is not orthonormal \(scaled or not a rotation\)"),
        ("R", np.ones((3, 3)), r"R of line 4 is not orthonormal"),
        ("R", np.diag([1.0, 1, -1]), r"R of line 4 is a reflection \(det -1\)"),
        ("obj_id", 7, r"line 4 have object ids 7 that the dataset has no model for \(objects: 1, 2\)"),
    ],
)
def test_bad_row_is_named_by_its_csv_line(field, value, msg):
    rows = _rows()
    rows[2][field] = value  # row 2 = CSV line 4 (header is line 1)
    with pytest.raises(InputError, match=msg):
        _check(rows)


def test_translations_in_metres_are_caught():
    rows = _rows()
    for r in rows:
        r["t"] = r["t"] / 1000.0  # metres written where BOP wants mm
    with pytest.raises(
        InputError, match="t looks like metres; the BOP19 CSV stores t in millimetres: multiply t by 1000"
    ):
        _check(rows)


def test_rows_of_unknown_scenes_or_images_warn():
    rows = _rows()
    rows[0]["scene_id"] = 9
    rows[3]["im_id"] = 40
    with pytest.warns(UserWarning, match="lines 2, 5 are for scene/image ids that are not targets"):
        _check(rows)


def test_cli_score_prints_one_line_for_a_bad_csv(tmp_path, capsys):
    from sam6d.cli import main
    from sam6d.data.demo_scene import DemoSceneConfig, make_demo_images, write_bop_scene
    from sam6d.io.bop import write_bop_results_csv

    cfg = DemoSceneConfig(n_images=1, width=120, height=90, fx=110.0, fy=110.0, seed=3)
    objects, images = make_demo_images(cfg)
    write_bop_scene(tmp_path / "tiny", objects, images)
    g = images[0].gt[0]
    rows = [{"scene_id": 0, "im_id": 0, "obj_id": g.obj_id, "score": 1.0, "R": -g.R, "t": g.t, "time": 1.0}]
    csv = write_bop_results_csv(tmp_path / "sam6d_tiny-test.csv", rows)
    assert main(["score", "--dataset", str(tmp_path / "tiny"), "--results", str(csv), "--metrics", "mssd"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "R of line 2 is a reflection" in err[0]
