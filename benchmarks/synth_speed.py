"""Speed of ``sam6d synth``: seconds per 640x480 image with 5 objects and distractors.

    python benchmarks/synth_speed.py                         # 2 scenes x 8 images, 3 distractors
    python benchmarks/synth_speed.py --images-per-scene 1 --noise --renderer torch

The physics runs once per scene and is amortised over that scene's images; the script reports the
per-scene physics time (and steps to settle), the per-image render time (scene + full masks + noise),
the per-image write time (PNG + JSON), and the end-to-end seconds per image.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--images-per-scene", type=int, default=8)
    ap.add_argument("--objects", type=int, default=5)
    ap.add_argument("--distractors", type=int, default=3)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--noise", action="store_true")
    ap.add_argument("--renderer", default="auto", choices=["auto", "moderngl", "torch"])
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(min(2, os.cpu_count() or 1))
    from sam6d.data import procedural
    from sam6d.data.bop_writer import write_models, write_scene, write_targets
    from sam6d.data.synth import SynthConfig, build_scene, render_scene
    from sam6d.render import make_renderer

    makers = [procedural.toolbox, procedural.mug, procedural.bracket]
    objects = [makers[k % 3](k + 1) for k in range(args.objects)]
    cfg = SynthConfig(
        n_scenes=args.scenes,
        images_per_scene=args.images_per_scene,
        n_distractors=args.distractors,
        width=args.width,
        height=args.height,
        noise=args.noise,
    )
    renderer = make_renderer(args.renderer)
    one = dataclasses.replace(cfg, images_per_scene=1)
    render_scene(build_scene(objects, 10_000, one), one, renderer)  # context, uploads

    physics, steps, render, write = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        t_all = time.perf_counter()
        write_models(tmp, objects)
        for sid in range(args.scenes):
            layout = build_scene(objects, sid, cfg)
            physics.append(layout.physics_s)
            steps.append(layout.steps)
            t0 = time.perf_counter()
            images = render_scene(layout, cfg, renderer)
            render.append((time.perf_counter() - t0) / len(images))
            t0 = time.perf_counter()
            write_scene(tmp, sid, images, depth_scale=cfg.depth_scale)
            write.append((time.perf_counter() - t0) / len(images))
        write_targets(tmp)
        total = time.perf_counter() - t_all
    n_img = args.scenes * args.images_per_scene
    res = {
        "renderer": renderer.name,
        "cpu_count": os.cpu_count(),
        "width": args.width,
        "height": args.height,
        "objects": args.objects,
        "distractors": args.distractors,
        "images_per_scene": args.images_per_scene,
        "physics_s_per_scene": float(np.mean(physics)),
        "physics_steps_per_scene": float(np.mean(steps)),
        "render_s_per_image": float(np.mean(render)),
        "write_s_per_image": float(np.mean(write)),
        "total_s_per_image": total / n_img,
        "total_s_per_image_one_view_per_scene": float(np.mean(physics) + np.mean(render) + np.mean(write)),
    }
    for k, v in res.items():
        print(f"{k:40s} {v:.3f}" if isinstance(v, float) else f"{k:40s} {v}")
    ok = res["total_s_per_image"] <= 2.0
    print(f"target <= 2 s per image: {'met' if ok else 'NOT met'}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
