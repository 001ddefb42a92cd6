"""A PEM training smoke run that learns: one `sam6d synth` object, a small model, CPU, minutes.

    python benchmarks/train_smoke.py [--out out/train_smoke] [--steps 320] [--batch 4] [--lr 4e-3]

1. `sam6d synth` (`sam6d.data.synth.synthesize`) writes a training set of one procedural object
   (the toolbox, obj 1; OUT/train, split train_pbr, seed 0) and a separate held-out set of the same
   object (OUT/heldout, split test, seed 1000: other piles, other views).
2. The untrained weights (the trainer's seeded init) are saved to OUT/untrained.pth, then
   `sam6d.training.trainer.train` trains the `tiny` model preset (4-block ViT of width 48, 32-d
   matching, 2 + 2 blocks, 64 / 256 coarse / fine points, 256 observed / 500 template points per
   sample) on CPU: Adam + warm-up cosine, the official loss. OUT/run/ holds log.csv and the checkpoint.
3. Pose error of both weights on every held-out instance (visib_fract >= 0.1), through the real
   inference path: the `sam6d` pose backend's `PemPoseEstimator` with the model loaded by
   `load_pem_checkpoint` (the architecture preset the checkpoint records), the object onboarded by
   the `builtin-pem` pipeline, and the ground-truth visible mask as the detection (so the numbers
   measure the PEM, not the segmentation). Errors: rotation (deg), translation (mm), MSSD / diameter.
4. With --ar (default on), `sam6d eval` AR of both weights on the held-out set through the
   training validation hook (`validate.validate`: the whole builtin-pem pipeline).

Loss and fine-stage accuracy "at start" / "at end" (the summary's `loss A->B fine_acc C->D`): the
untrained and the trained weights re-scored on the same first --fixed-steps training batches (the
trainer's own samples and fine-stage pose noise, train mode, no update; for the untrained weights
the first batch gives exactly the logged loss of step 1), so both ends see the same data. The means of
the logged curve over the first / last --window steps are printed too (`curve`). Inference uses the
training point counts (--eval-points train: 256 observed, 256 object points); --eval-points default
gives the estimator's 2048 / 2048. Last line:
``train_smoke: loss A->B fine_acc C->D (curve ...) pose_err_untrained=... pose_err_trained=... minutes=M``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def _synth(folder: Path, scenes: int, images: int, seed: int, split: str, width: int, height: int) -> Path:
    from sam6d.data import procedural
    from sam6d.data.synth import SynthConfig, synthesize

    if folder.exists():
        shutil.rmtree(folder)
    cfg = SynthConfig(
        n_scenes=scenes,
        images_per_scene=images,
        n_distractors=2,
        width=width,
        height=height,
        seed=seed,
        split=split,
    )
    return synthesize([procedural.toolbox(1)], folder, cfg, progress=False)


def _rot_err_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    c = (np.trace(R_est.T @ R_gt) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def pose_errors(weights: Path, heldout: Path, cache: Path, settings: list[str]) -> dict:
    """Mean / median errors of `weights` on every held-out instance (GT visible mask as the detection)."""
    from sam6d.eval.pose_errors import mssd_errors
    from sam6d.eval.symmetry import symmetry_transforms
    from sam6d.io.bop_dataset import VISIB_MIN, BopDataset
    from sam6d.pipeline import SAM6D
    from sam6d.training.validate import validation_settings

    ds = BopDataset(heldout, "test")
    t0 = time.perf_counter()
    pipe = SAM6D.from_preset("builtin-pem", settings=validation_settings(weights, settings))
    est = pipe.pose_estimator
    templates: dict = {}
    rows: list[dict[str, Any]] = []
    t_est = 0.0
    for sid in ds.scene_ids():
        for iid in ds.image_ids(sid):
            im = ds.image(sid, iid)
            obs = None
            for g in im.gt:
                if g.visib_fract is not None and g.visib_fract < VISIB_MIN:
                    continue
                mask = im.mask_visib(g.gt_index)
                if mask is None or not mask.any():
                    continue
                if g.obj_id not in templates:
                    templates[g.obj_id] = pipe.onboard(ds.object_model(g.obj_id), cache_dir=cache)
                obs = obs or im.observation()
                t1 = time.perf_counter()
                out = est.estimate_object(obs, [mask], templates[g.obj_id])
                t_est += time.perf_counter() - t1
                obj = templates[g.obj_id].object
                info = ds.models[g.obj_id]
                if not out:
                    rows.append({"ok": False})
                    continue
                _, R, t, _ = out[0]
                R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
                mssd = mssd_errors(R, t, g.R, g.t, np.asarray(obj.vertices, np.float64), symmetry_transforms(info))
                rows.append(
                    {
                        "ok": True,
                        "rot_deg": _rot_err_deg(R, g.R),
                        "trans_mm": 1000.0 * float(np.linalg.norm(t - g.t)),
                        "mssd_rel": mssd / float(obj.diameter),
                    }
                )
    ok = [r for r in rows if r["ok"]]
    res: dict = {"n": len(rows), "n_posed": len(ok), "seconds": time.perf_counter() - t0, "estimate_s": t_est}
    for k in ("rot_deg", "trans_mm", "mssd_rel"):
        v = np.array([r[k] for r in ok]) if ok else np.array([np.nan])
        res[f"{k}_mean"], res[f"{k}_median"] = float(v.mean()), float(np.median(v))
    res["mssd_recall_0.1"] = float(np.mean([r["ok"] and r["mssd_rel"] < 0.1 for r in rows])) if rows else 0.0
    return res


def fixed_batch_loss(weights: Path, cfg, n_steps: int) -> dict:
    """Training loss and accuracies of `weights` on the first `n_steps` training batches, exactly as the
    trainer drew them (same samples, same fine-stage pose noise; train mode, no update). For the
    untrained weights its first batch reproduces the logged loss of step 1."""
    from torch.utils.data import default_collate

    from sam6d.training.config import sample_config
    from sam6d.training.data import PemTrainDataset, item_seed, open_train_source
    from sam6d.training.loss import PemLoss
    from sam6d.training.noise import PoseNoise
    from sam6d.training.trainer import StepBatchSampler, build_model

    net: Any = build_model(cfg)
    net.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True)["model"])
    net.train()
    ds = PemTrainDataset(
        open_train_source(cfg.data), sample_config(cfg), seed=cfg.seed, length=cfg.samples_per_epoch or None
    )
    loss_fn = PemLoss(cfg.coarse_thresh, cfg.fine_thresh, cfg.loss_clamp)
    rows = []
    sampler = StepBatchSampler(len(ds), cfg.batch_size, 1, 0, 1, 0, n_steps)
    with torch.no_grad():
        for step, idx in enumerate(sampler):
            batch = default_collate([ds[i] for i in idx])
            batch.pop("n_replaced")
            gen = torch.Generator().manual_seed(item_seed(cfg.seed, step, 0))
            noise = PoseNoise(
                gen, cfg.noise_std_rots, cfg.noise_max_rot, (cfg.noise_std_trans,) * 3, cfg.noise_max_trans
            )
            rows.append(loss_fn(net.train_forward(batch, noise)).log_dict())
    out: dict[str, Any] = {k: float(np.mean([r[k] for r in rows])) for k in ("loss", "fine_acc", "coarse_acc")}
    out["per_batch_loss"] = [r["loss"] for r in rows]
    return out


def _mean(history: list[dict], key: str, rows: slice) -> float:
    vals = [h[key] for h in history[rows] if key in h]
    return float(np.mean(vals)) if vals else float("nan")


def _fmt_err(e: dict) -> str:
    return (
        f"rot {e['rot_deg_mean']:.1f}deg (median {e['rot_deg_median']:.1f}) "
        f"trans {e['trans_mm_mean']:.1f}mm (median {e['trans_mm_median']:.1f}) "
        f"mssd/diam {e['mssd_rel_mean']:.3f} (median {e['mssd_rel_median']:.3f}) "
        f"recall(mssd<0.1d) {e['mssd_recall_0.1']:.2f} [{e['n_posed']}/{e['n']} posed]"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=ROOT / "out" / "train_smoke")
    p.add_argument("--model", default="tiny", help="model preset (sam6d.pose.pem.config.PEM_PRESETS)")
    p.add_argument("--steps", type=int, default=320)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--lr", type=float, default=4e-3)
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--scenes", type=int, default=4, help="training piles")
    p.add_argument("--images", type=int, default=8, help="views per training pile")
    p.add_argument("--heldout-scenes", type=int, default=4)
    p.add_argument("--heldout-images", type=int, default=4)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--color-augment", action="store_true", help="official colour augmentation (5x slower data)")
    p.add_argument("--window", type=int, default=10, help="steps averaged for the start / end values")
    p.add_argument("--fixed-steps", type=int, default=4, help="training batches re-scored with both weights")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: robust on a shared machine)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--no-ar", action="store_true", help="skip the sam6d eval AR of both weights")
    p.add_argument(
        "--eval-points",
        default="train",
        choices=["train", "default"],
        help="observed / object points at inference: the training counts, or the estimator's 2048 / 2048",
    )
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    from accuracy import cpu_info

    from sam6d.training.config import TrainConfig, pem_config, sample_config
    from sam6d.training.data import open_train_source
    from sam6d.training.trainer import build_model, train
    from sam6d.training.validate import save_weights, validate

    t_start = time.perf_counter()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    cpu = cpu_info()
    print(f"cpu: {cpu['model']} ({cpu['cpu_count']} cores, {args.threads} torch threads), torch {torch.__version__}")

    # 1. data
    t = time.perf_counter()
    train_dir = _synth(out / "train", args.scenes, args.images, 0, "train_pbr", args.width, args.height)
    held_dir = _synth(out / "heldout", args.heldout_scenes, args.heldout_images, 1000, "test", args.width, args.height)
    src = open_train_source(train_dir)
    src.templates.prepare()
    print(
        f"data: {len(src)} training images ({args.scenes} piles x {args.images} views, seed 0), held-out "
        f"{args.heldout_scenes} x {args.heldout_images} (seed 1000), {args.width}x{args.height}, "
        f"{time.perf_counter() - t:.0f} s"
    )

    # 2. train
    run = out / "run"
    if run.exists():
        shutil.rmtree(run)
    cfg = TrainConfig(
        data=str(train_dir),
        out=str(run),
        model=args.model,
        seed=args.seed,
        batch_size=args.batch,
        max_steps=args.steps,
        warmup_iters=args.warmup,
        lr=args.lr,
        color_augment=args.color_augment,
        num_workers=0,
        log_every=1,
        ckpt_every=10**9,
        progress=False,
    )
    sc, pc = sample_config(cfg), pem_config(cfg)
    untrained = save_weights(out / "untrained.pth", build_model(cfg), cfg.to_dict())
    print(
        f"train: model={cfg.model} batch={cfg.batch_size} steps={cfg.max_steps} lr={cfg.lr} warmup={cfg.warmup_iters} "
        f"points obs/tem={sc.n_sample_observed_point}/{sc.n_sample_template_point} color_augment={cfg.color_augment}"
    )
    t = time.perf_counter()
    result = train(cfg)
    train_s = time.perf_counter() - t
    h = result.history
    w = min(args.window, max(1, len(h) // 4))
    first, last = slice(0, w), slice(len(h) - w, len(h))
    stats = {
        k: (_mean(h, k, first), _mean(h, k, last)) for k in ("loss", "fine_acc", "coarse_acc", "fine_dis", "coarse_dis")
    }
    for i in sorted({0, *range(9, len(h), 10), len(h) - 1}):
        r = h[i]
        print(
            f"  step {r['step'] + 1:4d}: loss {r['loss']:.3f} coarse_acc {r['coarse_acc']:.3f} "
            f"fine_acc {r['fine_acc']:.3f} lr {r['lr']:.2e}"
        )
    print(
        f"train: {len(h)} steps x {cfg.batch_size} samples in {train_s:.0f} s "
        f"({len(h) * cfg.batch_size / train_s:.2f} samples/s); means over the first / last {w} steps: "
        + ", ".join(f"{k} {a:.3f}->{b:.3f}" for k, (a, b) in stats.items())
    )

    fixed = {}
    for name, weights in (("untrained", untrained), ("trained", result.checkpoint)):
        assert weights is not None
        fixed[name] = fixed_batch_loss(Path(weights), cfg, args.fixed_steps)
    fu, ft = fixed["untrained"], fixed["trained"]
    print(
        f"train: loss on the first {args.fixed_steps} training batches ({args.fixed_steps * cfg.batch_size} samples, "
        f"the same draws and pose noise), untrained -> trained weights: loss {fu['loss']:.3f}->{ft['loss']:.3f}, "
        f"fine_acc {fu['fine_acc']:.3f}->{ft['fine_acc']:.3f}, "
        f"coarse_acc {fu['coarse_acc']:.3f}->{ft['coarse_acc']:.3f}"
    )

    # 3. pose error on the held-out views, both weights
    points = []
    if args.eval_points == "train":
        points = [f"pose.n_observed_points={sc.n_sample_observed_point}", f"pose.n_object_points={pc.fine_npoint}"]
    errs = {}
    for name, weights in (("untrained", untrained), ("trained", result.checkpoint)):
        assert weights is not None
        errs[name] = pose_errors(Path(weights), held_dir, out / "cache" / name, points)
        print(f"pose error {name:9s}: {_fmt_err(errs[name])} ({errs[name]['seconds']:.0f} s)")

    # 4. AR through the validation hook (the whole builtin-pem pipeline)
    ars = {}
    if not args.no_ar:
        for name, weights in (("untrained", untrained), ("trained", result.checkpoint)):
            folder = out / "eval" / name
            if folder.exists():
                shutil.rmtree(folder)
            ars[name] = validate(Path(str(weights)), held_dir, folder, settings=points)
            a = ars[name]
            print(
                f"sam6d eval {name:9s}: AR {a['ar']:.3f} (VSD {a['ar_vsd']:.3f} MSSD {a['ar_mssd']:.3f} "
                f"MSPD {a['ar_mspd']:.3f}) on {a['n_images']} images, {a['seconds']:.0f} s"
            )

    minutes = (time.perf_counter() - t_start) / 60
    summary = {
        "cpu": cpu,
        "torch": torch.__version__,
        "threads": args.threads,
        "config": cfg.to_dict(),
        "train_seconds": train_s,
        "start_end": stats,
        "fixed_batches": {"steps": args.fixed_steps, **fixed},
        "window": w,
        "pose_error": errs,
        "ar": {k: {m: v[m] for m in ("ar", "ar_vsd", "ar_mssd", "ar_mspd")} for k, v in ars.items()},
        "minutes": minutes,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    lo0, lo1, fa0, fa1 = fu["loss"], ft["loss"], fu["fine_acc"], ft["fine_acc"]
    (c0, c1), (a0, a1) = stats["loss"], stats["fine_acc"]
    eu, et = errs["untrained"], errs["trained"]
    ar_txt = f" AR {ars['untrained']['ar']:.3f}->{ars['trained']['ar']:.3f}" if ars else ""
    short = lambda e: f"rot{e['rot_deg_mean']:.1f}deg/t{e['trans_mm_mean']:.1f}mm/mssd{e['mssd_rel_mean']:.3f}d"
    print(
        f"train_smoke: loss {lo0:.2f}->{lo1:.2f} fine_acc {fa0:.3f}->{fa1:.3f} "
        f"(curve, first/last {w} steps: loss {c0:.2f}->{c1:.2f} fine_acc {a0:.3f}->{a1:.3f}) "
        f"pose_err_untrained={short(eu)} pose_err_trained={short(et)}{ar_txt} "
        f"loss_halved={lo1 <= 0.5 * lo0} acc_rose={fa1 > fa0} "
        f"trained_better={et['mssd_rel_mean'] < eu['mssd_rel_mean']} minutes={minutes:.1f} "
        f"cpu='{cpu['model']}' cores={os.cpu_count()}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
