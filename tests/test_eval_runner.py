"""Dataset runner: journal resume, identical results from a process pool, report and plots."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from sam6d.errors import InputError
from sam6d.eval.report import _plot_curve, _report_md
from sam6d.eval.runner import read_journal, run_dataset
from sam6d.io.bop import read_bop_results_csv, read_coco_detections
from sam6d.io.bop_dataset import BopDataset
from sam6d.onboarding.templates import OnboardingConfig

FAST = {"onboarding": OnboardingConfig(image_size=128)}  # small templates: seconds, not minutes
# the runner's mechanics on 160x120 images: the segment-based preset poses the small mug in both
# scenes (the default scene-level preset finds it in one: its accuracy is benchmarked elsewhere)
PRESET = "builtin-segments"


@pytest.fixture(scope="module")
def two_scenes(tmp_path_factory):
    """2 scenes x 1 image (160x120), objects 1 and 2, targets = gt with visib >= 0.1."""
    from sam6d.data.demo_scene import DemoSceneConfig, make_demo_images, write_bop_scene

    root = tmp_path_factory.mktemp("bop") / "two"
    for s in range(2):
        objs, ims = make_demo_images(
            DemoSceneConfig(
                n_images=1, width=160, height=120, fx=143, fy=143, n_distractors=1, instances=(1, 2), seed=s
            )
        )
        write_bop_scene(root, objs, ims, scene_id=s)
    return root


@pytest.fixture(scope="module")
def first_run(two_scenes, tmp_path_factory):
    out = tmp_path_factory.mktemp("run1")
    paths = run_dataset(two_scenes, out, objects=[2], progress=False, score=False, overrides=FAST, preset=PRESET)
    return out, paths


def _rows_wo_time(csv):
    return sorted(
        (r["scene_id"], r["im_id"], r["obj_id"], r["score"], tuple(r["R"].ravel()), tuple(r["t"]))
        for r in read_bop_results_csv(csv)
    )


def test_outputs_and_per_image_time(first_run):
    out, paths = first_run
    assert paths["n_images"] == 2 and paths["n_run"] == 2
    assert paths["csv"].name == "sam6d_two-test.csv"
    assert paths["detections"].name == "sam6d_two-test_detections.json"
    rows = read_bop_results_csv(paths["csv"])
    assert rows and {r["obj_id"] for r in rows} == {2}  # only the requested object
    assert {r["scene_id"] for r in rows} == {0, 1}
    for s in (0, 1):
        times = {r["time"] for r in rows if r["scene_id"] == s}
        assert len(times) == 1 and 0 < times.pop() < 120  # one time per image
        entry = read_journal(out / "journal" / f"scene_{s:06d}.jsonl")[(s, 0)]
        assert len(entry["poses"]) == sum(r["scene_id"] == s for r in rows)
    dets = read_coco_detections(paths["detections"])
    assert len(dets) == sum(
        len(read_journal(out / "journal" / f"scene_{s:06d}.jsonl")[(s, 0)]["detections"]) for s in (0, 1)
    )
    assert all(d["category_id"] == 2 for d in dets)
    # translations come back in metres: the demo camera is 0.6-0.75 m from the table
    assert all(0.3 < r["t"][2] < 1.2 for r in rows)


def test_resume_skips_finished_images(first_run, two_scenes, tmp_path):
    out, paths = first_run
    run = tmp_path / "resume"
    shutil.copytree(out, run)
    csv_before = paths["csv"].read_text()
    again = run_dataset(two_scenes, run, objects=[2], progress=False, score=False, overrides=FAST, preset=PRESET)
    assert again["n_run"] == 0 and again["csv"].read_text() == csv_before  # times kept from the journal
    # an interrupted run: scene 1 lost its line, and a torn half line was left behind
    j1 = run / "journal" / "scene_000001.jsonl"
    j1.write_text('{"scene_id": 1, "im_')
    third = run_dataset(two_scenes, run, objects=[2], progress=False, score=False, overrides=FAST, preset=PRESET)
    assert third["n_run"] == 1
    assert list(read_journal(j1)) == [(1, 0)]
    assert _rows_wo_time(third["csv"]) == _rows_wo_time(paths["csv"])
    with pytest.raises(InputError, match="another run"):
        run_dataset(
            two_scenes, run, objects=[2], preset="builtin", method="other", progress=False, score=False, overrides=FAST
        )


def test_finished_run_builds_no_pipeline(first_run, two_scenes, tmp_path, monkeypatch):
    from sam6d.pipeline import SAM6D

    out, paths = first_run
    run = tmp_path / "done"
    shutil.copytree(out, run)

    def refuse(*a, **k):
        raise AssertionError("nothing is left to run: the pipeline must not be built")

    monkeypatch.setattr(SAM6D, "from_preset", staticmethod(refuse))
    again = run_dataset(
        two_scenes, run, objects=[2], scenes=[], progress=False, score=False, overrides=FAST, preset=PRESET
    )
    assert again["n_run"] == 0 and again["n_images"] == 2  # empty scenes = all scenes
    assert again["csv"].read_text() == paths["csv"].read_text()
    one = run_dataset(
        two_scenes, run, objects=[2], scenes=[1], progress=False, score=False, overrides=FAST, preset=PRESET
    )
    assert one["n_images"] == 1 and {r["scene_id"] for r in read_bop_results_csv(one["csv"])} == {1}


@pytest.mark.parametrize("k", [0, 1])
def test_merge_killed_part_way_leaves_the_previous_set(first_run, two_scenes, tmp_path, fail_write_at, k):
    """Ctrl-C while the CSV (k=0) or the COCO JSON (k=1) is written: the old CSV + JSON pair stays."""
    out, paths = first_run
    run = tmp_path / "killed"
    shutil.copytree(out, run)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    fail_write_at(k, KeyboardInterrupt())
    with pytest.raises(KeyboardInterrupt):
        run_dataset(two_scenes, run, objects=[2], progress=False, score=False, overrides=FAST, preset=PRESET)
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before
    assert (run / "journal").is_dir() and not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_process_pool_matches_single_process(first_run, two_scenes, tmp_path):
    _, paths = first_run
    pooled = run_dataset(
        two_scenes,
        tmp_path / "pool",
        objects=[2],
        workers=2,
        progress=False,
        score=False,
        preset=PRESET,
        overrides=FAST,
    )
    assert pooled["n_run"] == 2
    assert (tmp_path / "pool" / "journal" / "scene_000000.jsonl").is_file()
    assert (tmp_path / "pool" / "journal" / "scene_000001.jsonl").is_file()
    # the same poses; floats to within rounding (a worker's thread count / CPU kernels move last bits)
    mine, theirs = _rows_wo_time(pooled["csv"]), _rows_wo_time(paths["csv"])
    assert [r[:3] for r in mine] == [r[:3] for r in theirs]
    assert np.allclose(
        [(r[3], *r[4], *r[5]) for r in mine], [(r[3], *r[4], *r[5]) for r in theirs], rtol=1e-5, atol=1e-6
    )
    a, b = read_coco_detections(paths["detections"]), read_coco_detections(pooled["detections"])
    strip = lambda ds: [{k: v for k, v in d.items() if k not in ("time", "score")} for d in ds]  # noqa: E731
    assert strip(a) == strip(b)
    assert np.allclose([d["score"] for d in a], [d["score"] for d in b], rtol=1e-5, atol=1e-6)


def test_unknown_object_is_refused(two_scenes, tmp_path):
    with pytest.raises(InputError, match=r"objects \[9\]"):
        run_dataset(two_scenes, tmp_path, objects=[9], progress=False, score=False, preset=PRESET)


def test_report_table_and_plot(two_scenes, tmp_path):
    import cv2

    scores = {
        "bop19": {
            "bop19_average_recall": 0.5,
            "bop19_average_recall_vsd": 0.25,
            "bop19_average_recall_mssd": 0.75,
            "bop19_average_recall_mspd": 0.5,
            "bop19_average_time_per_image": 1.5,
            "per_object": {2: {"recall_vsd": 0.25, "recall_mssd": 0.75, "recall_mspd": 0.5}},
        },
        "coco": {"segm": {"mAP": 0.125}, "bbox": {"mAP": 0.375, "AP50": 0.5, "AP75": 0.25}},
    }
    md = _report_md(BopDataset(two_scenes), scores, tmp_path / "sam6d_two-test.csv")
    assert "| 2 | 0.250 | 0.750 | 0.500 | 0.500 | - |" in md
    assert "| **all** | 0.250 | 0.750 | 0.500 | 0.500 | 0.125 |" in md
    assert "Box mAP@[.5:.95] 0.375" in md
    p = _plot_curve(tmp_path / "r.png", "MSSD", np.linspace(0.05, 0.5, 10), np.linspace(0, 1, 10), "x")
    img = cv2.imread(str(p))
    assert img.shape == (360, 480, 3)
    blue = (img[:, :, 0] > 150) & (img[:, :, 2] < 80)  # the curve (BGR 200, 60, 20)
    ys, xs = np.nonzero(blue)
    # recall 0 at the left end (bottom, y = 310), 1 at the right end (top, y = 50)
    assert ys[xs < 60].max() == pytest.approx(313, abs=4) and ys[xs > 420].min() == pytest.approx(47, abs=4)


def test_scored_run_writes_scores_report_plots(first_run, two_scenes, tmp_path):
    pytest.importorskip("sam6d.eval.bop_scoring")
    out = tmp_path / "scored"
    shutil.copytree(first_run[0], out)
    p = run_dataset(
        two_scenes, out, objects=[2], progress=False, metrics=("mssd", "mspd"), overrides=FAST, preset=PRESET
    )
    assert p["n_run"] == 0
    s = json.loads((out / "scores.json").read_text())
    bop = s["bop19"]
    assert set(bop["per_object"]) == {"2"}  # scoring restricted to the evaluated object
    assert 0.0 <= bop["bop19_average_recall"] <= 1.0
    assert bop["bop19_average_recall"] == pytest.approx(
        (bop["bop19_average_recall_mssd"] + bop["bop19_average_recall_mspd"]) / 2
    )
    assert "| **all** |" in (out / "report.md").read_text()
    assert sorted(x.name for x in p["plots"]) == ["recall_mspd.png", "recall_mssd.png"]


def test_results_hold_every_returned_pose_unless_a_threshold_is_asked_for(first_run, two_scenes, tmp_path):
    _, paths = first_run  # default min_score=0: every pose the pipeline returns
    every = read_bop_results_csv(paths["csv"])
    assert len(every) > 0

    def run(name, **kw):
        p = run_dataset(
            two_scenes, tmp_path / name, objects=[2], progress=False, score=False, overrides=FAST, preset=PRESET, **kw
        )
        return read_bop_results_csv(p["csv"])

    cut = min(float(r["score"]) for r in every) + 1e-6  # drops the lowest-scored pose
    kept = run("min", min_score=cut)
    assert 0 < len(kept) < len(every) and all(float(r["score"]) >= cut for r in kept)
    # a pose_threshold in the settings is honoured as it is: scores never reach 1.5
    assert run("thr", settings=["pose_threshold=1.5"]) == []
