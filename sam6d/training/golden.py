"""Parity of the training step with the official one (`pem_train.pt`, tests/data/vectors/README.md §6).

    python -m sam6d.training.golden --make-subset SRC/pem_train.pt DST/pem_train_subset.pt

* `load_train_vectors(folder)`: the full `pem_train.pt` if present, else `pem_train_subset.pt`
  (the small copy kept in `tests/data/vectors`: uint8 crops, no per-block matrices, the weights
  taken from `pem_small.pt`, whose state_dict the README states is bit-identical).
* `run_train_step(d)`: the official iteration on the stored batch: `model.train()`, the training
  forward with the stored initial pose injected, `PemLoss`, backward, one Adam step, one scheduler
  step. Returns a `StepResult`.
* `compare_train_step(d, res)`: every check with the README tolerances -> list of `Check`.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["Check", "StepResult", "make_subset", "load_train_vectors", "run_train_step", "compare_train_step"]

FULL_FILE = "pem_train.pt"
SUBSET_FILE = "pem_train_subset.pt"
_RGB_KEYS = ("rgb", "tem1_rgb", "tem2_rgb")
_MEAN = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1)
_STD = torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)


def _state_checksum(sd: dict[str, torch.Tensor]) -> float:
    return float(sum(v.double().abs().sum() for v in sd.values()))


def _to_u8(x: torch.Tensor) -> torch.Tensor:
    """Normalised crop -> the uint8 image it came from (exact: the official crops are uint8 resizes)."""
    u = torch.round((x * _STD + _MEAN) * 255).clamp(0, 255).to(torch.uint8)
    if not torch.equal(_from_u8(u), x):
        raise ValueError("crop is not an exact ImageNet-normalised uint8 image")
    return u


def _from_u8(u: torch.Tensor) -> torch.Tensor:
    """torchvision ToTensor + Normalize, in their operation order."""
    return u.float().div(255).sub(_MEAN).div(_STD)


def make_subset(full: dict[str, Any]) -> dict[str, Any]:
    """The ~2.5 MB part of `pem_train.pt` that the unit tests need (all gradients kept)."""
    inputs = {}
    for k, v in full["inputs"].items():
        if k in _RGB_KEYS:
            inputs[k + "_u8"] = _to_u8(v)
        elif v.dtype == torch.int64:
            inputs[k + "_i32"] = v.to(torch.int32)
        else:
            inputs[k] = v
    li = {}
    for s in ("coarse", "fine"):
        src = full["loss_internals"][s]
        li[s] = {k: src[k] for k in ("dis1", "dis2", "label1", "label2", "n_bg_label1", "n_bg_label2")}
        li[s]["label1"], li[s]["label2"] = li[s]["label1"].to(torch.int16), li[s]["label2"].to(torch.int16)
        li[s]["blocks"] = [{k: blk[k] for k in ("ce1", "ce2")} for blk in src["blocks"]]
    f = full["features"]
    return {
        "format_version": 1,
        "source": FULL_FILE,
        "config": full["config"],
        "inputs": inputs,
        "state_dict_from": "pem_small.pt",
        "state_dict_abs_sum_f64": _state_checksum(full["state_dict"]),
        "rng": full["rng"],
        "features": {k: f[k] for k in ("radius", "tem_fps_idx", "fps_idx_m", "fps_idx_o")},
        "end_points": full["end_points"],
        "loss": full["loss"],
        "loss_internals": li,
        "grads": full["grads"],
        "grad_none": full["grad_none"],
        "grad_global_norm_f32": full["grad_global_norm_f32"],
        "grad_global_norm_f64": full["grad_global_norm_f64"],
        "bn_buffers_after_forward": full["bn_buffers_after_forward"],
        "optimizer": full["optimizer"],
        "loss_clamp_case": full["loss_clamp_case"],
    }


def load_train_vectors(folder: str | Path) -> dict[str, Any]:
    """The training vectors of `folder` in the full file's layout (see the module docstring)."""
    folder = Path(folder)
    if (folder / FULL_FILE).exists():
        return torch.load(folder / FULL_FILE, weights_only=True)
    if not (folder / SUBSET_FILE).exists():
        raise FileNotFoundError(f"neither {FULL_FILE} nor {SUBSET_FILE} in {folder}")
    d = torch.load(folder / SUBSET_FILE, weights_only=True)
    sd = torch.load(folder / d["state_dict_from"], weights_only=True)["state_dict"]
    if not math.isclose(_state_checksum(sd), d["state_dict_abs_sum_f64"], rel_tol=0, abs_tol=0):
        raise ValueError(f"{d['state_dict_from']} in {folder} is not the state_dict of the training vectors")
    d["state_dict"] = sd
    inputs = {}
    for k, v in d["inputs"].items():
        if k.endswith("_u8"):
            inputs[k[:-3]] = _from_u8(v)
        elif k.endswith("_i32"):
            inputs[k[:-4]] = v.long()
        else:
            inputs[k] = v
    d["inputs"] = inputs
    for s in ("coarse", "fine"):
        li = d["loss_internals"][s]
        li["label1"], li["label2"] = li["label1"].long(), li["label2"].long()
    return d


