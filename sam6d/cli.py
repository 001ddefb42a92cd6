"""The ``sam6d`` command: onboard, run, demo.

Errors in the input print one line naming the problem and the fix, and exit with status 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .training.cli import _add_train_parser, cmd_train  # light: argparse only until run


def stage_options(s) -> None:
    """--segmenter/--descriptor/--pose/--refiner (help from the backend registries), --set, --config, --plugin."""
    from .stages import REGISTRIES

    for stage, reg in REGISTRIES.items():
        s.add_argument(
            f"--{stage}",
            default=None,
            metavar="NAME",
            help=f"override the preset's {reg.kind}: {reg.describe()}" + ("; none" if stage == "refiner" else ""),
        )
    s.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any pipeline setting, e.g. --set pose.keep_per_object=4 --set detection_threshold=0.5 "
        "--set ism.nms_iou=0.25 (repeatable; see docs/ARCHITECTURE.md)",
    )
    s.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="settings from a JSON or TOML file (applied before --set)",
    )
    s.add_argument(
        "--plugin",
        action="append",
        default=[],
        metavar="MODULE",
        help="import MODULE first (it registers more backends); repeatable",
    )


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sam6d", description="Zero-shot 6D object pose estimation (SAM-6D).")
    sub = p.add_subparsers(dest="command", required=True)

    def common(s):
        s.add_argument("--preset", default="builtin", help="pipeline preset (default: builtin, offline, no weights)")
        s.add_argument("--units", default="mm", choices=["mm", "m"], help="unit of the mesh files (default: mm)")
        s.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
        s.add_argument(
            "--weights-dir",
            default=None,
            help="folder with checkpoints for presets that need them (default: $SAM6D_WEIGHTS "
            "or ~/.cache/sam6d/weights)",
        )
        s.add_argument(
            "--precision",
            default="float32",
            choices=["float32", "bfloat16", "float16", "auto"],
            help="network precision of weight-based backends (default: float32; auto = bfloat16 "
            "where the device computes it natively, else float32)",
        )
        stage_options(s)

    s = sub.add_parser("onboard", help="render and describe object templates, cache them")
    s.add_argument("mesh", nargs="+", metavar="PATH[:ID]", help="object meshes, optionally PATH:ID (see run --mesh)")
    s.add_argument("--out", type=Path, required=True, help="template cache directory")
    s.add_argument("--object-id", type=int, action="append", default=None, help="object id of each mesh, in order")
    common(s)

    s = sub.add_parser("run", help="find and pose objects in one RGB-D image")
    s.add_argument("--rgb", type=Path, required=True)
    s.add_argument("--depth", type=Path, required=True, help="16-bit png (BOP units, see --depth-scale) or .npy metres")
    s.add_argument(
        "--camera",
        type=Path,
        required=True,
        help='camera.json {"cam_K": [...], "depth_scale": s} or BOP scene_camera.json',
    )
    s.add_argument("--image-id", type=int, default=None, help="entry of a BOP scene_camera.json")
    s.add_argument("--depth-scale", type=float, default=None, help="override the camera file's depth_scale")
    s.add_argument(
        "--mesh",
        action="append",
        required=True,
        metavar="PATH[:ID]",
        help="object mesh, optionally with its object id (obj_000005.ply:5); repeat for more objects. "
        "Default id: the number of a BOP file name (obj_000005.ply -> 5), else the next free one",
    )
    s.add_argument(
        "--object-id",
        type=int,
        action="append",
        default=None,
        help="object id of each --mesh, in order (instead of PATH:ID)",
    )
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--cache", type=Path, default=None, help="template cache (default: OUT/cache)")
    s.add_argument("--vis-threshold", type=float, default=0.0, help="draw poses scoring at least this")
    common(s)

    s = sub.add_parser("demo", help="make the bundled scene, run the pipeline, print errors and recall")
    s.add_argument("--out", type=Path, default=Path("out/demo"))
    s.add_argument(
        "--scene",
        default="procedural",
        choices=["procedural", "synth"],
        help="rendered clutter (default) or a pybullet-settled pile made by `sam6d synth`",
    )
    s.add_argument("--images", type=int, default=3)
    s.add_argument("--preset", default="builtin")
    _add_synth_parser(sub)
    _add_eval_parsers(sub)
    _add_weights_parser(sub)
    _add_train_parser(sub)
    sub.add_parser("backends", help="the registered backends of every stage (a Markdown table)")
    return p


def _load_objects(paths: list, units: str, object_ids: list[int] | None = None):
    """ObjectModels of the meshes, ids from `mesh_object_ids` (synth passes plain paths: ids 1..N)."""
    from tqdm import tqdm

    from .types import ObjectModel

    if object_ids is None:
        object_ids = list(range(1, len(paths) + 1))
    objs = []
    for path, oid in zip(tqdm(paths, desc="loading meshes", disable=len(paths) < 3), object_ids):
        objs.append(ObjectModel.from_mesh(path, units=units, object_id=oid))
    return objs


def mesh_object_ids(specs: list[str], object_ids: list[int] | None = None) -> tuple[list[Path], list[int]]:
    """``--mesh PATH[:ID]`` values (+ ``--object-id``) -> (paths, ids). An id is taken from PATH:ID, then
    --object-id, then a BOP file name (obj_000005.ply -> 5), else the smallest unused id. InputError for a
    mesh given twice, two meshes with one id, or an --object-id count that differs from the meshes'."""
    import re

    from .errors import InputError

    if object_ids is not None and len(object_ids) != len(specs):
        raise InputError(f"{len(object_ids)} --object-id for {len(specs)} meshes; give one id per mesh, in order")
    paths, ids = [], []
    for k, spec in enumerate(map(str, specs)):
        m = re.fullmatch(r"(.+):(\d+)", spec)
        path, oid = (Path(m[1]), int(m[2])) if m and not Path(spec).exists() else (Path(spec), None)
        if object_ids is not None:
            oid = object_ids[k] if oid is None else oid
        if oid is None:
            bop = re.fullmatch(r"obj_0*(\d+)", path.stem)
            oid = int(bop[1]) if bop else None
        if oid is not None and oid < 1:
            raise InputError(f"object id {oid} of mesh '{path}' must be >= 1")
        paths.append(path)
        ids.append(oid)
    seen: dict[Path, Path] = {}
    for path in paths:
        key = path.resolve()
        if key in seen:
            raise InputError(
                f"mesh '{path}' is given twice (as '{seen[key]}' too); give each object once "
                "(one object finds all of its instances)"
            )
        seen[key] = path
    for oid in set(i for i in ids if i is not None):
        same = [str(p) for p, i in zip(paths, ids) if i == oid]
        if len(same) > 1:
            raise InputError(
                f"meshes {', '.join(same)} all have object id {oid}; give each its own id (PATH:ID or --object-id)"
            )
    free = (i for i in range(1, 10**6) if i not in set(ids))
    return paths, [i if i is not None else next(free) for i in ids]


