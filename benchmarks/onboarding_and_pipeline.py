"""Onboarding and per-image times by stage for the built-in pipeline (prints numbers, asserts nothing).

    python benchmarks/onboarding_and_pipeline.py [--threads 2] [--images 3]

Targets (issue 2, 2 CPU cores): onboarding one object (42 views at 512x512 + descriptors) <= 3 s;
built-in pipeline <= 1.0 s per 640x480 image with one object, <= 2.0 s with three.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--images", type=int, default=3)
    ap.add_argument("--preset", default="builtin")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from sam6d import SAM6D
    from sam6d.data.demo_scene import DemoSceneConfig, make_demo_images
    from sam6d.description.describe import describe_templates
    from sam6d.onboarding.templates import render_templates
    from sam6d.types import Observation

    model = SAM6D.from_preset(args.preset)
    t0 = time.perf_counter()
    renderer = model.renderer
    print(f"renderer: {renderer.name} (start {time.perf_counter() - t0:.2f}s), torch threads {args.threads}")
    objects, images = make_demo_images(DemoSceneConfig(n_images=args.images), renderer=renderer)

    templates = []
    for obj in objects:
        t0 = time.perf_counter()
        tpl = render_templates(obj, renderer, model.config.onboarding)
        t1 = time.perf_counter()
        tpl.descriptors = describe_templates(model.descriptor, tpl.rgb, tpl.mask, tpl.boxes)
        t2 = time.perf_counter()
        model.pose_estimator.prepare(tpl)
        t3 = time.perf_counter()
        templates.append(tpl)
        print(
            f"onboard {obj.label:8s} ({len(obj.faces)} faces): render {t1 - t0:.2f}s  describe {t2 - t1:.2f}s  "
            f"pose-prep {t3 - t2:.2f}s  total {t3 - t0:.2f}s"
        )

    for n_obj in (1, len(templates)):
        totals, stages = [], {}
        for img in images:
            obs = Observation(img.rgb, img.depth, img.K)
            model.run(obs, templates[:n_obj])  # warm-up (first call allocations)
            res = model.run(obs, templates[:n_obj])
            totals.append(res.total_time)
            for k, v in res.timings.items():
                stages.setdefault(k, []).append(v)
        parts = "  ".join(f"{k} {np.mean(v):.3f}s" for k, v in stages.items())
        print(f"pipeline with {n_obj} object(s): {np.mean(totals):.3f} s/image (640x480)  [{parts}]")


if __name__ == "__main__":
    main()