@dataclass
class StepResult:
    """One training iteration: the net after the step, the loss output, gradients and learning rates."""

    net: torch.nn.Module
    out: Any  # train_forward.TrainOutput
    loss: Any  # loss.LossOutput
    grads: dict[str, torch.Tensor | None]
    grad_norm: float
    bn_after_forward: dict[str, torch.Tensor]
    lr_used: float
    lr_next: float
    params_before: dict[str, torch.Tensor]


@dataclass
class Check:
    name: str
    ok: bool
    diff: float
    how: str


def _build(d: dict[str, Any]):
    from ..pose.pem.model import PemConfig, build_pem

    net = build_pem(PemConfig.from_official(d["config"]))
    net.load_state_dict(d["state_dict"], strict=True)
    return net


def run_train_step(d: dict[str, Any]) -> StepResult:
    """The official iteration (tests/data/vectors/README.md §6.1) on the stored batch, stored initial pose injected."""
    from .loss import PemLoss
    from .schedule import WarmupCosineLR, build_optimizer

    net = _build(d).train()
    before = {k: p.detach().clone() for k, p in net.named_parameters()}
    oc, sc = d["config"]["optimizer"], d["config"]["lr_scheduler"]
    opt = build_optimizer(
        net.parameters(), lr=oc["lr"], betas=tuple(oc["betas"]), eps=oc["eps"], weight_decay=oc["weight_decay"]
    )
    sched = WarmupCosineLR(
        opt, max_iters=sc["max_iters"], warmup_iters=sc["warmup_iters"], warmup_factor=sc["warmup_factor"]
    )
    lr_used = opt.param_groups[0]["lr"]
    opt.zero_grad()
    out = net.train_forward(d["inputs"], (d["rng"]["init_R"], d["rng"]["init_t"]), return_details=True)
    lo = PemLoss(
        d["config"]["model"]["coarse_point_matching"]["loss_dis_thres"],
        d["config"]["model"]["fine_point_matching"]["loss_dis_thres"],
    )(out)
    bn = {k: v.detach().clone() for k, v in net.named_buffers() if "normlayer.bn" in k}
    lo.loss.backward()
    grads = {k: (None if p.grad is None else p.grad.detach().clone()) for k, p in net.named_parameters()}
    gnorm = float(torch.nn.utils.clip_grad_norm_(net.parameters(), float("inf")))
    opt.step()
    sched.step()
    return StepResult(net, out, lo, grads, gnorm, bn, lr_used, opt.param_groups[0]["lr"], before)


def _ulp(x: torch.Tensor) -> torch.Tensor:
    return torch.from_numpy(np.spacing(np.abs(x.detach().cpu().numpy()).astype(np.float32))).to(torch.float64)


