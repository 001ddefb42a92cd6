"""All-or-nothing results: `sam6d run` swaps in a whole set of files or leaves the previous one;
an unwritable --out fails before any work; Ctrl-C prints one line and exits 130; a killed cache
write leaves no *.tmp behind for good."""

from __future__ import annotations

import errno
import os
import time

import pytest

from sam6d import SAM6D
from sam6d.cli import main as cli_main
from sam6d.errors import InputError
from sam6d.io import atomic, images
from sam6d.io.result_set import check_output_dir, clean_stale_staging, staged_output
from sam6d.io.results import RUN_FILES


def _snapshot(folder):
    """{relative path: bytes} of every file under ``folder``."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _leftovers(parent):
    return sorted(p.name for p in parent.iterdir() if p.name.endswith(".tmp"))


@pytest.fixture(scope="module")
def run_inputs(tmp_path_factory, tiny_scene):
    from sam6d.io.camera import write_camera
    from sam6d.io.images import write_depth_png, write_rgb
    from sam6d.io.mesh import save_mesh_ply

    objects, img = tiny_scene
    d = tmp_path_factory.mktemp("inputs")
    write_rgb(d / "rgb.png", img.rgb)
    write_depth_png(d / "depth.png", img.depth, depth_scale=0.1)
    write_camera(d / "camera.json", img.K, depth_scale=0.1)
    save_mesh_ply(d / "toolbox.ply", objects[0], units="mm")
    return d


def _argv(d, out):
    return [
        "run",
        "--rgb",
        str(d / "rgb.png"),
        "--depth",
        str(d / "depth.png"),
        "--camera",
        str(d / "camera.json"),
        "--mesh",
        str(d / "toolbox.ply"),
        "--out",
        str(out),
    ]


@pytest.fixture(scope="module")
def first_run(run_inputs, tmp_path_factory):
    """One real run: its output folder and the PipelineResult (replayed by the fault-injection runs)."""
    out = tmp_path_factory.mktemp("runs") / "out"
    seen = {}
    real = SAM6D.run

    def spy(self, obs, templates):
        seen["res"] = real(self, obs, templates)
        return seen["res"]

    SAM6D.run = spy
    try:
        assert cli_main(_argv(run_inputs, out)) == 0
    finally:
        SAM6D.run = real
    return out, seen["res"]


def _replay(monkeypatch, res, tag: float = 0.0):
    """Later runs reuse the first result (with a different time, so the files differ)."""
    from dataclasses import replace

    new = replace(res, timings={**res.timings, "tag": tag})
    monkeypatch.setattr(SAM6D, "run", lambda self, obs, templates: new)


def test_first_run_writes_the_set_and_keeps_the_cache(first_run):
    out, _ = first_run
    assert sorted(p.name for p in out.iterdir() if p.is_file()) == sorted(RUN_FILES)
    assert any((out / "cache").glob("*.npz")) and _leftovers(out.parent) == []


@pytest.mark.parametrize("k", range(len(RUN_FILES)))
def test_a_write_failing_part_way_leaves_the_previous_complete_set(
    first_run, run_inputs, monkeypatch, capsys, fail_write_at, k
):
    out, res = first_run
    before = _snapshot(out)
    _replay(monkeypatch, res, tag=1.0 + k)
    fail_write_at(k, KeyboardInterrupt(), also=[images])  # Ctrl-C (or a kill) during the k-th file
    assert cli_main(_argv(run_inputs, out)) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"sam6d run: interrupted; nothing written to {out} (its previous results, if any, are intact)"]
    assert _snapshot(out) == before and _leftovers(out.parent) == []


def test_a_full_disk_leaves_the_previous_set_and_says_so_in_one_line(
    first_run, run_inputs, monkeypatch, capsys, fail_write_at
):
    out, res = first_run
    before = _snapshot(out)
    _replay(monkeypatch, res, tag=9.0)
    fail_write_at(3, OSError(errno.ENOSPC, "No space left on device"), also=[images])
    assert cli_main(_argv(run_inputs, out)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No space left on device" in err[0] and "keeps its previous results" in err[0]
    assert _snapshot(out) == before and _leftovers(out.parent) == []


def test_a_successful_rerun_replaces_the_whole_set(first_run, run_inputs, monkeypatch):
    out, res = first_run
    before = _snapshot(out)
    _replay(monkeypatch, res, tag=123.0)
    (out / "notes.txt").write_text("mine")  # other files in --out are kept
    assert cli_main(_argv(run_inputs, out)) == 0
    after = _snapshot(out)
    assert after["notes.txt"] == b"mine" and {k for k in after if k.startswith("cache")} == {
        k for k in before if k.startswith("cache")
    }
    changed = {n for n in RUN_FILES if after[n] != before[n]}
    assert {"detection_pem.json", "detections_coco.json", "sam6d_custom-test.csv"} <= changed  # the new time
    assert _leftovers(out.parent) == []


def test_unwritable_or_file_out_fails_before_any_work(run_inputs, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(SAM6D, "from_preset", lambda *a, **k: pytest.fail("built a model before checking --out"))
    (tmp_path / "afile").write_text("x")
    for out, msg in (
        (tmp_path / "afile", "is an existing file, not a folder"),
        (tmp_path / "afile" / "sub", "which is a file"),
    ):
        assert cli_main(_argv(run_inputs, out)) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], err
    ro = tmp_path / "ro"
    ro.mkdir()
    monkeypatch.setattr(os, "access", lambda p, mode: os.fspath(p) != os.fspath(ro))  # root ignores chmod
    with pytest.raises(InputError, match="is not writable; choose another --out"):
        check_output_dir(ro / "out")


def test_staging_of_a_killed_run_is_removed_by_the_next(tmp_path):
    out = tmp_path / "out"
    dead = tmp_path / f".out.sam6d-{2**22 + 17}-abc.tmp"  # no such pid
    live = tmp_path / f".out.sam6d-{os.getpid()}-abc.tmp"
    dead.mkdir()
    live.mkdir()
    assert clean_stale_staging(out) == [dead] and live.exists()
    with staged_output(out, ["a.txt"]) as stage:
        (stage / "a.txt").write_text("new")
    assert (out / "a.txt").read_text() == "new"


def test_cache_folder_drops_tmp_files_of_killed_writes(tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    old = cache / ".obj-1234.npz.x1y2.tmp"
    fresh = cache / ".obj-5678.npz.a1b2.tmp"  # a write in progress elsewhere
    old.write_bytes(b"partial")
    fresh.write_bytes(b"partial")
    os.utime(old, (time.time() - 3600, time.time() - 3600))
    assert atomic.clean_stale_tmp(cache) == [old] and fresh.exists() and not old.exists()


def test_onboarding_cleans_the_cache_folder(tmp_path, builtin_model, tiny_scene):
    objects, _ = tiny_scene
    cache = tmp_path / "cache"
    cache.mkdir()
    stale = cache / f".{objects[0].label}-deadbeef.npz.zz.tmp"
    stale.write_bytes(b"partial")
    os.utime(stale, (time.time() - 3600, time.time() - 3600))
    builtin_model.onboard(objects[0], cache_dir=cache)
    assert not stale.exists() and len(list(cache.glob("*.npz"))) == 1


def test_a_symlinked_out_keeps_its_link(tmp_path):
    real, link = tmp_path / "real", tmp_path / "link"
    real.mkdir()
    (real / "a.txt").write_text("old")
    (real / "keep.txt").write_text("mine")
    link.symlink_to(real)
    with staged_output(link, ["a.txt"]) as stage:
        (stage / "a.txt").write_text("new")
    assert link.is_symlink() and (link / "a.txt").read_text() == "new" and (real / "keep.txt").read_text() == "mine"
    assert _leftovers(tmp_path) == []
