"""The ``sam6d`` command: onboard, run, demo.

Errors in the input print one line naming the problem and the fix, and exit with status 2.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sam6d", description="Zero-shot 6D object pose estimation (SAM-6D).")
    sub = p.add_subparsers(dest="command", required=True)

    def common(s):
        s.add_argument("--preset", default="builtin", help="pipeline preset (default: builtin, offline, no weights)")
        s.add_argument("--units", default="mm", choices=["mm", "m"], help="unit of the mesh files (default: mm)")
        s.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
        s.add_argument("--weights-dir", default=None,
                       help="folder with checkpoints for presets that need them (default: $SAM6D_WEIGHTS "
                            "or ~/.cache/sam6d/weights)")
        s.add_argument("--precision", default="float32", choices=["float32", "bfloat16", "float16"],
                       help="network precision of weight-based backends (default: float32)")

    s = sub.add_parser("onboard", help="render and describe object templates, cache them")
    s.add_argument("mesh", nargs="+", type=Path)
    s.add_argument("--out", type=Path, required=True, help="template cache directory")
    common(s)

    s = sub.add_parser("run", help="find and pose objects in one RGB-D image")
    s.add_argument("--rgb", type=Path, required=True)
    s.add_argument("--depth", type=Path, required=True, help="16-bit png (BOP units, see --depth-scale) or .npy metres")
    s.add_argument("--camera", type=Path, required=True, help='camera.json {"cam_K": [...], "depth_scale": s} or BOP scene_camera.json')
    s.add_argument("--image-id", type=int, default=None, help="entry of a BOP scene_camera.json")
    s.add_argument("--depth-scale", type=float, default=None, help="override the camera file's depth_scale")
    s.add_argument("--mesh", type=Path, action="append", required=True, help="object mesh; repeat for more objects")
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--cache", type=Path, default=None, help="template cache (default: OUT/cache)")
    s.add_argument("--vis-threshold", type=float, default=0.0, help="draw poses scoring at least this")
    common(s)

    s = sub.add_parser("demo", help="make the bundled scene, run the pipeline, print errors and recall")
    s.add_argument("--out", type=Path, default=Path("out/demo"))
    s.add_argument("--images", type=int, default=3)
    s.add_argument("--preset", default="builtin")
    return p


def _load_objects(paths: list[Path], units: str):
    from tqdm import tqdm

    from .types import ObjectModel
    objs = []
    for k, path in enumerate(tqdm(paths, desc="loading meshes", disable=len(paths) < 3)):
        objs.append(ObjectModel.from_mesh(path, units=units, object_id=k + 1))
    return objs


def cmd_onboard(args) -> int:
    from tqdm import tqdm

    from .io.images import write_rgb
    from .pipeline import SAM6D
    model = SAM6D.from_preset(args.preset, device=args.device, weights_dir=args.weights_dir,
                              precision=args.precision)
    for obj in tqdm(_load_objects(args.mesh, args.units), desc="onboarding"):
        t0 = time.perf_counter()
        tpl = model.onboard(obj, cache_dir=args.out)
        sheet = _contact_sheet(tpl.rgb)
        write_rgb(args.out / f"{obj.label}_templates.png", sheet)
        tqdm.write(f"{obj.label}: {tpl.n_views} views, diameter {obj.diameter * 1000:.1f} mm, "
                   f"{time.perf_counter() - t0:.2f}s -> {args.out}")
    return 0


def _contact_sheet(rgb, cols: int = 7, size: int = 128):
    import cv2
    import numpy as np
    tiles = [cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA) for im in rgb]
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    return np.concatenate([np.concatenate(tiles[r:r + cols], 1) for r in range(0, len(tiles), cols)], 0)


def cmd_run(args) -> int:
    from .io.bop import pose_rows, write_bop_results_csv, write_coco_detections, detection_records
    from .io.bop import write_detection_ism_json, write_detection_pem_json
    from .io.images import write_rgb
    from .pipeline import SAM6D
    from .viz import draw_detections, draw_poses
    obs = _observation(args)
    model = SAM6D.from_preset(args.preset, device=args.device, weights_dir=args.weights_dir,
                              precision=args.precision)
    objs = _load_objects(args.mesh, args.units)
    templates = [model.onboard(o, cache_dir=args.cache or args.out / "cache") for o in objs]
    res = model.run(obs, templates)
    out = args.out
    sid, iid, tt = obs.scene_id, obs.image_id, res.total_time
    write_detection_ism_json(out / "detection_ism.json", res.instance_detections, sid, iid, res.timings.get("matching", 0.0))
    write_detection_pem_json(out / "detection_pem.json", res.poses, res.detections, sid, iid, tt)
    write_coco_detections(out / "detections_coco.json", detection_records(res.instance_detections, sid, iid, tt))
    write_bop_results_csv(out / "sam6d_custom-test.csv", pose_rows(res.poses, sid, iid, tt))
    labels = {t.object_id: t.object.label for t in templates}
    write_rgb(out / "vis_ism.png", draw_detections(obs.rgb, res.instance_detections, labels))
    write_rgb(out / "vis_pem.png", draw_poses(obs.rgb, res.poses, {t.object_id: t for t in templates}, obs.K,
                                              threshold=args.vis_threshold))
    stages = ", ".join(f"{k} {v:.2f}s" for k, v in res.timings.items())
    print(f"{len(res.proposals)} proposals, {len(res.instances)} instances, {len(res.poses)} poses ({stages})")
    for i in range(len(res.poses)):
        t_mm = res.poses.t[i] * 1000
        print(f"  {labels[int(res.poses.object_ids[i])]}: score {res.poses.scores[i]:.3f}, "
              f"t = [{t_mm[0]:.1f}, {t_mm[1]:.1f}, {t_mm[2]:.1f}] mm")
    print(f"results written to {out}/")
    return 0


def _observation(args):
    from .io.camera import read_camera
    from .types import Observation
    K, scale = read_camera(args.camera, image_id=args.image_id)
    scale = args.depth_scale if args.depth_scale is not None else scale
    return Observation.from_files(args.rgb, args.depth, K=K, depth_scale=scale, image_id=args.image_id or 0)


def cmd_demo(args) -> int:
    from .demo import run_demo
    run_demo(args.out, preset=args.preset, n_images=args.images)
    return 0


def main(argv: list[str] | None = None) -> int:
    from .errors import Sam6dError
    args = _parser().parse_args(argv)
    try:
        return {"onboard": cmd_onboard, "run": cmd_run, "demo": cmd_demo}[args.command](args)
    except Sam6dError as exc:
        print(f"sam6d {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
