"""Throughput of PEM training: data loading (samples/s) and training steps (samples/s).

    python benchmarks/train_speed.py [--data DIR] [--model base] [--batch 2] [--steps 2] [--workers 0 4]

Without --data, a small `sam6d synth` set (1 object, 8 images, 640x480) is made in a temporary
folder. Data loading is timed in the main process and through a DataLoader with each --workers
count (full per-sample processing: 2048 observed / 5000 template points, colour augmentation).
A training step is forward + loss + backward + Adam on --batch samples after one warm-up step.
Last line: ``train_speed: device=<d> model=<m> data_sps=<main>,<w workers>... step_sps=<s>``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _make_data(folder: Path) -> Path:
    from sam6d.data import procedural
    from sam6d.data.synth import SynthConfig, synthesize

    synthesize(
        [procedural.toolbox(1)], folder, SynthConfig(n_scenes=2, images_per_scene=4, split="train_pbr"), progress=False
    )
    return folder


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--model", default="base", help="base | small | tiny")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--steps", type=int, default=2)
    p.add_argument("--samples", type=int, default=16, help="samples timed per data measurement")
    p.add_argument("--workers", type=int, nargs="*", default=[0, 4])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--amp", default="none", choices=["none", "bf16"])
    args = p.parse_args(argv)
    from torch.utils.data import DataLoader

    from sam6d.training.config import TrainConfig, sample_config
    from sam6d.training.data import PemTrainDataset, open_train_source
    from sam6d.training.loss import PemLoss
    from sam6d.training.noise import PoseNoise
    from sam6d.training.schedule import build_optimizer
    from sam6d.training.trainer import build_model

    tmp = tempfile.TemporaryDirectory() if args.data is None else None
    data = args.data or _make_data(Path(tmp.name))
    cfg = TrainConfig(data=str(data), model=args.model)
    src = open_train_source(data)
    src.templates.prepare()
    ds = PemTrainDataset(src, sample_config(cfg), seed=0, length=max(args.samples, args.batch * (args.steps + 1)))
    rates = []
    for w in args.workers:
        n = args.samples
        if w == 0:
            t = time.perf_counter()
            for i in range(n):
                ds[i]
        else:
            dl = DataLoader(ds, batch_size=1, num_workers=w, worker_init_fn=lambda _: torch.set_num_threads(1))
            it = iter(dl)
            next(it)  # workers started
            t = time.perf_counter()
            for _ in range(n - 1):
                next(it)
            n -= 1
        rates.append(n / (time.perf_counter() - t))
        print(f"data loading, {w} workers: {rates[-1]:.2f} samples/s")
    dev = torch.device(args.device)
    net = build_model(cfg).to(dev).train()
    loss_fn = PemLoss()
    opt = build_optimizer(net.parameters())
    batches = [
        torch.utils.data.default_collate([ds[i * args.batch + k] for k in range(args.batch)])
        for i in range(args.steps + 1)
    ]
    ctx = (
        torch.autocast(dev.type, dtype=torch.bfloat16)
        if args.amp == "bf16"
        else torch.autocast(dev.type, enabled=False)
    )
    times = []
    for i, b in enumerate(batches):
        b = {k: v.to(dev) for k, v in b.items() if k != "n_replaced"}
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        opt.zero_grad()
        with ctx:
            lo = loss_fn(net.train_forward(b, PoseNoise(torch.Generator().manual_seed(i))))
        lo.loss.backward()
        opt.step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
        print(f"step {i}: {times[-1]:.2f} s, loss {float(lo.loss.detach()):.3f}")
    step_sps = args.batch / (sum(times[1:]) / max(1, len(times) - 1))
    mem = f" peak_mem={torch.cuda.max_memory_allocated() / 2**30:.1f}GiB" if dev.type == "cuda" else ""
    print(
        f"train_speed: device={dev.type} threads={torch.get_num_threads()} model={args.model} batch={args.batch} "
        f"data_sps={','.join(f'{w}w:{r:.2f}' for w, r in zip(args.workers, rates))} step_sps={step_sps:.3f}{mem}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