def compare_train_step(d: dict[str, Any], res: StepResult) -> list[Check]:
    """Every comparison of `res` with the stored iteration, tests/data/vectors/README.md §6.7 tolerances."""
    from .noise import noisy_pose

    checks: list[Check] = []

    def close(name: str, got, want, atol: float = 0.0, rtol: float = 0.0) -> None:
        got, want = torch.as_tensor(got).detach().double(), torch.as_tensor(want).double()
        if got.shape != want.shape:
            checks.append(Check(name, False, float("inf"), f"shape {tuple(got.shape)} != {tuple(want.shape)}"))
            return
        diff = (got - want).abs()
        ok = bool((diff <= atol + rtol * want.abs()).all())
        how = " ".join(s for s in (f"atol {atol:g}" if atol else "", f"rtol {rtol:g}" if rtol else "") if s)
        checks.append(Check(name, ok, float(diff.max()) if diff.numel() else 0.0, how))

    def equal(name: str, got, want) -> None:
        got, want = torch.as_tensor(got).long(), torch.as_tensor(want).long()
        bad = int((got != want).sum()) if got.shape == want.shape else -1
        checks.append(Check(name, bad == 0, float(bad), "exact (mismatches)"))

    # schedule and noise
    from .schedule import warmup_cosine_factor

    sc = d["config"]["lr_scheduler"]
    lrs = d["optimizer"]["lr_schedule"]["lr_at_iteration"]
    got = [
        d["config"]["optimizer"]["lr"]
        * warmup_cosine_factor(int(k), sc["max_iters"], sc["warmup_iters"], sc["warmup_factor"])
        for k in lrs
    ]
    close(f"lr schedule ({len(lrs)} iterations)", got, list(lrs.values()), atol=1e-12)
    close(
        "lr used at iteration 0 / after one step",
        [res.lr_used, res.lr_next],
        [d["optimizer"]["lr_used_iter0"], d["optimizer"]["lr_after_one_scheduler_step"]],
        atol=1e-12,
    )
    r = d["rng"]
    R, t = noisy_pose(r["gt_R"], r["gt_t_norm"], r["std_rot"], r["angles_deg_raw"], r["trans_noise_raw"])
    close("pose noise from the stored draws: init_R", R, r["init_R"], atol=1e-6)
    close("pose noise from the stored draws: init_t", t, r["init_t"], atol=1e-6)
    out, det = res.out, res.out.details
    close(
        "gt_R / gt_t normalised",
        torch.cat([out.gt_R.flatten(1), out.gt_t], 1),
        torch.cat([r["gt_R"].flatten(1), r["gt_t_norm"]], 1),
        atol=1e-6,
    )
    # features
    f = d["features"]
    close("radius", det["radius"], f["radius"], atol=1e-7)
    for k in ("tem_fps_idx", "fps_idx_m", "fps_idx_o"):
        equal(k, det[k], f[k])
    if "dense_fm" in f:  # full file only
        close("dense_fm", det["dense_fm"], f["dense_fm"], atol=1e-5, rtol=1e-5)
        close("dense_fo", det["dense_fo"], f["dense_fo"], atol=1e-5, rtol=1e-5)
        close(
            "dense_pm_norm / dense_po_norm",
            torch.cat([out.dense_pm, out.dense_po]),
            torch.cat([f["dense_pm_norm"], f["dense_po_norm"]]),
            atol=1e-6,
        )
        close("fine_pe_out_m", det["fine_pe_out_m"], f["fine_pe_out_m"], atol=1e-5, rtol=1e-5)
        close(
            "fine_pe_out_o first 256", det["fine_pe_out_o"][:, :256], f["fine_pe_out_o_first256"], atol=1e-5, rtol=1e-5
        )
    # labels and per-point CE
    li = d["loss_internals"]
    for s, logits in (("coarse", out.coarse_logits), ("fine", out.fine_logits)):
        lab = res.loss.labels[s]
        equal(
            f"{s} label1 / label2",
            torch.cat([lab.label1, lab.label2], 1),
            torch.cat([li[s]["label1"], li[s]["label2"]], 1),
        )
        close(
            f"{s} dis1 / dis2",
            torch.cat([lab.dis1, lab.dis2], 1),
            torch.cat([li[s]["dis1"], li[s]["dis2"]], 1),
            atol=1e-5,
        )
        import torch.nn.functional as F

        for b, (a, blk) in enumerate(zip(logits, li[s]["blocks"])):
            a = a.detach().float()
            ce1 = F.cross_entropy(a.transpose(1, 2)[:, :, 1:], lab.label1, reduction="none")
            ce2 = F.cross_entropy(a[:, :, 1:], lab.label2, reduction="none")
            close(
                f"{s} block {b} per-point CE",
                torch.cat([ce1, ce2], 1),
                torch.cat([blk["ce1"], blk["ce2"]], 1),
                atol=1e-4,
            )
            if "A" in blk:
                close(f"{s} block {b} similarity A", a, blk["A"], atol=1e-4)
            if "A_sub" in blk:
                bi, i, j = li[s]["A_sub_idx"].unbind(1)
                close(f"{s} block {b} similarity A (8192 entries)", a[bi, i, j], blk["A_sub"], atol=1e-4)
    # loss terms
    ld = d["loss"]["loss_dict"]
    got = res.loss.log_dict()
    for k in d["loss"]["loss_term_keys"]:
        close(f"loss term {k}", got[k], ld[k], rtol=1e-5)
        close(f"loss term {k} per sample", res.loss.terms[k], d["end_points"][k], rtol=1e-5)
    close("loss (total)", float(res.loss.loss.detach()), float(d["loss"]["loss"]), rtol=1e-5)
    close(
        "total per sample (unclamped)",
        res.loss.terms["total_unclamped"],
        d["loss"]["total_per_sample_unclamped"],
        rtol=1e-5,
    )
    for k in ("coarse_acc", "coarse_fg_num", "coarse_dis", "fine_acc", "fine_fg_num", "fine_dis"):
        close(f"metric {k}", res.loss.terms[k], d["end_points"][k], atol=2e-3 if k == "fine_acc" else 0.0, rtol=1e-5)
    # gradients
    glob = d["grad_global_norm_f64"]
    n_ok, worst, worst_name = 0, 0.0, ""
    ref = d["grads"]
    for k, g_ref in ref.items():
        g = res.grads.get(k)
        if g is None:
            continue
        tol = 1e-4 * max(float(g_ref.abs().max()), 1e-4 * glob)
        ratio = float((g - g_ref).abs().max()) / tol
        n_ok += ratio <= 1.0
        if ratio > worst:
            worst, worst_name = ratio, k
    checks.append(
        Check(
            f"gradients ({n_ok}/{len(ref)} params)",
            n_ok == len(ref),
            worst,
            f"max|g-g_ref| / (1e-4 max(max|g_ref|, 1e-4 |g|_global)), worst {worst_name}",
        )
    )
    none = sorted(k for k, g in res.grads.items() if g is None)
    checks.append(
        Check(
            "parameters without gradient", none == sorted(d["grad_none"]), float(len(none)), "exact: " + ", ".join(none)
        )
    )
    close("global gradient norm", res.grad_norm, d["grad_global_norm_f32"], rtol=1e-5)
    # BatchNorm running statistics after the forward
    bn_ref = d["bn_buffers_after_forward"]
    close(
        "PE BatchNorm buffers after the forward",
        torch.cat([res.bn_after_forward[k].double().flatten() for k in bn_ref]),
        torch.cat([v.double().flatten() for v in bn_ref.values()]),
        atol=1e-6,
        rtol=1e-6,
    )
    # one Adam step
    params = dict(res.net.named_parameters())
    after = d["optimizer"]["params_after_step"]
    lr = d["optimizer"]["lr_used_iter0"]
    for k, want in after.items():
        got_p = params[k].detach().double()
        diff = (got_p - want.double()).abs()
        crit = _ulp(want) + 5e-3 * lr
        checks.append(
            Check(
                f"after Adam step: {k}",
                bool((diff <= 1e-6).all() and (diff <= crit).all()),
                float(diff.max()),
                "atol 1e-6 and 1 ulp + 5e-3 lr",
            )
        )
    variant = d["optimizer"].get("params_after_step_lr1e-4_variant", {})
    if variant:  # a fresh Adam step at lr 1e-4 from the same gradients (not the official trajectory)
        worst_v, n_v = 0.0, 0
        for k, want in variant.items():
            p = torch.nn.Parameter(res.params_before[k].clone())
            g = res.grads[k]
            assert g is not None
            p.grad = g.clone()
            oc = d["config"]["optimizer"]
            torch.optim.Adam([p], lr=1e-4, betas=tuple(oc["betas"]), eps=oc["eps"]).step()
            # entries with |g| < 1e-5 sit on the eps slope (update up to lr·|Δg|/eps): README pitfall 6
            steep = d["grads"][k].abs() < 1e-5
            diff = (p.detach().double() - want.double()).abs()[~steep]
            ok = bool((diff <= (_ulp(want)[~steep] + 5e-3 * 1e-4)).all())
            n_v += ok
            worst_v = max(worst_v, float(diff.max()) if diff.numel() else 0.0)
        checks.append(
            Check(
                f"lr 1e-4 Adam variant ({n_v}/{len(variant)} params)",
                n_v == len(variant),
                worst_v,
                "1 ulp + 5e-3 lr, entries with |g_ref| >= 1e-5",
            )
        )
    # the clamp case
    from .loss import clamp_total

    cc = d["loss_clamp_case"]
    terms = {k: v.clone().requires_grad_(True) for k, v in cc["end_points"].items() if "_loss" in k}
    loss = clamp_total(list(terms.values()))
    loss.backward()
    close("clamp case: loss", float(loss.detach()), float(cc["out"]["loss"]), rtol=1e-6)
    close(
        "clamp case: gradients",
        torch.stack([terms[k].grad for k in terms]),
        torch.stack([cc[f"grad_{k}"] for k in terms]),
        atol=1e-7,
    )
    return checks


def _main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--make-subset", nargs=2, type=Path, metavar=("SRC", "DST"), required=True)
    a = p.parse_args(argv)
    sub = make_subset(torch.load(a.make_subset[0], weights_only=True))
    torch.save(sub, a.make_subset[1])
    print(f"{a.make_subset[1]}: {a.make_subset[1].stat().st_size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