def _meshes(args) -> list:
    paths, ids = mesh_object_ids(args.mesh, getattr(args, "object_id", None))
    return _load_objects(paths, args.units, ids)


def check_device(device: str) -> str:
    """``--device`` as given, or InputError naming the problem: not a torch device, or no such GPU."""
    import torch

    from .errors import InputError

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise InputError(f"unknown --device '{device}'; use cpu, cuda or cuda:N") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(
                f"--device {device} but no CUDA GPU is visible here (torch.cuda.is_available() is "
                "False); use --device cpu"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise InputError(
                f"--device {device} but only {torch.cuda.device_count()} CUDA GPU(s) are visible; "
                f"use cuda:0..cuda:{torch.cuda.device_count() - 1}"
            )
    elif dev.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise InputError(f"--device {device} but Apple MPS is not available here; use --device cpu")
    elif dev.type not in ("cpu", "cuda", "mps"):
        raise InputError(f"--device {device} is not supported; use cpu or cuda")
    return device


def _precision(args) -> str:
    """--precision with "auto" resolved for --device; bfloat16 on a CPU without native bf16 warns (one line)."""
    from . import precision as P

    device = str(args.device).split(":")[0]
    chosen = P.resolve_precision(args.precision, device)
    msg = P.slow_bf16_message(device) if chosen == "bfloat16" else None
    if msg:
        print(f"sam6d {args.command}: warning: {msg}", file=sys.stderr)
        P._warned_slow_bf16 = True
    return chosen


def _stage_overrides(args) -> dict:
    """Preset overrides from the command line: device, weights, precision and any stage named."""
    out = {"device": check_device(args.device), "weights_dir": args.weights_dir, "precision": _precision(args)}
    out.update({k: getattr(args, k) for k in ("segmenter", "descriptor", "pose") if getattr(args, k, None)})
    return out


def _settings(args) -> list[str]:
    """--plugin modules imported, then the --config file's and --set settings as KEY=VALUE strings."""
    import json

    from .config import read_settings
    from .stages import load_plugin

    for module in getattr(args, "plugin", None) or []:
        load_plugin(module)
    out = []
    if getattr(args, "config", None) is not None:
        out += [f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in read_settings(args.config).items()]
    if getattr(args, "refiner", None):
        out.append(f"refiner={args.refiner}")
    return out + list(getattr(args, "set", None) or [])


def _pipeline_config(args):
    """The PipelineConfig the command line asks for (errors for unknown names and options come here)."""
    from .config import apply_settings, preset

    return apply_settings(preset(args.preset, **_stage_overrides(args)), _settings(args))


def _model(config):
    from .pipeline import SAM6D

    return SAM6D(config)


def cmd_onboard(args) -> int:
    from tqdm import tqdm

    from .io.images import write_rgb

    model = _model(_pipeline_config(args))
    for obj in tqdm(_meshes(args), desc="onboarding"):
        t0 = time.perf_counter()
        tpl = model.onboard(obj, cache_dir=args.out)
        sheet = _contact_sheet(tpl.rgb)
        write_rgb(args.out / f"{obj.label}_templates.png", sheet)
        tqdm.write(
            f"{obj.label}: {tpl.n_views} views, diameter {obj.diameter * 1000:.1f} mm, "
            f"{time.perf_counter() - t0:.2f}s -> {args.out}"
        )
    return 0


def _contact_sheet(rgb, cols: int = 7, size: int = 128):
    import cv2
    import numpy as np

    tiles = [cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA) for im in rgb]
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    return np.concatenate([np.concatenate(tiles[r : r + cols], 1) for r in range(0, len(tiles), cols)], 0)


