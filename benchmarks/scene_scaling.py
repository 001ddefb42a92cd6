"""Seconds per 640x480 image against the number of onboarded objects (1, 2, 4, 8).

    python benchmarks/scene_scaling.py [--presets builtin-scene builtin] [--images 2]
    python benchmarks/scene_scaling.py --presets builtin builtin+pose.ppf_segments_per_object=null

A preset may carry dotted settings after ``+`` (``sam6d.config.apply_settings``), so variants of one
preset are timed in the same run.

Uses an ``lmo-like`` synthetic scene (made once under out/scaling/data); objects beyond the
preset's seven are taken from the ``tless-like`` set (absent from the scene: they cost the same
work and must not be found). Every preset is measured in the same run, after one warm-up image,
so the numbers compare on this (shared, noisy) machine. Onboarding is cached and not timed.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    from calibrate_confidence import cpu_line

    from sam6d import SAM6D
    from sam6d.data.synth import synthesize
    from sam6d.data.synth_presets import preset_objects, synth_preset
    from sam6d.io.bop_dataset import BopDataset

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["builtin-scene", "builtin"])
    ap.add_argument("--images", type=int, default=2)
    ap.add_argument("--counts", nargs="+", type=int, default=[1, 2, 4, 8])
    args = ap.parse_args()
    torch.set_num_threads(2)
    print(f"cpu: {cpu_line()}, torch threads {torch.get_num_threads()}")
    data = ROOT / "out" / "scaling" / "data"
    if not (data / "test_targets_bop19.json").exists():
        synthesize(
            preset_objects("lmo-like"),
            data,
            synth_preset("lmo-like", n_scenes=1, images_per_scene=args.images),
            progress=False,
        )
    ds = BopDataset(data)
    frames = [ds.image(s, i) for s in ds.scene_ids() for i in ds.image_ids(s)][: args.images]
    present = [ds.object_model(o) for o in sorted(ds.models)]
    extra = [o for o in preset_objects("tless-like")]
    for k, o in enumerate(extra):
        o.object_id = 100 + k
    objects = (present + extra)[: max(args.counts)]
    print(f"{len(frames)} images, objects present: {len(present)}")
    print(
        f"{'preset':16s} "
        + " ".join(f"{n:>3d} obj" for n in args.counts)
        + "   (s/image; per stage at the largest count)"
    )
    for name in args.presets:
        base, *settings = name.split("+")
        model = SAM6D.from_preset(base, settings=settings or None)
        tpls = [model.onboard(o, cache_dir=ROOT / "out" / "cache") for o in objects]
        model.run(frames[0].observation(), tpls[:1])  # warm-up: GL context, lazy imports
        cells, stages = [], {}
        for n in args.counts:
            times = []
            for f in frames:
                obs = f.observation()
                t0 = time.perf_counter()
                res = model.run(obs, tpls[:n])
                times.append(time.perf_counter() - t0)
                if n == max(args.counts):
                    for k, v in res.timings.items():
                        stages[k] = stages.get(k, 0.0) + v / len(frames)
            cells.append(float(np.mean(times)))
        per = " ".join(f"{k}={v:.2f}" for k, v in stages.items())
        print(f"{name[:40]:16s} " + " ".join(f"{c:7.2f}" for c in cells) + f"   ({per})")


if __name__ == "__main__":
    main()
