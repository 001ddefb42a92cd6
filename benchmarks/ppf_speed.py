"""Speed and accuracy of the point-pair-feature hypotheses on demo table-top scenes (CPU).

    python benchmarks/ppf_speed.py                     # 3 images of 640 x 480, best of 5 runs
    python benchmarks/ppf_speed.py --images 5 --repeats 3 --full --skip-flat

Times the model build (once per object), ``scene_cloud`` (once per image and voxel size) and
``ppf_hypotheses`` per instance, each as the best of ``--repeats`` runs (the machine may be shared
and noisy). The detection mask is stood in for by the ground-truth visible mask dilated by 4 px:
``mask`` uses it for references and partners, ``ref-mask`` for the references only, ``no-plane`` (no
detection) drops the table's RANSAC plane (time printed apart) and votes on the rest, ``full``
(with ``--full``, slow) uses no mask at all. Errors: the best-voted hypothesis, and the best of the
top 10 (smallest rotation error among those within 0.1 diameter, else the nearest).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("OMP_NUM_THREADS", "2")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "2")

import cv2  # noqa: E402
import numpy as np  # noqa: E402


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _best_time(fn, repeats: int):
    """(result of the last run, best wall time in s over ``repeats`` runs)."""
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return out, best


def _errors(R, t, R_gt, t_gt, diameter):
    """(rotation deg, translation / diameter) of the top hypothesis and of the best of the top 10."""
    from sam6d.geometry.transforms import rotation_angle_deg

    if len(R) == 0:
        return (np.nan, np.nan), (np.nan, np.nan)
    rot = rotation_angle_deg(R[:10], R_gt[None])
    tr = np.linalg.norm(t[:10] - t_gt, axis=1) / diameter
    near = np.flatnonzero(tr < 0.1)
    k = near[np.argmin(rot[near])] if len(near) else int(np.argmin(tr))
    return (rot[0], tr[0]), (rot[k], tr[k])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--full", action="store_true", help="also time the unmasked whole-scene voting (slow)")
    ap.add_argument("--skip-flat", action="store_true", help="PpfConfig(skip_flat=True): drop coplanar keys")
    ap.add_argument("--sampling", type=float, default=None, help="PpfConfig.sampling (default 0.05)")
    args = ap.parse_args()

    from sam6d.data import procedural
    from sam6d.data.demo_scene import DemoSceneConfig, make_demo_images
    from sam6d.geometry.mesh_ops import sample_surface
    from sam6d.pose.ppf import PpfConfig, PpfModel, ppf_hypotheses
    from sam6d.pose.scene_cloud import scene_cloud
    from sam6d.render import make_renderer

    cfg = PpfConfig(skip_flat=args.skip_flat, **({} if args.sampling is None else {"sampling": args.sampling}))
    scene_cfg = DemoSceneConfig(n_images=args.images, instances=(1, 3), n_distractors=3, seed=args.seed)
    objects, images = make_demo_images(
        scene_cfg, renderer=make_renderer("auto"), objects=[procedural.toolbox(1), procedural.bracket(3)]
    )
    print(
        f"CPU: {_cpu_model()} ({os.cpu_count()} cores visible); numpy {np.__version__}; "
        f"{scene_cfg.width}x{scene_cfg.height}, {args.images} images, best of {args.repeats}"
    )
    print(f"config: {cfg}")
    models = {}
    for o in objects:
        pts, nrm = sample_surface(o.vertices, o.faces, 20000, seed=0)
        models[o.object_id], tb = _best_time(
            lambda pts=pts, nrm=nrm, o=o: PpfModel.build(pts, nrm, o.diameter, cfg), args.repeats
        )
        m = models[o.object_id]
        size = sum(a.nbytes for a in m.to_arrays().values()) / 2**20
        print(
            f"build {o.label:8s} diameter {o.diameter:.3f} m: {tb:.3f} s, {len(m.points)} points, "
            f"{len(m.entries)} entries, {size:.1f} MiB arrays"
        )
    from sam6d.segmentation.depth_ops import ransac_plane

    modes = ["mask", "ref-mask", "no-plane"] + (["full"] if args.full else [])
    rows = []
    for n_im, im in enumerate(images):
        for g in im.gt:
            o = next(o for o in objects if o.object_id == g.object_id)
            model = models[o.object_id]
            (pts, nrm), ts = _best_time(
                lambda im=im, o=o: scene_cloud(im.depth, im.K, cfg.sampling * o.diameter), args.repeats
            )
            region = cv2.dilate(g.mask_visib.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
            uv = pts @ im.K.T
            uv = np.round(uv[:, :2] / uv[:, 2:]).astype(int)
            h, w = region.shape
            sel = region[np.clip(uv[:, 1], 0, h - 1), np.clip(uv[:, 0], 0, w - 1)]
            # no detection: drop the table (RANSAC plane inliers facing along its normal), vote on the rest
            plane, tp = _best_time(
                lambda pts=pts: ransac_plane(pts, np.random.default_rng(0), 200, 2000, 0.004, 0.7), args.repeats
            )
            off = (np.abs(pts @ plane.normal + plane.offset) > 0.006) | (np.abs(nrm @ plane.normal) < 0.94)
            for mode in modes:
                kw = {
                    "mask": dict(ref_mask=sel, pair_mask=sel),
                    "ref-mask": dict(ref_mask=sel),
                    "no-plane": dict(ref_mask=off, pair_mask=off),
                    "full": {},
                }[mode]
                reps = 1 if mode == "full" else args.repeats
                (R, t, v), th = _best_time(
                    lambda model=model, pts=pts, nrm=nrm, kw=kw: ppf_hypotheses(model, pts, nrm, cfg, **kw), reps
                )
                (r1, t1), (rb, tb_) = _errors(R, t, g.R, g.t, o.diameter)
                ok = "ok" if rb < 10 and tb_ < 0.1 else "MISS"
                rows.append((mode, th, r1 < 10 and t1 < 0.1, rb < 10 and tb_ < 0.1))
                n_sel = int(off.sum()) if mode == "no-plane" else int(sel.sum())
                extra = f", plane {tp:.3f} s" if mode == "no-plane" else ""
                print(
                    f"image {n_im} {o.label:8s} visib {g.visib_fract:.2f} {mode:8s}: cloud {ts:.3f} s{extra} "
                    f"({len(pts)} pts, {n_sel} selected), hypotheses {th:.3f} s ({len(v)}, "
                    f"top votes {v[0] if len(v) else 0:.0f}); top-1 {r1:6.1f} deg {t1:.3f} d; "
                    f"best of 10 {rb:6.1f} deg {tb_:.3f} d {ok}"
                )
    for mode in modes:
        sel = [r for r in rows if r[0] == mode]
        times = [r[1] for r in sel]
        print(
            f"{mode:8s}: hypotheses median {np.median(times):.3f} s, max {max(times):.3f} s; top-1 within "
            f"10 deg / 0.1 d: {sum(r[2] for r in sel)}/{len(sel)}, top-10: {sum(r[3] for r in sel)}/{len(sel)}"
        )


if __name__ == "__main__":
    main()