def cmd_run(args) -> int:
    import numpy as np

    from .checks import check_mesh_units
    from .errors import InputError
    from .io.observation import load_observation
    from .io.result_set import staged_output
    from .io.results import RUN_FILES, write_run_outputs
    from .io.validate import check_depth_scale

    out = args.out
    with staged_output(out, RUN_FILES) as stage:  # checks that --out is writable before any work
        model_config = _pipeline_config(args)
        paths, ids = mesh_object_ids(args.mesh, args.object_id)
        obs = load_observation(
            args.rgb, args.depth, camera=args.camera, depth_scale=args.depth_scale, image_id=args.image_id
        )
        objs = _load_objects(paths, args.units, ids)
        median = float(np.median(obs.depth[obs.depth > 0]))
        for o in objs:  # before any rendering
            check_mesh_units(o, median)
        check_depth_scale(obs, objs)
        model = _model(model_config)
        templates = [model.onboard(o, cache_dir=args.cache or out / "cache") for o in objs]
        res = model.run(obs, templates)
        try:
            write_run_outputs(stage, obs, res, templates, vis_threshold=args.vis_threshold)
        except OSError as exc:
            raise InputError(
                f"could not write the results ({exc.strerror or exc}); {out} keeps its previous "
                "results: free some disk space or choose another --out"
            ) from None
    labels = {t.object_id: t.object.label for t in templates}
    stages = ", ".join(f"{k} {v:.2f}s" for k, v in res.timings.items())
    print(f"{len(res.proposals)} proposals, {len(res.instances)} instances, {len(res.poses)} poses ({stages})")
    for i in range(len(res.poses)):
        t_mm = res.poses.t[i] * 1000
        print(
            f"  {labels[int(res.poses.object_ids[i])]}: score {res.poses.scores[i]:.3f}, "
            f"t = [{t_mm[0]:.1f}, {t_mm[1]:.1f}, {t_mm[2]:.1f}] mm"
        )
    print(f"results written to {out}/")
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo
    from .errors import InputError

    if args.images < 1:
        raise InputError(f"--images {args.images}: the demo needs at least 1 image; use --images 1 or more")
    run_demo(args.out, preset=args.preset, n_images=args.images, scene=args.scene)
    return 0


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

    from .data.synth import SynthConfig, synthesize
    from .errors import InputError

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
        from .data.synth_presets import preset_objects, synth_preset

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
    s.add_argument("--metrics", nargs="+", default=["vsd", "mssd", "mspd"], choices=["vsd", "mssd", "mspd"])
    s.add_argument(
        "--vsd-convention",
        default=None,
        choices=["bop-toolkit", "opencv"],
        help="pixel convention of VSD's renders (default bop-toolkit: AR_VSD as the BOP toolkit and "
        "leaderboard compute it; opencv: pixel centres at integers)",
    )
    s.add_argument("--no-score", action="store_true", help="only write the result files")
    s.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any pipeline setting, e.g. --set pose.keep_per_object=4 (repeatable)",
    )
    s.add_argument("--config", type=Path, default=None, metavar="FILE", help="settings from a JSON or TOML file")
    s.add_argument(
        "--plugin",
        action="append",
        default=[],
        metavar="MODULE",
        help="import MODULE first (it registers more backends)",
    )
    s = sub.add_parser("score", help="score a BOP19 results CSV (and COCO detections) against a BOP dataset")
    s.add_argument("--dataset", type=Path, required=True)
    s.add_argument("--split", default="test")
    s.add_argument("--split-type", default=None)
    s.add_argument("--results", type=Path, required=True, help="BOP19 CSV (METHOD_DATASET-SPLIT.csv)")
    s.add_argument("--detections", type=Path, default=None, help="BOP22 COCO detections JSON")
    s.add_argument("--out", type=Path, default=None, help="folder for scores.json/report.md (default: CSV's)")
    s.add_argument("--metrics", nargs="+", default=["vsd", "mssd", "mspd"], choices=["vsd", "mssd", "mspd"])
    s.add_argument(
        "--vsd-convention",
        default=None,
        choices=["bop-toolkit", "opencv"],
        help="pixel convention of VSD's renders (default bop-toolkit: AR_VSD as the BOP toolkit and "
        "leaderboard compute it; opencv: pixel centres at integers)",
    )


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
    from .eval.runner import run_dataset
    from .io.bop_dataset import BopDataset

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
    )
    print(
        f"{paths['n_images']} images ({paths['n_run']} run now, {paths['seconds']:.1f}s) -> {paths['csv']}, "
        f"{paths['detections']}"
    )
    if not args.no_score:
        _print_scores(paths)
    return 0


