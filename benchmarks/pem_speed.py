"""Speed and memory of the full-size SAM-6D pose model (random weights; the speed does not depend on them).

    python benchmarks/pem_speed.py                       # 1, 8, 32 instances; float32 and bfloat16
    python benchmarks/pem_speed.py --device cuda --precision float32 float16 bfloat16

Each measurement runs in a fresh subprocess, so "peak" is that process's peak resident memory
(model weights included; on CUDA also the peak allocated GPU memory). Instances go through the
network ``--chunk`` at a time, as the pipeline does. Also prints the 42-view template-feature time
and the accuracy cost of reduced precision against float32 on identical inputs.
"""

from __future__ import annotations

import argparse
import copy
import json
import resource
import subprocess
import sys
import time

import torch


def _synthetic(n: int, gen: torch.Generator):
    """An object (box-like point cloud, radius ~0.1 m) and n observed instances of it at ~0.7 m."""
    po = (torch.rand(2048, 3, generator=gen) - 0.5) * torch.tensor([0.16, 0.10, 0.06])
    side = torch.randint(0, 3, (2048,), generator=gen)
    po[torch.arange(2048), side] = torch.sign(po[torch.arange(2048), side]) * torch.tensor([0.08, 0.05, 0.03])[side]
    fo = torch.randn(2048, 256, generator=gen)
    pts = []
    for _ in range(n):
        q = torch.randn(4, generator=gen)
        q = q / q.norm()
        w, x, y, z = q
        R = torch.tensor(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        t = torch.tensor([0.0, 0.0, 0.7]) + 0.05 * torch.randn(3, generator=gen)
        pts.append(po[torch.randperm(2048, generator=gen)] @ R.T + t + 0.001 * torch.randn(2048, 3, generator=gen))
    batch = {
        "pts": torch.stack(pts),
        "rgb": torch.randn(n, 3, 224, 224, generator=gen),
        "rgb_choose": torch.randint(0, 224 * 224, (n, 2048), generator=gen),
    }
    return po[None], fo[None], po[None, :1024], batch


def _peak(device: torch.device) -> dict:
    out = {"peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}
    if device.type == "cuda":
        out["peak_cuda_gb"] = torch.cuda.max_memory_allocated(device) / 2**30
    return out


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _autocast(device, precision):
    import contextlib

    dtype = {"float32": None, "bfloat16": torch.bfloat16, "float16": torch.float16}[precision]
    return contextlib.nullcontext() if dtype is None else torch.autocast(device.type, dtype=dtype)


def _accuracy(model, model32, batch, po, fo, model_pts, obj, device, precision) -> dict:
    """Reduced precision against float32 on the same 8 instances and hypothesis uniforms.

    With random weights the coarse stage's discrete choices (hypothesis argmax) are near-ties, so
    whole poses are not comparable; the fine stage is continuous, so it is also run from the
    float32 coarse pose to measure what the precision alone costs there.
    """
    b = {k: v[:8].to(device) for k, v in batch.items()}
    u = torch.rand(b["pts"].shape[0], 3 * model.config.n_proposal1, generator=torch.Generator().manual_seed(1)).to(
        device
    )
    mp = model_pts.to(device)
    with torch.inference_mode():
        obj32 = model32.prepare_object(po.to(device), fo.to(device))
        r32 = model32.estimate(b["pts"], b["rgb"], b["rgb_choose"], mp, obj32, uniforms=u, return_details=True)
        with _autocast(device, precision):
            r16 = model.estimate(b["pts"], b["rgb"], b["rgb_choose"], mp, obj, uniforms=u, return_details=True)
            obs = model.observe(r16["dense_pm"], r16["dense_fm"])
            model_n = mp / (obj.radius[:, None, None] + 1e-6)
            _, fine, _ = model.fine(obs, obj, model_n, r32["init_R"], r32["init_t"])
    R32, t32 = r32["pred_R"].double(), r32["pred_t"].double()
    cos = ((R32.transpose(1, 2) @ fine.R.double()).diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2
    ang = torch.rad2deg(torch.arccos(cos.clamp(-1, 1)))
    t16 = fine.t.double() * (obj.radius.double() + 1e-6)
    rel = lambda a, ref: float((a.float() - ref.float()).abs().max() / ref.float().abs().max())  # noqa: E731
    return {
        "feature_max_rel_err": rel(r16["dense_fm"], r32["dense_fm"]),
        "coarse_logit_max_abs_err": float((r16["coarse_logits"].float() - r32["coarse_logits"]).abs().max()),
        "fine_logit_max_abs_err": float((r16["fine_logits"].float() - r32["fine_logits"]).abs().max()),
        "fine_label_agreement": float((r16["fine_label1"] == r32["fine_label1"]).float().mean()),
        "same_init_rot_diff_deg_max": float(ang.max()),
        "same_init_t_diff_mm_max": float((t16 - t32).abs().max() * 1000),
        "score_diff_max": float((fine.score.float() - r32["pred_pose_score"].float()).abs().max()),
    }


def worker(args) -> dict:
    from sam6d.pose.pem.estimator import cast_matmul_weights, run_chunked
    from sam6d.pose.pem.model import build_pem

    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    model = build_pem().to(device).eval()
    model32 = copy.deepcopy(model) if args.task == "accuracy" else None
    if args.precision != "float32":  # as the pipeline's estimator does
        cast_matmul_weights(model, {"bfloat16": torch.bfloat16, "float16": torch.float16}[args.precision])
    gen = torch.Generator().manual_seed(0)
    if args.task == "templates":
        rgb = torch.randn(42, 3, 224, 224, generator=gen).to(device)
        pts = (torch.rand(42, 5000, 3, generator=gen) - 0.5).mul(0.2).to(device)
        choose = torch.randint(0, 224 * 224, (42, 5000), generator=gen).to(device)
        times = []
        for _ in range(args.repeats):
            _sync(device)
            t0 = time.perf_counter()
            with torch.inference_mode(), _autocast(device, args.precision):
                model.feature_extraction.object_features(rgb, pts, choose, npoint=2048)
            _sync(device)
            times.append(time.perf_counter() - t0)
        return {"template_features_s": min(times), **_peak(device)}
    po, fo, model_pts, batch = _synthetic(args.n, gen)
    with torch.inference_mode(), _autocast(device, args.precision):
        obj = model.prepare_object(po.to(device), fo.to(device))
    times = []
    for _ in range(args.repeats):
        _sync(device)
        t0 = time.perf_counter()
        with _autocast(device, args.precision):
            R, t, s = run_chunked(model, batch, model_pts.to(device), obj, args.chunk, torch.Generator().manual_seed(1))
        _sync(device)
        times.append(time.perf_counter() - t0)
    out = {"per_instance_s": min(times) / args.n, "total_s": min(times), **_peak(device)}
    if args.task == "accuracy":
        out.update(_accuracy(model, model32, batch, po, fo, model_pts, obj, device, args.precision))
    return out


def run(task: str, n: int, precision: str, args) -> dict:
    cmd = [
        sys.executable,
        __file__,
        "--worker",
        task,
        "--n",
        str(n),
        "--precision",
        precision,
        "--device",
        args.device,
        "--chunk",
        str(args.chunk),
        "--threads",
        str(args.threads),
        "--repeats",
        str(args.repeats),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"worker failed: {' '.join(cmd)}\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--instances", type=int, nargs="+", default=[1, 8, 32])
    p.add_argument("--precision", nargs="+", default=["float32", "bfloat16"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--chunk", type=int, default=8)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--n", type=int, default=1, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        args.task = args.worker
        args.precision = args.precision[0]
        print(json.dumps(worker(args)))
        return
    print(f"device={args.device} threads={args.threads} chunk={args.chunk} torch={torch.__version__}")
    for prec in args.precision:
        for n in args.instances:
            r = run("speed", n, prec, args)
            line = (
                f"pem {prec:8s} instances={n:3d}  {r['per_instance_s']:.3f} s/instance  "
                f"total {r['total_s']:.2f} s  peak_rss {r['peak_rss_gb']:.2f} GB"
            )
            print(line + (f"  peak_cuda {r['peak_cuda_gb']:.2f} GB" if "peak_cuda_gb" in r else ""), flush=True)
        r = run("templates", 0, prec, args)
        print(
            f"pem {prec:8s} template features (42 views x 5000 pts -> 2048)  {r['template_features_s']:.2f} s  "
            f"peak_rss {r['peak_rss_gb']:.2f} GB",
            flush=True,
        )
        if prec != "float32":
            r = run("accuracy", 8, prec, args)
            print(
                f"pem {prec:8s} vs float32 (8 instances, random weights): feature max rel err "
                f"{r['feature_max_rel_err']:.1e}, coarse logits max err {r['coarse_logit_max_abs_err']:.3f}, "
                f"fine logits max err {r['fine_logit_max_abs_err']:.3f}, fine labels agree "
                f"{100 * r['fine_label_agreement']:.1f} %; from the same coarse pose: rotation diff max "
                f"{r['same_init_rot_diff_deg_max']:.3f} deg, t diff max {r['same_init_t_diff_mm_max']:.2f} mm, "
                f"pose score diff max {r['score_diff_max']:.3f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
