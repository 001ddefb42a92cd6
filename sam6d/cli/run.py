"""``sam6d onboard``, ``sam6d run`` and ``sam6d demo``."""

from __future__ import annotations

import time

from .common import _load_objects, _meshes, _model, _pipeline_config, mesh_object_ids


def cmd_onboard(args) -> int:
    from tqdm import tqdm

    from ..io.images import write_rgb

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

    from ..checks import check_mesh_units
    from ..errors import InputError
    from ..io.observation import load_observation
    from ..io.result_set import staged_output
    from ..io.results import RUN_FILES, write_run_outputs
    from ..io.validate import check_depth_scale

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
    from ..demo import run_demo
    from ..errors import InputError

    if args.images < 1:
        raise InputError(f"--images {args.images}: the demo needs at least 1 image; use --images 1 or more")
    run_demo(args.out, preset=args.preset, n_images=args.images, scene=args.scene)
    return 0