def cmd_score(args) -> int:
    from .eval.runner import score_and_report
    from .io.bop import check_result_filename
    from .io.bop_dataset import BopDataset

    check_result_filename(args.results)
    ds = BopDataset(args.dataset, args.split, args.split_type)
    paths = score_and_report(
        ds, args.results, args.detections, args.out, metrics=tuple(args.metrics), vsd_convention=args.vsd_convention
    )
    _print_scores(paths)
    return 0


def _add_weights_parser(sub) -> None:
    """``sam6d weights list|download|verify``: the checkpoint table, fetching and checking files."""
    w = sub.add_parser("weights", help="list, download and verify model checkpoints")
    wsub = w.add_subparsers(dest="weights_command", required=True)
    folder_help = "weights folder (default: $SAM6D_WEIGHTS or ~/.cache/sam6d/weights)"
    s = wsub.add_parser("list", help="every known checkpoint: file, size, checksum, source, present or not")
    s.add_argument("--weights-dir", "--dir", dest="dir", default=None, help=folder_help)
    s = wsub.add_parser("download", help="fetch checkpoints (resumable, size/checksum verified)")
    s.add_argument("names", nargs="+", metavar="NAME", help="names from `sam6d weights list`")
    s.add_argument("--dir", "--weights-dir", dest="dir", default=None, help=folder_help)
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s = wsub.add_parser("verify", help="check the size and checksum of downloaded checkpoints")
    s.add_argument("names", nargs="*", metavar="NAME", help="names to check (default: every known file)")
    s.add_argument("--dir", "--weights-dir", dest="dir", default=None, help=folder_help)


