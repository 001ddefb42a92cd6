"""``sam6d synth``, ``sam6d eval`` and ``sam6d score``: BOP datasets made, run and scored."""

from __future__ import annotations

import time
from pathlib import Path

from .common import _load_objects, _settings, check_device, settings_options


def _add_synth_parser(sub) -> None:
    """``sam6d synth``: physics-based cluttered BOP scenes of the given meshes."""
    s = sub.add_parser("synth", help="make physics-based cluttered RGB-D scenes with ground truth in BOP format")
    s.add_argument(
        "--meshes",
        nargs="+",
        type=Path,
        default=None,
        help="object meshes (ids 1..N in order); default with --preset: the preset's objects",
    )
    s.add_argument(
        "--preset",
        default=None,
        help="scene preset (sam6d.data.synth_presets): lmo-like, tless-like, "
        "ycbv-like, dense-pile; options given below override it",
    )
    s.add_argument("--out", type=Path, required=True, help="output dataset folder")
    s.add_argument("--units", default="mm", choices=["mm", "m"], help="unit of the mesh files (default: mm)")
    s.add_argument("--scenes", type=int, default=None, help="number of scenes (default 1)")
    s.add_argument("--images-per-scene", type=int, default=None, help="camera views per scene (default 4)")
    s.add_argument("--distractors", type=int, default=None, help="procedural distractors per scene (default 3)")
    s.add_argument("--instances", type=int, default=None, help="copies of each object per scene (default 1)")
    s.add_argument("--width", type=int, default=None, help="(default 640)")
    s.add_argument("--height", type=int, default=None, help="(default 480)")
    s.add_argument("--seed", type=int, default=None, help="(default 0)")
    s.add_argument("--noise", action="store_true", help="sensor-like depth noise and dropouts, RGB noise")
    s.add_argument(
        "--scene-ids",
        type=int,
        nargs="+",
        default=None,
        help="make only these scenes of range(--scenes) (split a run across processes)",
    )


def cmd_synth(args) -> int:
    from dataclasses import replace

    from ..data.synth import SynthConfig, synthesize
    from ..errors import InputError

    given = {
        k: v
        for k, v in (
            ("n_scenes", args.scenes),
            ("images_per_scene", args.images_per_scene),
            ("n_distractors", args.distractors),
            ("instances_per_object", args.instances),
            ("width", args.width),
            ("height", args.height),
            ("seed", args.seed),
        )
        if v is not None
    }
    given.update({"noise": True} if args.noise else {})
    given["scene_ids"] = tuple(args.scene_ids) if args.scene_ids else None
    if args.preset is None and not args.meshes:
        raise InputError("sam6d synth needs --meshes (object mesh files) or --preset (e.g. --preset lmo-like)")
    if args.preset is not None:
        from ..data.synth_presets import preset_objects, synth_preset

        base = synth_preset(args.preset, n_scenes=1, images_per_scene=4)
        objects = _load_objects(args.meshes, args.units) if args.meshes else preset_objects(args.preset)
    else:
        base, objects = SynthConfig(), _load_objects(args.meshes, args.units)
    cfg = replace(base, **given)
    t0 = time.perf_counter()
    out = synthesize(objects, args.out, cfg)
    n = len(cfg.scene_ids or range(cfg.n_scenes)) * cfg.images_per_scene
    print(f"{n} images in {time.perf_counter() - t0:.1f}s -> {out}/")
    return 0


def _scoring_options(s) -> None:
    """--metrics and --vsd-convention, shared by ``sam6d eval`` and ``sam6d score``."""
    s.add_argument("--metrics", nargs="+", default=["vsd", "mssd", "mspd"], choices=["vsd", "mssd", "mspd"])
    s.add_argument(
        "--vsd-convention",
        default=None,
        choices=["bop-toolkit", "opencv"],
        help="pixel convention of VSD's renders (default bop-toolkit: AR_VSD as the BOP toolkit and "
        "leaderboard compute it; opencv: pixel centres at integers)",
    )


