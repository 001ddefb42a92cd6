"""The bundled demo: make a cluttered RGB-D scene, onboard its objects, find and pose them, score.

Prints per-instance rotation/translation errors and, last, the line
``demo: instances=<N> found=<M> mssd_recall=<x.xx> mean_time_per_image=<s.ss>s`` where an instance
(visible fraction >= 0.3) is found when the estimate of its object with the lowest MSSD is below
0.1 x the object diameter.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np


def _procedural_scene(out: Path, n_images: int, renderer) -> tuple[Path, list]:
    """The default scene: rendered procedural clutter (no physics), written in the BOP layout;
    returns the dataset folder and the target ObjectModels."""
    from .data.demo_scene import DemoSceneConfig, make_demo_images, write_bop_scene

    objects, images = make_demo_images(DemoSceneConfig(n_images=n_images), renderer=renderer)
    write_bop_scene(out, objects, images)
    return out, objects


def _synth_scene(out: Path, n_images: int, renderer) -> tuple[Path, list]:
    """A pybullet-settled pile of the three demo objects plus distractors (``sam6d synth``)."""
    from .data import procedural
    from .data.synth import SynthConfig, synthesize

    objects = procedural.demo_objects()
    return synthesize(
        objects, out, SynthConfig(images_per_scene=n_images, noise=True), renderer=renderer, progress=False
    ), objects


def run_demo(
    out_dir: str | Path = "out/demo",
    preset: str = "builtin",
    n_images: int = 3,
    min_visib: float = 0.3,
    echo=print,
    scene: str = "procedural",
) -> dict:
    """``scene``: "procedural" (rendered clutter, the default) or "synth" (physics, needs pybullet)."""
    from .errors import InputError
    from .eval.pose_errors import mssd_errors
    from .geometry.transforms import rotation_angle_deg
    from .io.bop import pose_rows, write_bop_results_csv
    from .io.bop_dataset import BopDataset
    from .io.results import write_frame_outputs
    from .pipeline import SAM6D
    from .types import ObjectModel

    out = Path(out_dir)
    t0 = time.perf_counter()
    model = SAM6D.from_preset(preset)
    makers = {"procedural": _procedural_scene, "synth": _synth_scene}
    if scene not in makers:
        raise InputError(f"unknown demo scene '{scene}'; use one of {', '.join(makers)}")
    root, objects = makers[scene](out / "data", n_images, model.renderer)
    data = BopDataset(root)  # read back as a user would
    frames = [data.image(sid, iid) for sid in data.scene_ids() for iid in data.image_ids(sid)]
    echo(
        f"scene ({scene}): {len(frames)} images with {sum(len(f.gt) for f in frames)} object instances "
        f"written to {data.root} ({time.perf_counter() - t0:.2f}s)"
    )

    templates = []
    labels_by_id = {o.object_id: o.label for o in objects}
    for oid, info in sorted(data.models.items()):
        t1 = time.perf_counter()
        obj = ObjectModel.from_mesh(info.path, units="mm", object_id=oid, label=labels_by_id.get(oid))
        templates.append(model.onboard(obj, cache_dir=out / "cache"))
        echo(
            f"onboard {obj.label}: {templates[-1].n_views} views, diameter {obj.diameter * 1000:.0f} mm "
            f"({time.perf_counter() - t1:.2f}s)"
        )
    by_id = {t.object_id: t for t in templates}

    rows, times, n_inst, n_found = [], [], 0, 0
    for i, frame in enumerate(frames):
        obs = frame.observation()
        res = model.run(obs, templates)
        times.append(res.total_time)
        stages = " ".join(f"{k}={v:.2f}s" for k, v in res.timings.items())
        echo(
            f"image {i}: {len(res.proposals)} proposals, {len(res.instances)} instances, "
            f"{len(res.poses)} poses ({stages})"
        )
        for g in frame.gt:
            if g.visib_fract is None or g.visib_fract < min_visib:
                continue
            n_inst += 1
            obj = by_id[g.obj_id].object
            cand = np.nonzero(res.poses.object_ids == g.obj_id)[0]
            if len(cand) == 0:
                echo(f"  {obj.label:8s} visib {g.visib_fract:.2f}: not found")
                continue
            errs = [mssd_errors(res.poses.R[j], res.poses.t[j], g.R, g.t, obj.points) for j in cand]
            j = cand[int(np.argmin(errs))]
            ok = min(errs) < 0.1 * obj.diameter
            n_found += ok
            echo(
                f"  {obj.label:8s} visib {g.visib_fract:.2f}: "
                f"rot err {float(rotation_angle_deg(res.poses.R[j], g.R)):6.2f} deg, "
                f"trans err {np.linalg.norm(res.poses.t[j] - g.t) * 1000:6.1f} mm, "
                f"mssd {min(errs) / obj.diameter:.3f} x diam, score {res.poses.scores[j]:.2f} "
                f"{'ok' if ok else 'MISS'}"
            )
        sid, iid = frame.scene_id, frame.im_id
        rows += pose_rows(res.poses, scene_id=sid, im_id=iid, time_s=res.total_time)
        write_frame_outputs(out, obs, res, templates, suffix=f"_{i:06d}")
    write_bop_results_csv(out / "sam6d_demo-test.csv", rows)
    recall = n_found / max(n_inst, 1)
    mean_t = float(np.mean(times)) if times else 0.0
    echo(f"outputs in {out}/ (sam6d_demo-test.csv, detection_*.json, vis_*.png)")
    echo(f"demo: instances={n_inst} found={n_found} mssd_recall={recall:.2f} mean_time_per_image={mean_t:.2f}s")
    return {"instances": n_inst, "found": n_found, "mssd_recall": recall, "mean_time_per_image": mean_t}
