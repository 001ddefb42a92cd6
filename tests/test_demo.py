"""The bundled demo end to end on a pybullet-made scene (one image): its summary line and recall."""

import re


def test_demo_on_a_synth_scene_prints_recall(tmp_path):
    from sam6d.demo import run_demo

    lines = []
    res = run_demo(tmp_path / "demo", n_images=1, scene="synth", echo=lines.append)
    m = re.fullmatch(
        r"demo: instances=(\d+) found=(\d+) mssd_recall=(\d\.\d\d) mean_time_per_image=(\d+\.\d\d)s", lines[-1]
    )
    assert m, lines[-1]
    assert int(m.group(1)) == res["instances"] == 3  # the three objects, all well visible
    assert res["mssd_recall"] >= 2 / 3
    assert (tmp_path / "demo" / "sam6d_demo-test.csv").exists()
    assert (tmp_path / "demo" / "data" / "test_targets_bop19.json").exists()
