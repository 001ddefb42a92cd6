"""Accuracy on hard synthetic BOP sets that look like LM-O / T-LESS / YCB-V: one table of
dataset preset x pipeline preset -> AR, AR_VSD, AR_MSSD, AR_MSPD, mask mAP, seconds per image.

    python benchmarks/accuracy.py                                   # builtin on lmo/tless/ycbv-like
    python benchmarks/accuracy.py --pipelines builtin builtin-refined --scenes 8 --images 4 --workers 2
    python benchmarks/accuracy.py --presets dense-pile --pipelines builtin

The sets are made by ``sam6d synth`` presets (``sam6d/data/synth_presets.py``) with fixed seeds into
OUT/data/<preset> (reused when complete for the same size and seed), evaluated by
``sam6d.eval.runner.run_dataset`` into OUT/eval/<preset>/<pipeline> (resumable), and the table is
written to OUT/results.json and OUT/results.md. Seconds per image are the pipeline's own (reading +
all stages, onboarding excluded) as stored in the BOP19 CSV.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

DEFAULT_PRESETS = ("lmo-like", "tless-like", "ycbv-like")
SEED = {"lmo-like": 11, "tless-like": 12, "ycbv-like": 13, "dense-pile": 14}  # fixed per preset
SIMD = (
    "sse4_2",
    "avx",
    "avx2",
    "fma",
    "f16c",
    "avx512f",
    "avx512bw",
    "avx512vl",
    "avx512_vnni",
    "avx512_bf16",
    "amx_tile",
    "amx_bf16",
    "amx_int8",
)


def cpu_info() -> dict:
    """CPU model, the SIMD flags torch kernels care about, and the core count."""
    model, flags = platform.processor() or "unknown", []
    try:
        text = Path("/proc/cpuinfo").read_text()
        for line in text.splitlines():
            if line.startswith("model name") and model in ("unknown", "", "x86_64"):
                model = line.split(":", 1)[1].strip()
            if line.startswith("flags"):
                flags = line.split(":", 1)[1].split()
                break
    except OSError:
        pass
    return {
        "model": model,
        "simd_flags": [f for f in SIMD if f in flags],
        "n_flags": len(flags),
        "cpu_count": os.cpu_count(),
    }


def _make_scenes(preset: str, root: str, scene_ids: list[int], n_scenes: int, images: int, seed: int) -> int:
    """Process-pool entry: synthesize ``scene_ids`` of a preset into ``root``."""
    import torch

    torch.set_num_threads(1)
    from sam6d.data.synth import synthesize
    from sam6d.data.synth_presets import preset_objects, synth_preset

    cfg = synth_preset(preset, n_scenes=n_scenes, images_per_scene=images, seed=seed, scene_ids=tuple(scene_ids))
    synthesize(preset_objects(preset), root, cfg, progress=False, targets=False)  # written once all are done
    return len(scene_ids)


def ensure_dataset(
    preset: str, root: Path, n_scenes: int, images: int, workers: int, seed: int | None = None
) -> tuple[Path, bool]:
    """The preset's dataset under ``root`` (made unless a complete one of the same size/seed is there);
    ``seed`` defaults to the preset's benchmark seed (``SEED``); returns (root, made_now)."""
    import hashlib
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from sam6d.data.bop_writer import write_targets
    from sam6d.data.synth_presets import synth_preset

    seed = SEED.get(preset, 0) if seed is None else seed
    cfg = repr(synth_preset(preset, n_scenes=n_scenes, images_per_scene=images, seed=seed))
    stamp = {
        "preset": preset,
        "scenes": n_scenes,
        "images": images,
        "seed": seed,
        "version": 1,
        "config_sha1": hashlib.sha1(cfg.encode()).hexdigest(),
    }
    marker = root / "complete.json"
    if marker.is_file() and json.loads(marker.read_text()) == stamp:
        return root, False
    if root.exists():
        shutil.rmtree(root)
    t0 = time.perf_counter()
    chunks = [list(range(n_scenes))[k :: max(1, workers)] for k in range(max(1, workers))]
    chunks = [c for c in chunks if c]
    if len(chunks) == 1:
        _make_scenes(preset, str(root), chunks[0], n_scenes, images, stamp["seed"])
    else:
        with ProcessPoolExecutor(len(chunks), mp_context=get_context("spawn")) as pool:
            for f in [pool.submit(_make_scenes, preset, str(root), c, n_scenes, images, stamp["seed"]) for c in chunks]:
                f.result()
    write_targets(root)  # every scene on disk, whichever worker wrote it
    marker.write_text(json.dumps(stamp))
    print(
        f"  {preset}: {n_scenes} scenes x {images} images made in {time.perf_counter() - t0:.0f}s -> {root}", flush=True
    )
    return root, True


def dataset_stats(root: Path) -> dict:
    """Instances, their visible fractions and valid-depth share, and apparent sizes, over the set."""
    import numpy as np

    vis, valid, size = [], [], []
    for info_path in sorted((root / "test").glob("*/scene_gt_info.json")):
        for recs in json.loads(info_path.read_text()).values():
            for r in recs:
                if r["px_count_all"] == 0:
                    continue
                vis.append(r["visib_fract"])
                valid.append(r["px_count_valid"] / r["px_count_all"])
                size.append(max(r["bbox_obj"][2:]))
    vis, valid, size = map(np.asarray, (vis, valid, size))
    targets = json.loads((root / "test_targets_bop19.json").read_text())
    return {
        "instances_in_view": int(len(vis)),
        "targets": int(sum(t["inst_count"] for t in targets)),
        "visib_0.1_0.6": float(((vis >= 0.1) & (vis < 0.6)).mean()) if len(vis) else 0.0,
        "median_visib": float(np.median(vis)) if len(vis) else 0.0,
        "median_valid_depth": float(np.median(valid)) if len(valid) else 0.0,
        "under_60px": float((size < 60).mean()) if len(size) else 0.0,
    }


