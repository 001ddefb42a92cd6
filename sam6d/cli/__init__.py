"""The ``sam6d`` command: onboard, run, demo, synth, eval, score, weights, backends, train.

Errors in the input print one line naming the problem and the fix, and exit with status 2.
One module per group of commands; ``common.py`` holds what they share.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..training.cli import _add_train_parser, cmd_train  # light: argparse only until run
from .common import check_device, mesh_object_ids, stage_options
from .datasets import _add_eval_parsers, _add_synth_parser, cmd_eval, cmd_score, cmd_synth
from .run import cmd_demo, cmd_onboard, cmd_run
from .weights import _add_weights_parser, cmd_backends, cmd_weights

__all__ = ["main", "check_device", "mesh_object_ids"]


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


def main(argv: list[str] | None = None) -> int:
    import warnings

    from ..errors import Sam6dError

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
