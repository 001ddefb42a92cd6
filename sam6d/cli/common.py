"""Shared by the commands: stage and setting options, meshes and object ids, device and precision,
the PipelineConfig a command line asks for."""

from __future__ import annotations

import sys
from pathlib import Path


def stage_options(s) -> None:
    """--segmenter/--descriptor/--pose/--refiner (help from the backend registries), --set, --config, --plugin."""
    from ..stages import REGISTRIES

    for stage, reg in REGISTRIES.items():
        s.add_argument(
            f"--{stage}",
            default=None,
            metavar="NAME",
            help=f"override the preset's {reg.kind}: {reg.describe()}" + ("; none" if stage == "refiner" else ""),
        )
    settings_options(s)


def settings_options(s) -> None:
    """--set, --config and --plugin: pipeline settings and the modules that register backends."""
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


def _load_objects(paths: list, units: str, object_ids: list[int] | None = None):
    """ObjectModels of the meshes, ids from `mesh_object_ids` (synth passes plain paths: ids 1..N)."""
    from tqdm import tqdm

    from ..types import ObjectModel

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

    from ..errors import InputError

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

    from ..errors import InputError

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
    from .. import precision as P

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

    from ..config import read_settings
    from ..stages import load_plugin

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
    from ..config import apply_settings, preset

    return apply_settings(preset(args.preset, **_stage_overrides(args)), _settings(args))


def _model(config):
    from ..pipeline import SAM6D

    return SAM6D(config)