def evaluate(
    root: Path, out: Path, pipeline: str, workers: int, device: str | None, settings: list[str] | None = None
) -> dict:
    """Run + score one pipeline preset (with dotted ``settings``) on one dataset; the row of the table."""
    from sam6d.eval.runner import run_dataset

    paths = run_dataset(
        root,
        out,
        preset=pipeline,
        workers=workers,
        progress=False,
        overrides={"device": device} if device else None,
        settings=settings or None,
    )
    bop, coco = paths["summary"]["bop19"], paths["summary"].get("coco") or {}
    return {
        "AR": bop.get("bop19_average_recall"),
        "AR_VSD": bop.get("bop19_average_recall_vsd"),
        "AR_MSSD": bop.get("bop19_average_recall_mssd"),
        "AR_MSPD": bop.get("bop19_average_recall_mspd"),
        "mask_mAP": (coco.get("segm") or {}).get("mAP"),
        "s_per_image": bop.get("bop19_average_time_per_image"),
        "n_images": paths["n_images"],
        "run_s": paths["seconds"],
    }


def _f(v, nd: int = 3) -> str:
    return "-" if v is None else f"{float(v):.{nd}f}"


def table(rows: list[dict]) -> str:
    """Markdown table of the rows."""
    head = "| dataset | pipeline | AR | AR_VSD | AR_MSSD | AR_MSPD | mask mAP | s/image | images |"
    lines = [head, "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['dataset']} | {r['pipeline']} | {_f(r['AR'])} | {_f(r['AR_VSD'])} | {_f(r['AR_MSSD'])} | "
            f"{_f(r['AR_MSPD'])} | {_f(r['mask_mAP'])} | {_f(r['s_per_image'], 1)} | {r['n_images']} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=list(DEFAULT_PRESETS), help="synth presets (dataset rows)")
    ap.add_argument("--pipelines", nargs="+", default=["builtin"], help="pipeline presets (sam6d.config.PRESETS)")
    ap.add_argument("--scenes", type=int, default=4, help="scenes per dataset preset (default 4)")
    ap.add_argument("--images", type=int, default=3, help="images per scene (default 3)")
    ap.add_argument("--workers", type=int, default=1, help="processes for generation and evaluation")
    ap.add_argument("--device", default=None, help="torch device for the pipelines (default: the preset's)")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="pipeline setting applied to every pipeline (e.g. pose.keep_per_object=4); repeatable",
    )
    ap.add_argument("--label", default=None, help="name of the pipeline column when --set is given")
    ap.add_argument("--out", type=Path, default=Path("out/accuracy"))
    args = ap.parse_args(argv)

    import torch

    from sam6d.config import PRESETS
    from sam6d.data.synth_presets import SYNTH_PRESETS

    bad = [p for p in args.pipelines if p not in PRESETS] + [p for p in args.presets if p not in SYNTH_PRESETS]
    if bad:
        print(
            f"unknown preset(s) {bad}; pipelines: {sorted(PRESETS)}; datasets: {list(SYNTH_PRESETS)}", file=sys.stderr
        )
        return 2
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(1, args.workers)))
    cpu = cpu_info()
    print(
        f"CPU: {cpu['model']} ({cpu['cpu_count']} logical cores), SIMD flags: {' '.join(cpu['simd_flags'])}; "
        f"torch {torch.__version__}, {torch.get_num_threads()} threads",
        flush=True,
    )
    t_all = time.perf_counter()
    rows, stats = [], {}
    for ds_name in args.presets:
        root, made = ensure_dataset(ds_name, args.out / "data" / ds_name, args.scenes, args.images, args.workers)
        stats[ds_name] = dataset_stats(root)
        print(f"  {ds_name}: {SYNTH_PRESETS[ds_name].stresses}; {json.dumps(stats[ds_name])}", flush=True)
        for pipe in args.pipelines:
            name = args.label or (f"{pipe}+" + "+".join(args.set) if args.set else pipe)
            ev = args.out / "eval" / ds_name / name.replace("/", "_")
            if made and ev.exists():
                shutil.rmtree(ev)  # results of an older version of this dataset
            t0 = time.perf_counter()
            scores = evaluate(root, ev, pipe, args.workers, args.device, args.set)
            row = {"dataset": ds_name, "pipeline": name, **scores}
            rows.append(row)
            print(f"  {ds_name} x {name}: AR {_f(row['AR'])} ({time.perf_counter() - t0:.0f}s)", flush=True)
    md = table(rows)
    print("\n" + md)
    res = {
        "cpu": cpu,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "scenes": args.scenes,
        "images_per_scene": args.images,
        "seeds": {p: SEED.get(p, 0) for p in args.presets},
        "dataset_stats": stats,
        "rows": rows,
        "total_s": time.perf_counter() - t_all,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(res, indent=1))
    (args.out / "results.md").write_text(
        f"# Accuracy on hard synthetic sets\n\nCPU: {cpu['model']}, {cpu['cpu_count']} cores, SIMD "
        f"{' '.join(cpu['simd_flags'])}; {args.scenes} scenes x {args.images} images per set.\n\n{md}\n"
    )
    print(f"\n{time.perf_counter() - t_all:.0f}s in all -> {args.out}/results.json, results.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
