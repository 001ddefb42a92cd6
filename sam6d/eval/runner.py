"""Run the pipeline over a BOP dataset with resume and an optional process pool over scenes, then
score it (``sam6d.eval.report``).

    paths = run_dataset(BopDataset("/data/lmo"), "out/lmo", preset="builtin", workers=2)

Every finished image is appended as one JSON line to ``OUT/journal/scene_<id:06d>.jsonl`` (its pose
rows, t in metres, and COCO detection records), so a rerun skips finished images and a process
pool over scenes needs no coordination. The merged outputs are ``OUT/<method>_<dataset>-<split>.csv``
(BOP19) and ``OUT/<method>_<dataset>-<split>_detections.json`` (BOP22 COCO).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.bop_dataset import BopDataset
from .report import score_and_report

__all__ = ["run_dataset", "read_journal", "result_name", "score_and_report"]

_JOURNAL_VERSION = 1


def result_name(method: str, dataset: BopDataset) -> str:
    """BOP result stem ``METHOD_DATASET-SPLIT`` ('_' and '-' in the parts would break BOP's parser)."""
    clean = lambda s: str(s).replace("_", "").replace("-", "")  # noqa: E731
    return f"{clean(method)}_{clean(dataset.name)}-{clean(dataset.split_dir.name)}"


def _journal_dir(out_dir: Path) -> Path:
    return out_dir / "journal"


def _journal_path(out_dir: Path, scene_id: int) -> Path:
    return _journal_dir(out_dir) / f"scene_{scene_id:06d}.jsonl"


def read_journal(path: Path) -> dict[tuple[int, int], dict]:
    """Finished images of one journal file -> {(scene_id, im_id): entry}; a torn last line is ignored."""
    done: dict[tuple[int, int], dict] = {}
    if not path.is_file():
        return done
    for line in path.read_text().splitlines():
        try:
            e = json.loads(line)
            done[(int(e["scene_id"]), int(e["im_id"]))] = e
        except (ValueError, KeyError, TypeError):
            continue  # an interrupted write; that image is redone
    return done


def _append(path: Path, entry: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "ab+") as f:
        if f.seek(0, os.SEEK_END) > 0:
            f.seek(-1, os.SEEK_END)
            if f.read(1) != b"\n":
                f.write(b"\n")  # seal a torn line left by an interruption
        f.write((json.dumps(entry) + "\n").encode())
        f.flush()
        os.fsync(f.fileno())


def _check_run_record(out_dir: Path, record: dict) -> None:
    """Refuse to resume a journal made with another preset/method/dataset."""
    from ..io.atomic import atomic_write_json

    p = _journal_dir(out_dir) / "run.json"
    if p.is_file():
        old = json.loads(p.read_text())
        diff = {k: (old.get(k), v) for k, v in record.items() if old.get(k) != v}
        if diff:
            raise InputError(
                f"'{out_dir}' holds results of another run ({diff}); use a new --out folder or "
                f"delete '{_journal_dir(out_dir)}' to start over"
            )
    else:
        atomic_write_json(p, record, indent=1)


def _work(dataset: BopDataset) -> dict[int, list[tuple[int, list[int]]]]:
    """{scene_id: [(im_id, [obj_ids to look for]), ...]} from the targets."""
    per_image: dict[tuple[int, int], set[int]] = {}
    for t in dataset.targets():
        per_image.setdefault((t.scene_id, t.im_id), set()).add(t.obj_id)
    work: dict[int, list[tuple[int, list[int]]]] = {}
    for (s, i), objs in sorted(per_image.items()):
        work.setdefault(s, []).append((i, sorted(objs)))
    return work


def _todo(out_dir: Path, work: dict) -> list[tuple[int, int, list[int]]]:
    """The (scene_id, im_id, obj_ids) of ``work`` that no journal holds yet."""
    todo = []
    for s, items in sorted(work.items()):
        done = read_journal(_journal_path(out_dir, s))
        todo += [(s, i, objs) for i, objs in items if (s, i) not in done]
    return todo


def _needed(todo: list[tuple[int, int, list[int]]]) -> list[int]:
    return sorted({o for _, _, objs in todo for o in objs})


def _onboard(model, dataset: BopDataset, obj_ids: list[int], cache: Path, progress: bool) -> dict:
    from tqdm import tqdm

    return {
        o: model.onboard(dataset.object_model(o), cache_dir=cache)
        for o in tqdm(obj_ids, desc="onboarding", disable=not progress)
    }


def _run_image(model, dataset: BopDataset, templates: dict, scene_id: int, im_id: int, obj_ids: list[int]) -> dict:
    from ..io.results import frame_records

    t0 = time.perf_counter()
    obs = dataset.image(scene_id, im_id).observation()
    res = model.run(obs, [templates[o] for o in obj_ids])
    dt = time.perf_counter() - t0  # whole image: reading + all stages (onboarding excluded)
    poses, dets = frame_records(res, scene_id, im_id, dt)
    rows = [
        {"obj_id": r["obj_id"], "score": r["score"], "R": r["R"].ravel().tolist(), "t": r["t"].tolist()} for r in poses
    ]
    return {"v": _JOURNAL_VERSION, "scene_id": scene_id, "im_id": im_id, "time": dt, "poses": rows, "detections": dets}


def _run_scenes(
    dataset: BopDataset,
    out_dir: Path,
    preset: str,
    work: dict,
    progress: bool,
    model=None,
    templates: dict | None = None,
    n_threads: int | None = None,
    overrides: dict | None = None,
    settings: list[str] | None = None,
) -> int:
    """Run the unfinished images of ``work``; returns how many images were run."""
    from tqdm import tqdm

    from ..pipeline import SAM6D

    if n_threads:
        import torch

        torch.set_num_threads(n_threads)
    todo = _todo(out_dir, work)
    if not todo:
        return 0
    model = model or SAM6D.from_preset(preset, settings=settings, **(overrides or {}))
    if templates is None:
        templates = _onboard(model, dataset, _needed(todo), out_dir / "cache", progress=False)
    for s, i, objs in tqdm(todo, desc="images", disable=not progress, unit="img"):
        _append(_journal_path(out_dir, s), _run_image(model, dataset, templates, s, i, objs))
    return len(todo)


def _worker(
    root: str,
    split: str,
    split_type: str | None,
    out_dir: str,
    preset: str,
    work: dict,
    n_threads: int,
    overrides: dict | None,
    settings: list[str] | None = None,
) -> int:
    """Process-pool entry: its own dataset reader, pipeline and journal (one per scene)."""
    ds = BopDataset(root, split, split_type)
    return _run_scenes(
        ds, Path(out_dir), preset, work, progress=False, n_threads=n_threads, overrides=overrides, settings=settings
    )


def _merge(
    dataset: BopDataset, out_dir: Path, work: dict, method: str, write_dir: Path | None = None
) -> tuple[Path, Path, int]:
    """The journals of ``out_dir`` -> the BOP19 CSV and COCO JSON in ``write_dir`` (default ``out_dir``)."""
    from ..io.bop import write_bop_results_csv, write_coco_detections

    write_dir = out_dir if write_dir is None else write_dir
    rows, dets, n = [], [], 0
    for s in sorted(work):
        done = read_journal(_journal_path(out_dir, s))
        for i, _ in work[s]:
            if (s, i) not in done:
                raise InputError(f"scene {s} image {i} was not processed (a worker failed?); rerun to resume")
            e = done[(s, i)]
            n += 1
            rows += [
                {
                    "scene_id": s,
                    "im_id": i,
                    "obj_id": r["obj_id"],
                    "score": r["score"],
                    "R": np.asarray(r["R"], np.float64).reshape(3, 3),
                    "t": np.asarray(r["t"], np.float64),
                    "time": e["time"],
                }
                for r in e["poses"]
            ]
            dets += e["detections"]
    stem = result_name(method, dataset)
    csv = write_bop_results_csv(write_dir / f"{stem}.csv", rows)
    det = write_coco_detections(write_dir / f"{stem}_detections.json", dets)
    return csv, det, n


def run_dataset(
    dataset: BopDataset | str | Path,
    out_dir: str | Path,
    preset: str = "builtin",
    objects: list[int] | None = None,
    method: str = "sam6d",
    scenes: list[int] | None = None,
    workers: int = 1,
    progress: bool = True,
    score: bool = True,
    metrics: tuple[str, ...] = ("vsd", "mssd", "mspd"),
    overrides: dict | None = None,
    vsd_convention: str | None = None,
    settings: list[str] | None = None,
    min_score: float | None = 0.0,
) -> dict:
    """Onboard the target objects once (cache OUT/cache), run every unfinished target image, merge the
    journals into the BOP19 CSV and COCO JSON, then score them. ``overrides`` are PipelineConfig
    fields (e.g. ``{"device": "cuda"}``), ``settings`` dotted settings (``["pose.keep_per_object=4"]``,
    see ``sam6d.config.apply_settings``); a rerun in the same ``out_dir`` must use the same ones.

    ``min_score``: the results hold every pose the pipeline returns with at least this score (the
    BOP protocol ranks all estimates by score and counts the top ones per object, so a pose under
    the display threshold can still be right); None keeps the preset's ``pose_threshold``; a
    ``pose_threshold=`` in ``settings`` overrides both.

    Returns {"csv", "detections", "scores", "report", "plots", "n_images", "n_run", "seconds"}.
    """
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from tqdm import tqdm

    from ..pipeline import SAM6D

    ds = dataset if isinstance(dataset, BopDataset) else BopDataset(dataset)
    from ..io.result_set import check_output_dir

    out = Path(out_dir)
    check_output_dir(out)  # before any work: an unwritable --out fails at once
    objects, scenes = (list(objects) if objects else None), (list(scenes) if scenes else None)  # empty = all
    if objects:
        missing = sorted(set(objects) - set(ds.models))
        if missing:
            raise InputError(
                f"objects {missing} are not in {ds.root}/models/models_info.json (objects: {sorted(ds.models)})"
            )
    if min_score is not None:  # a pose_threshold= in settings still wins: settings apply last
        overrides = {"pose_threshold": float(min_score), **(overrides or {})}
    view = ds.restrict(objects, scenes)
    work = _work(view)
    if not work:
        raise InputError(
            f"no target images in {ds.split_dir} for objects={objects} scenes={scenes}; "
            "check --objects / the targets file"
        )
    record = {
        "version": _JOURNAL_VERSION,
        "preset": preset,
        "method": method,
        "dataset": str(ds.root),
        "split": ds.split_dir.name,
        "overrides": repr(sorted((overrides or {}).items())),
    }
    if settings:
        record["settings"] = list(settings)
    _check_run_record(out, record)
    t0 = time.perf_counter()
    todo = _todo(out, work)
    n_run = 0
    if todo:
        model = SAM6D.from_preset(preset, settings=settings, **(overrides or {}))
        templates = _onboard(model, ds, _needed(todo), out / "cache", progress)  # once, before any worker starts
        pending = {s: work[s] for s in sorted({s for s, _, _ in todo})}
        workers = max(1, min(int(workers), len(pending)))
        if workers == 1:
            n_run = _run_scenes(ds, out, preset, pending, progress, model=model, templates=templates)
            # (workers > 1: each worker builds its own pipeline and loads the templates from the cache)
        else:
            threads = max(1, (os.cpu_count() or 1) // workers)
            with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
                futs = [
                    pool.submit(
                        _worker,
                        str(ds.root),
                        ds.split,
                        ds.split_type,
                        str(out),
                        preset,
                        {s: items},
                        threads,
                        overrides,
                        settings,
                    )
                    for s, items in pending.items()
                ]
                for f in tqdm(futs, desc="scenes", disable=not progress):
                    n_run += f.result()
    run_s = time.perf_counter() - t0
    # the result files (CSV, COCO JSON, scores, report, plots) are swapped in as one set
    from ..io.result_set import staged_output

    stem = result_name(method, ds)
    names = [
        f"{stem}.csv",
        f"{stem}_detections.json",
        "scores.json",
        "report.md",
        *(f"recall_{m}.png" for m in ("vsd", "mssd", "mspd")),
    ]
    scored: dict = {}
    with staged_output(out, names) as stage:
        csv, det, n = _merge(ds, out, work, method, stage)
        if score:
            scored = score_and_report(
                view, csv, det, stage, metrics=metrics, progress=progress, vsd_convention=vsd_convention
            )
    final = lambda p: out / Path(p).name  # noqa: E731
    paths = {"csv": final(csv), "detections": final(det), "n_images": n, "n_run": n_run, "seconds": run_s}
    if score:
        paths.update(
            scores=final(scored["scores"]),
            report=final(scored["report"]),
            plots=[final(p) for p in scored["plots"]],
            summary=scored["summary"],
        )
    return paths


# ---------------------------------------------------------------------------- scoring and report
