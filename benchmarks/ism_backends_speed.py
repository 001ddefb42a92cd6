"""Speed of the official ISM backends (random weights in the official layouts; speed does not depend on them).

    python benchmarks/ism_backends_speed.py                              # every backend, CPU
    python benchmarks/ism_backends_speed.py --backends dinov2 --crops 16 --precisions float32 bfloat16
    python benchmarks/ism_backends_speed.py --backends dinov2 --device cuda --archs vitl14 --precisions float32 float16

One function per backend (``bench_<name>(args) -> list of result rows``), registered in
``BACKENDS``; ``--backends`` picks which run. Each row is printed as it is measured; ``--json``
also writes all rows to a file.

dinov2: ``Dinov2Descriptor`` on ``--crops`` masked 224x224 crops (``--chunk`` per forward pass, as
the pipeline does), per arch and precision: seconds per call and per crop (median of
``--repeats`` calls after one warm-up call), plus the model build time (meta-device timm model,
official state_dict converted and loaded strictly).

sam: ``SamSegmenter`` (official AMG settings unless ``--sam-keep-all``) on one ``--sam-size`` synthetic
image, per model and precision (bf16/fp16 = autocast of the image encoder): wall seconds and process
CPU seconds of one automatic-mask-generation call (after one untimed call unless ``--sam-no-warmup``),
the image-encoder share of it (``SamPredictor.set_image``) and the proposal count (random weights,
so the count says nothing about quality; ``--sam-keep-all`` keeps every mask up to NMS, an upper
bound of the post-processing cost).

fastsam: ``FastSamSegmenter`` on one ``--fastsam-size`` synthetic image, per model (random weights in
the FastSAM-s / FastSAM-x layouts, scaled to give ``--fastsam-max-det`` proposals, the upper bound of
the mask post-processing), precision and ``--fastsam-imgsz``: wall and process CPU seconds per call
(median of ``--repeats`` after one warm-up call) and the checkpoint load time.
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _sync(device: torch.device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, device: torch.device, repeats: int) -> list[float]:
    fn()  # warm-up (allocations, autocast caches, cuDNN)
    _sync(device)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t)
    return times


def _emit(row: dict, device: torch.device) -> dict:
    """Print one result line; on CUDA add (and reset) the peak allocated memory."""
    if device.type == "cuda":
        row["peak_cuda_gb"] = torch.cuda.max_memory_allocated(device) / 2**30
        torch.cuda.reset_peak_memory_stats(device)
    print("  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
    return row


# ------------------------------------------------------------------------------------------ dinov2
def _random_official_dinov2(arch: str, seed: int = 0) -> dict[str, torch.Tensor]:
    from sam6d.description.dinov2 import official_layout

    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(s, generator=g) * 0.02 for k, s in official_layout(arch).items()}


def _dinov2_inputs(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.arange(224.0), torch.arange(224.0), indexing="ij")
    masks = ((yy - 112) ** 2 + (xx - 112) ** 2 < 100**2).float().expand(n, 224, 224).contiguous()
    return torch.rand(n, 3, 224, 224, generator=g) * masks[:, None], masks


def bench_dinov2(args) -> list[dict]:
    from sam6d.description.dinov2 import Dinov2Config, Dinov2Descriptor

    device = torch.device(args.device)
    crops, masks = _dinov2_inputs(args.crops)
    rows = []
    for arch in args.archs:
        sd = _random_official_dinov2(arch)
        for precision in args.precisions:
            t = time.perf_counter()
            desc = Dinov2Descriptor(
                Dinov2Config(arch=arch, precision=precision, chunk=args.chunk, device=args.device), state_dict=sd
            )
            build = time.perf_counter() - t
            c, m = crops.to(device), masks.to(device)
            times = _timed(functools.partial(desc, c, m), device, args.repeats)
            med = statistics.median(times)
            row = {
                "backend": "dinov2",
                "arch": arch,
                "precision": precision,
                "device": str(device),
                "threads": torch.get_num_threads(),
                "crops": args.crops,
                "chunk": args.chunk,
                "build_s": build,
                "call_s": med,
                "per_crop_ms": 1000 * med / args.crops,
            }
            rows.append(_emit(row, device))
            del desc
        del sd
    return rows


# ------------------------------------------------------------------------------------------ sam
def _sam_image(width: int, height: int):
    import numpy as np

    rgb = np.zeros((height, width, 3), np.uint8)
    rgb[:] = np.linspace(40, 90, width, dtype=np.uint8)[None, :, None]
    yy, xx = np.mgrid[:height, :width]
    for i, (cy, cx, r) in enumerate([(0.3, 0.25, 0.12), (0.6, 0.6, 0.18), (0.25, 0.75, 0.1), (0.75, 0.2, 0.15)]):
        disc = (yy - cy * height) ** 2 + (xx - cx * width) ** 2 < (r * height) ** 2
        rgb[disc] = ((70 * i + 200) % 256, (90 * i + 40) % 256, (130 * i + 90) % 256)
    return rgb


def _synthetic_observation(size: str):
    """Observation of ``_sam_image`` for a "WIDTHxHEIGHT" string: flat 0.7 m depth, 600 px focal length.
    Returns (observation, width, height)."""
    import numpy as np

    from sam6d.types import Observation

    width, height = (int(v) for v in size.lower().split("x"))
    K = np.array([[600.0, 0, (width - 1) / 2], [0, 600.0, (height - 1) / 2], [0, 0, 1]])
    return Observation(_sam_image(width, height), np.full((height, width), 0.7, np.float32), K), width, height


def bench_sam(args) -> list[dict]:
    from segment_anything import sam_model_registry

    from sam6d.segmentation.sam import SamSegmenter, SamSegmenterConfig

    device = torch.device(args.device)
    obs, width, height = _synthetic_observation(args.sam_size)
    keep = {"pred_iou_thresh": 0.0, "stability_score_thresh": 0.0} if args.sam_keep_all else {}
    rows = []
    for model_type in args.sam_models:
        torch.manual_seed(0)
        t = time.perf_counter()
        model = sam_model_registry[model_type](checkpoint=None)  # random weights, official layout
        build = time.perf_counter() - t
        model.to(device)
        for precision in args.sam_precisions:
            seg = SamSegmenter(
                SamSegmenterConfig(
                    model_type=model_type,
                    points_per_side=args.sam_points_per_side,
                    precision=precision,
                    device=args.device,
                    **keep,
                ),
                model=model,
            )
            if not args.sam_no_warmup:
                seg(obs)
            predictor, enc = seg.generator.predictor, []
            set_image = predictor.set_image

            # the image encoder's share of the call
            def timed_set_image(image, *a, _set_image=set_image, _enc=enc, **kw):
                t0 = time.perf_counter()
                _set_image(image, *a, **kw)
                _sync(device)
                _enc.append(time.perf_counter() - t0)

            predictor.set_image = timed_set_image
            _sync(device)
            t, c = time.perf_counter(), time.process_time()
            p = seg(obs)
            _sync(device)
            call, cpu = time.perf_counter() - t, time.process_time() - c
            enc = sum(enc)
            row = {
                "backend": "sam",
                "model": model_type,
                "precision": precision,
                "device": str(device),
                "threads": torch.get_num_threads(),
                "image": f"{width}x{height}",
                "points_per_side": args.sam_points_per_side,
                "keep_all": bool(args.sam_keep_all),
                "build_s": build,
                "call_s": call,
                "cpu_s": cpu,
                "encoder_s": enc,
                "proposals": len(p),
            }
            rows.append(_emit(row, device))
            del seg
        del model
    return rows


# ------------------------------------------------------------------------------------------ fastsam
def bench_fastsam(args) -> list[dict]:
    """FastSamSegmenter on one synthetic image: wall and process-CPU seconds per call (median of
    --repeats after one warm-up call, which also sets up ultralytics' predictor and fuses Conv+BN).
    The random weights give --fastsam-max-det proposals, so the mask post-processing is at its
    upper bound."""
    import tempfile

    from sam6d.segmentation.fastsam import FastSamConfig, FastSamSegmenter
    from sam6d.testing import write_random_checkpoint

    device = torch.device(args.device)
    obs, width, height = _synthetic_observation(args.fastsam_size)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for model in args.fastsam_models:
            path = Path(tmp) / f"{model}.pt"
            write_random_checkpoint(path, model)
            for precision in args.fastsam_precisions:
                for imgsz in args.fastsam_imgsz:
                    t = time.perf_counter()
                    seg = FastSamSegmenter(
                        FastSamConfig(
                            model=model,
                            weights=str(path),
                            imgsz=imgsz,
                            max_det=args.fastsam_max_det,
                            precision=precision,
                            retina_masks=args.fastsam_retina,
                            device=args.device,
                        )
                    )
                    load = time.perf_counter() - t
                    seg(obs)  # warm-up: predictor setup, fuse, allocations
                    walls, cpus, n = [], [], 0
                    for _ in range(args.repeats):
                        _sync(device)
                        t, c = time.perf_counter(), time.process_time()
                        n = len(seg(obs))
                        _sync(device)
                        walls.append(time.perf_counter() - t)
                        cpus.append(time.process_time() - c)
                    row = {
                        "backend": "fastsam",
                        "model": model,
                        "precision": precision,
                        "device": str(device),
                        "threads": torch.get_num_threads(),
                        "image": f"{width}x{height}",
                        "imgsz": imgsz,
                        "retina_masks": bool(args.fastsam_retina),
                        "load_s": load,
                        "call_s": statistics.median(walls),
                        "cpu_s": statistics.median(cpus),
                        "proposals": n,
                    }
                    rows.append(_emit(row, device))
                    del seg
    return rows


BACKENDS = {"dinov2": bench_dinov2, "sam": bench_sam, "fastsam": bench_fastsam}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=list(BACKENDS))
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--repeats", type=int, default=2, help="timed calls after one warm-up call")
    p.add_argument("--json", default=None, help="write all result rows to this file")
    g = p.add_argument_group("dinov2")
    g.add_argument("--archs", nargs="+", default=["vits14", "vitl14"], choices=["vits14", "vitb14", "vitl14", "vitg14"])
    g.add_argument(
        "--precisions", nargs="+", default=["float32", "bfloat16"], choices=["float32", "bfloat16", "float16"]
    )
    g.add_argument("--crops", type=int, default=16, help="crops per call")
    g.add_argument("--chunk", type=int, default=16, help="crops per forward pass")
    g = p.add_argument_group("sam")
    g.add_argument("--sam-models", nargs="+", default=["vit_b"], choices=["vit_b", "vit_l", "vit_h"])
    g.add_argument(
        "--sam-precisions", nargs="+", default=["float32", "bfloat16"], choices=["float32", "bfloat16", "float16"]
    )
    g.add_argument("--sam-size", default="640x480", help="synthetic image WIDTHxHEIGHT")
    g.add_argument("--sam-points-per-side", type=int, default=32)
    g.add_argument("--sam-keep-all", action="store_true", help="no IoU / stability filters (upper bound)")
    g.add_argument("--sam-no-warmup", action="store_true", help="time the first call (saves one call)")
    g = p.add_argument_group("fastsam")
    g.add_argument(
        "--fastsam-models", nargs="+", default=["FastSAM-s", "FastSAM-x"], choices=["FastSAM-s", "FastSAM-x"]
    )
    g.add_argument("--fastsam-precisions", nargs="+", default=["float32"], choices=["float32", "bfloat16", "float16"])
    g.add_argument("--fastsam-imgsz", nargs="+", type=int, default=[640], help="network input long side(s)")
    g.add_argument("--fastsam-size", default="640x480", help="synthetic image WIDTHxHEIGHT")
    g.add_argument("--fastsam-max-det", type=int, default=200)
    g.add_argument("--fastsam-retina", action="store_true", help="ultralytics full-resolution masks")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = []
    for name in args.backends:
        print(f"== {name}", flush=True)
        with torch.inference_mode():
            rows += BACKENDS[name](args)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