def cmd_backends(args) -> int:
    from .stages import backend_table

    print(backend_table())
    return 0


def cmd_weights(args) -> int:
    from . import weights as W
    from .errors import InputError

    if args.weights_command == "list":
        print("\n".join(W.describe(args.dir)))
        return 0
    if args.weights_command == "download":
        for name, path in W.download(args.names, args.dir, progress=not args.no_progress).items():
            print(f"{name}: {path}")
        return 0
    statuses = W.verify(args.names or None, args.dir)
    for st in statuses.values():
        print(f"{st.name:<14} {st.status:<17} {st.path.name}: {st.detail}")
    bad = [st.name for st in statuses.values() if not st.ok and (args.names or st.status != "missing")]
    if bad:
        where = f" --dir {args.dir}" if args.dir else ""
        raise InputError(
            f"{len(bad)} file(s) failed verification; fetch them again with "
            f"`sam6d weights download {' '.join(bad)}{where}`"
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    import warnings

    from .errors import Sam6dError

    args = _parser().parse_args(argv)
    shown: set[str] = set()

    def one_line(message, category, filename, lineno, file=None, line=None):  # noqa: ARG001
        text = f"sam6d {args.command}: warning: {message}"
        if text not in shown:  # the same warning from two stages prints once
            shown.add(text)
            print(text, file=sys.stderr if file is None else file)

    previous = warnings.showwarning
    warnings.showwarning = one_line
    try:
        return {
            "onboard": cmd_onboard,
            "run": cmd_run,
            "demo": cmd_demo,
            "synth": cmd_synth,
            "eval": cmd_eval,
            "score": cmd_score,
            "weights": cmd_weights,
            "backends": cmd_backends,
            "train": cmd_train,
        }[args.command](args)
    except Sam6dError as exc:
        print(f"sam6d {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sam6d {args.command}: {_interrupted_note(args)}", file=sys.stderr)
        return 130
    finally:
        warnings.showwarning = previous


def _interrupted_note(args) -> str:
    """The one line printed on Ctrl-C: what the interrupted command left behind."""
    out = getattr(args, "out", None)
    if args.command == "run":
        return f"interrupted; nothing written to {out} (its previous results, if any, are intact)"
    if args.command == "eval":
        return f"interrupted; the images finished so far are kept in {out}: rerun with the same --out to resume"
    if args.command == "onboard":
        return f"interrupted; the objects onboarded so far are cached complete in {out}"
    return "interrupted" + (f"; {out} may be incomplete" if out else "")


if __name__ == "__main__":
    sys.exit(main())