def _add_eval_parsers(sub) -> None:
    """``sam6d eval`` (run + score a BOP dataset) and ``sam6d score`` (score existing result files)."""
    s = sub.add_parser(
        "eval", help="run the pipeline over a BOP dataset (resumable), write BOP19 CSV + COCO JSON, score them"
    )
    s.add_argument("--dataset", type=Path, required=True, help="BOP dataset root (holds models/ and <split>/)")
    s.add_argument("--split", default="test")
    s.add_argument("--split-type", default=None, help="e.g. 'primesense' for test_primesense/")
    s.add_argument("--out", type=Path, required=True, help="output folder (rerun with the same one to resume)")
    s.add_argument("--preset", default="builtin")
    s.add_argument("--device", default=None, help="torch device, e.g. cpu or cuda (default: the preset's)")
    s.add_argument("--objects", type=int, nargs="+", default=None, help="evaluate only these object ids")
    s.add_argument("--scenes", type=int, nargs="+", default=None, help="only these scene ids")
    s.add_argument("--workers", type=int, default=1, help="processes, split over scenes (default 1)")
    s.add_argument("--method", default="sam6d", help="METHOD part of the result file name")
    s.add_argument(
        "--min-score",
        type=float,
        default=0.0,
        help="write every pose with at least this score (default 0: all the pipeline returns; BOP ranks them "
        "by score); --set pose_threshold=X applies the display threshold X instead",
    )
    _scoring_options(s)
    s.add_argument("--no-score", action="store_true", help="only write the result files")
    settings_options(s)
    s = sub.add_parser("score", help="score a BOP19 results CSV (and COCO detections) against a BOP dataset")
    s.add_argument("--dataset", type=Path, required=True)
    s.add_argument("--split", default="test")
    s.add_argument("--split-type", default=None)
    s.add_argument("--results", type=Path, required=True, help="BOP19 CSV (METHOD_DATASET-SPLIT.csv)")
    s.add_argument("--detections", type=Path, default=None, help="BOP22 COCO detections JSON")
    s.add_argument("--out", type=Path, default=None, help="folder for scores.json/report.md (default: CSV's)")
    _scoring_options(s)


def _print_scores(paths: dict) -> None:
    bop = paths["summary"]["bop19"]
    names = [
        ("AR_VSD", "bop19_average_recall_vsd"),
        ("AR_MSSD", "bop19_average_recall_mssd"),
        ("AR_MSPD", "bop19_average_recall_mspd"),
        ("AR", "bop19_average_recall"),
    ]
    print(" ".join(f"{n}={bop[k]:.4f}" for n, k in names if bop.get(k) is not None))
    for ann, c in (paths["summary"].get("coco") or {}).items():
        v = c.get("mAP", c.get("map"))
        if v is not None:
            print(f"mAP_{ann}={v:.4f}")
    print(f"scores -> {paths['scores']}, report -> {paths['report']}")


def cmd_eval(args) -> int:
    from ..eval.runner import run_dataset
    from ..io.bop_dataset import BopDataset

    ds = BopDataset(args.dataset, args.split, args.split_type)
    paths = run_dataset(
        ds,
        args.out,
        preset=args.preset,
        objects=args.objects,
        method=args.method,
        scenes=args.scenes,
        workers=args.workers,
        score=not args.no_score,
        metrics=tuple(args.metrics),
        overrides={"device": check_device(args.device)} if args.device else None,
        vsd_convention=args.vsd_convention,
        settings=_settings(args) or None,
        min_score=args.min_score,
    )
    print(
        f"{paths['n_images']} images ({paths['n_run']} run now, {paths['seconds']:.1f}s) -> {paths['csv']}, "
        f"{paths['detections']}"
    )
    if not args.no_score:
        _print_scores(paths)
    return 0


def cmd_score(args) -> int:
    from ..eval.report import score_and_report
    from ..io.bop import check_result_filename
    from ..io.bop_dataset import BopDataset

    check_result_filename(args.results)
    ds = BopDataset(args.dataset, args.split, args.split_type)
    paths = score_and_report(
        ds, args.results, args.detections, args.out, metrics=tuple(args.metrics), vsd_convention=args.vsd_convention
    )
    _print_scores(paths)
    return 0
