"""Parity of this implementation with the golden outputs of the official SAM-6D code.

    python benchmarks/parity.py [--vectors tests/data/vectors]

Compares the default PEM's state_dict keys with keys/pem_state_dict.tsv, then every stored stage
of pem_ops.pt, pem_small.pt and ism_scores.pt, each against the tolerance of vectors/README.md
(features and embeddings 1e-5, logits 1e-4, poses 1e-5, pred_t 1e-6 m, indices exact). Where the
README says a decision is bit-fragile (inverse-CDF sampling), the stored upstream indices are
injected. Prints one line per stage, last:
``parity: keys=<k>/462 stages_ok=<a>/<b> max_abs_diff=<e> train_ok=<c>/<d>`` (max over the entry-wise
float stages; the float64 row/column checksums are checked against their own tolerance but left out
of it). ``train_ok`` counts the checks of one official training iteration (pem_train.pt, or the
pem_train_subset.pt kept in tests/data/vectors; `sam6d.training.golden`): schedule, pose noise,
labels, per-layer and total loss (rtol 1e-5), every gradient (1e-4), parameters after one Adam
step (1e-6), BatchNorm buffers.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


class Report:
    def __init__(self) -> None:
        self.rows: list[tuple[str, bool, float]] = []  # (stage, ok, max abs diff; nan for checksums)

    def close(
        self, name: str, got, want, atol: float, rtol: float = 0.0, note: str = "", checksum: bool = False
    ) -> None:
        """Entry-wise comparison; ``checksum`` marks sums over many entries (kept out of the max diff)."""
        got, want = torch.as_tensor(got).double(), torch.as_tensor(want).double()
        if got.shape != want.shape:
            self._add(name, False, float("inf"), False, f"shape {tuple(got.shape)} != {tuple(want.shape)}")
            return
        diff = (got - want).abs()
        ok = bool((diff <= atol + rtol * want.abs()).all())
        self._add(
            name,
            ok,
            float(diff.max()) if diff.numel() else 0.0,
            checksum,
            f"atol {atol:g}" + (f" rtol {rtol:g}" if rtol else "") + (f"; {note}" if note else ""),
        )

    def equal(self, name: str, got, want, max_mismatch: int = 0, note: str = "") -> None:
        got, want = torch.as_tensor(got).long(), torch.as_tensor(want).long()
        bad = int((got != want).sum()) if got.shape == want.shape else -1
        ok = 0 <= bad <= max_mismatch
        self.rows.append((name, ok, 0.0))
        print(f"{'ok  ' if ok else 'FAIL'} {name:42s} exact, mismatches {bad}" + (f" ({note})" if note else ""))

    def _add(self, name: str, ok: bool, diff: float, checksum: bool, how: str) -> None:
        self.rows.append((name, ok, float("nan") if checksum else diff))
        print(f"{'ok  ' if ok else 'FAIL'} {name:42s} max_abs_diff {diff:.2e}  ({how})")


def check_keys(shared: Path) -> int:
    from sam6d.pose.pem.model import build_pem

    rows = [line.split("\t") for line in (shared / "keys" / "pem_state_dict.tsv").read_text().splitlines()]
    want = {k: tuple(int(s) for s in shape.strip("()").split(",") if s.strip()) for k, shape, _ in rows}
    with torch.device("meta"):
        got = {k: tuple(v.shape) for k, v in build_pem().state_dict().items()}
    n_ok = sum(1 for k, shape in want.items() if got.get(k) == shape)
    extra = sorted(set(got) - set(want))
    print(
        f"{'ok  ' if n_ok == len(want) and not extra else 'FAIL'} {'state_dict keys and shapes':42s} "
        f"{n_ok}/{len(want)} match, {len(extra)} extra"
    )
    return n_ok if not extra else min(n_ok, len(want) - len(extra))


def check_ops(rep: Report, ops: dict) -> None:
    from sam6d.pose.pem.ops import ball_query, furthest_point_sample, pairwise_sq_distance, query_and_group
    from sam6d.pose.pem.solvers import weighted_procrustes

    for name, c in ops["fps"].items():
        rep.equal(f"ops/{name}", furthest_point_sample(c["xyz"], int(c["npoint"])), c["idx"])
    for name, c in ops["ball_query"].items():
        r, ns = float(c["radius"]), int(c["nsample"])
        rep.equal(f"ops/{name}", ball_query(c["new_xyz"], c["xyz"], r, ns), c["idx"])
        if "grouped" in c:
            rep.close(f"ops/{name}/grouped", query_and_group(c["xyz"], c["new_xyz"], r, ns), c["grouped"], 1e-6)
    for name, c in ops["weighted_procrustes"].items():
        R, t = weighted_procrustes(c["src"], c["ref"], c["weights"], float(c["weight_thresh"]), float(c["eps"]))
        rep.close(f"ops/{name}/R", R, c["R"], 1e-5)
        rep.close(f"ops/{name}/t", t, c["t"], 1e-5)
    for name, c in ops["pairwise_distance"].items():
        rep.close(f"ops/{name}", pairwise_sq_distance(c["x"], c["y"]), c["sq_dist"], 1e-6)


def _geo_checks(rep: Report, model, d: dict, s: str) -> None:
    pts = d[f"geo_{s}_points"]
    emb = model.geo_embedding(pts)
    rows = d[f"geo_{s}_rows"]
    d_idx, knn = model.geo_embedding.distance_indices(pts)
    a_idx = model.geo_embedding.angle_indices(pts, knn)
    # entries that involve the bg point (100,100,100): its distance index (~866) comes out of the
    # float32 |x|^2-2xy+|y|^2 expansion 1-2 ulp apart between BLAS builds, and sin(866 w0) turns
    # that into ~4e-5 in the embedding; all other entries are held to 1e-5
    emb_rows, want_rows = emb[:, rows], d[f"geo_{s}_emb_rows"]
    real = torch.ones_like(want_rows[..., 0], dtype=torch.bool)
    real[:, rows == 0] = False
    real[:, :, 0] = False
    rep.close(f"geo_{s}/emb rows (real points)", emb_rows[real], want_rows[real], 1e-5)
    rep.close(
        f"geo_{s}/emb rows+col0 (bg point)",
        torch.cat([emb_rows[~real], emb[:, :, 0].flatten(0, 1)]),
        torch.cat([want_rows[~real], d[f"geo_{s}_emb_col0"].flatten(0, 1)]),
        1e-4,
        note="bg distance ~866: 1-2 ulp BLAS rounding",
    )
    rep.close(f"geo_{s}/emb diag", torch.diagonal(emb, dim1=1, dim2=2).transpose(1, 2), d[f"geo_{s}_emb_diag"], 1e-5)
    rs = emb.double().sum(2)
    rep.close(f"geo_{s}/emb rowsum_f64 (every entry)", rs, d[f"geo_{s}_emb_rowsum_f64"], 1e-3, 1e-5, checksum=True)
    rep.close(f"geo_{s}/d_indices", d_idx, d[f"geo_{s}_d_indices"], 1e-5, 1e-6)
    rep.close(f"geo_{s}/a_indices rows", a_idx[:, rows], d[f"geo_{s}_a_indices_rows"], 1e-5)


def check_pem_small(rep: Report, d: dict) -> None:
    from sam6d.pose.pem.model import PemConfig, build_pem

    model = build_pem(PemConfig.from_official(d["config"]))
    model.load_state_dict(d["state_dict"], strict=True)
    model.eval()
    fe = model.feature_extraction
    with torch.no_grad():
        # features
        rep.close("vit_levels", fe.levels(d["in_rgb"]), d["vit_levels"], 1e-5)
        rep.close("dense_fm", fe.point_features(d["in_rgb"], d["in_rgb_choose"]), d["dense_fm"], 1e-5)
        po, fo = fe.object_features(d["tem_rgb"][:, 0], d["tem_pts"][:, 0], d["tem_choose"][:, 0], npoint=2048)
        rep.close("tem_dense_po", po, d["tem_dense_po"], 1e-6)
        rep.close("tem_dense_fo", fo, d["tem_dense_fo"], 1e-5)
        # object side and sparse sampling
        obj = model.prepare_object(d["in_dense_po"][:1], d["in_dense_fo"][:1])
        rep.close("radius", obj.radius.expand(2), d["radius"], 1e-7)
        rep.close("dense_po_norm", obj.dense_po.expand(2, -1, -1), d["dense_po_norm"], 1e-6)
        rep.equal("fps_idx_o", obj.fps_idx.expand(2, -1), d["fps_idx_o"])
        observed = model.observe(d["in_pts"] / (obj.radius + 1e-6), d["dense_fm"])
        rep.close("dense_pm_norm", observed.dense_pm, d["dense_pm_norm"], 1e-6)
        rep.equal("fps_idx_m", observed.fps_idx, d["fps_idx_m"])
        rep.close(
            "sparse_pm / sparse_po",
            torch.cat([observed.sparse_pm, obj.sparse_po.expand(2, -1, -1)]),
            torch.cat([d["sparse_pm"], d["sparse_po"]]),
            1e-6,
        )
        rep.close(
            "sparse_fm / sparse_fo",
            torch.cat([observed.sparse_fm, obj.sparse_fo.expand(2, -1, -1)]),
            torch.cat([d["sparse_fm"], d["sparse_fo"]]),
            1e-5,
        )
        for s in ("m", "o"):
            _geo_checks(rep, model, d, s)
        # coarse stage from the stored sets
        observed = model.observe(d["dense_pm_norm"], d["dense_fm"], d["fps_idx_m"])
        model_n = d["in_model"][:1] / (obj.radius[:, None, None] + 1e-6)
        logits, pose = model.coarse(observed, obj, model_n, sample_idx=d["coarse_sample_idx"], return_details=True)
        rep.close("coarse_logits", logits, d["coarse_logits"], 1e-4)
        rep.equal(
            "coarse_w1 / w2",
            torch.cat([pose.details["w1"], pose.details["w2"]]),
            torch.cat([d["coarse_w1"], d["coarse_w2"]]),
        )
        rep.close("coarse_P", pose.details["P"], d["coarse_P"], 1e-6, 1e-5)
        from sam6d.pose.pem.solvers import _inverse_cdf_sample

        cdf, idx = _inverse_cdf_sample(d["coarse_P"], uniforms=d["coarse_uniforms"])
        rep.close("coarse_cdf (stored P)", cdf, d["coarse_cdf"], 1e-7)
        rep.equal("coarse_sample_idx (stored P, uniforms)", idx, d["coarse_sample_idx"])
        rep.close(
            "coarse_triplet_residual (stored idx)",
            pose.details["triplet_residual"],
            d["coarse_triplet_residual"],
            1e-5,
            1e-5,
        )
        rep.equal("coarse_top_idx", pose.details["top_idx"], d["coarse_top_idx"])
        rep.close("init_R", pose.R, d["init_R"], 1e-5)
        rep.close("init_t", pose.t, d["init_t"], 1e-5)
        # fine stage from the stored coarse pose
        logits, pose, extra = model.fine(observed, obj, model_n, d["init_R"], d["init_t"], return_details=True)
        rep.close("fine_pe_in_m", extra["fine_pe_in_m"], d["fine_pe_in_m"], 1e-6)
        rep.close("fine_pe_out_m", extra["fine_pe_out_m"], d["fine_pe_out_m"], 1e-5)
        rep.close("fine_pe_out_o", obj.fine_pe.expand(2, -1, -1), d["fine_pe_out_o"], 1e-5)
        b, i, j = d["fine_logits_sub_idx"].unbind(1)
        rep.close("fine_logits (4096 sampled entries)", logits[b, i, j], d["fine_logits_sub"], 1e-4)
        rep.close(
            "fine_logits row0 / col0",
            torch.cat([logits[:, 0], logits[:, :, 0]]),
            torch.cat([d["fine_logits_row0"], d["fine_logits_col0"]]),
            1e-4,
        )
        rep.close(
            "fine_logits row/col sums (every entry)",
            torch.cat([logits.double().sum(2), logits.double().sum(1)]),
            torch.cat([d["fine_logits_rowsum_f64"], d["fine_logits_colsum_f64"]]),
            1e-2,
            1e-5,
            checksum=True,
        )
        rep.equal("fine_label1", pose.details["label1"], d["fine_label1"])
        rep.equal(
            "fine_label2",
            pose.details["label2"],
            d["fine_label2"],
            max_mismatch=1,
            note="the official code flips 1 entry between 1 and 2 threads",
        )
        rep.close("fine_corr_pts", pose.details["corr_pts"], d["fine_corr_pts"], 1e-5)
        rep.close("fine_corr_weights", pose.details["corr_weights"], d["fine_corr_weights"], 1e-6, 1e-5)
        rep.close("pred_R (stored init)", pose.R, d["pred_R"], 1e-5)
        rep.close("pred_t m (stored init)", pose.t * (obj.radius + 1e-6), d["pred_t"], 1e-6)
        rep.close("pred_pose_score (stored init)", pose.score, d["pred_pose_score"], 1e-6)
        # end to end, the official way: input dict with the object repeated, stored uniforms
        batch = {
            "pts": d["in_pts"],
            "rgb": d["in_rgb"],
            "rgb_choose": d["in_rgb_choose"],
            "model": d["in_model"],
            "dense_po": d["in_dense_po"],
            "dense_fo": d["in_dense_fo"],
        }
        out = model(batch, uniforms=d["coarse_uniforms"])
        rep.close("end to end: pred_R", out["pred_R"], d["pred_R"], 1e-5)
        rep.close("end to end: pred_t m", out["pred_t"], d["pred_t"], 1e-6)
        rep.close("end to end: pred_pose_score", out["pred_pose_score"], d["pred_pose_score"], 1e-6)


def check_ism(rep: Report, g: dict) -> None:
    from sam6d.description.crops import crop_resize_pad
    from sam6d.description.patches import normalize_patches, patch_validity
    from sam6d.matching.ism import (
        aggregate_top_k,
        appearance_scores,
        box_iou,
        depth_translation,
        final_scores,
        project_boxes,
        project_points_uv,
        semantic_scores,
        visible_ratios,
    )

    crops = crop_resize_pad(g["proposal_masks"][:, None], g["proposal_boxes"], 224, "nearest")[:, 0]
    rep.close("ism/query_crop_masks", crops, g["query_crop_masks"], 0.0)
    qv, tv = patch_validity(g["query_crop_masks"]), patch_validity(g["template_crop_masks"].float())
    rep.equal("ism/patch_valid", torch.cat([qv, tv]), torch.cat([g["query_patch_valid"], g["template_patch_valid"]]))
    rep.close("ism/query_patch", normalize_patches(g["query_patch_raw"], qv), g["query_patch"], 1e-6)
    rep.close("ism/template_patch", normalize_patches(g["template_patch_raw"], tv), g["template_patch"], 1e-6)
    sem = semantic_scores(g["query_cls"], g["template_cls"])
    rep.close("ism/semantic_all", sem, g["semantic_all"][:, 0], 1e-6)
    rep.close("ism/semantic_score (top-5 mean)", aggregate_top_k(sem, 5), g["semantic_score"], 1e-6)
    rep.equal("ism/best_template", sem.argmax(1), g["best_template"])
    tp = g["template_patch"][g["best_template"]]
    rep.close("ism/appearance_score", appearance_scores(g["query_patch"], tp), g["appearance_score"], 1e-6)
    rep.close("ism/visible_ratio", visible_ratios(g["query_patch"], tp, 0.5), g["visible_ratio"], 1e-6)
    depth_m = g["depth"].double() * g["depth_scale"] / 1000
    K = g["cam_K"].numpy()
    t = depth_translation(g["proposal_masks"], depth_m, K)
    rep.close("ism/translate", t, g["translate"], 1e-6)
    R = g["template_poses"][g["best_template"], :3, :3]
    rep.equal("ism/image_uv", project_points_uv(g["cad_points"], R, t, K, 160, 120), g["image_uv"])
    box = project_boxes(g["cad_points"], R, t, K, 160, 120)
    rep.equal("ism/projected_box", box, g["projected_box"])
    iou = box_iou(box, g["proposal_boxes"])
    rep.close("ism/geometric_score", iou, g["geometric_score"], 1e-6)
    rep.close(
        "ism/final_score",
        final_scores(g["semantic_score"], g["appearance_score"], iou, g["visible_ratio"]),
        g["final_score"],
        1e-6,
    )


def check_train(vec: Path) -> tuple[int, int]:
    """One official training iteration (vectors README §6): prints one line per check, returns (passed, checked)."""
    from sam6d.training.golden import compare_train_step, load_train_vectors, run_train_step

    try:
        d = load_train_vectors(vec)
    except (FileNotFoundError, ValueError) as exc:
        print(f"FAIL {'train: vectors':42s} {exc}")
        return 0, 1
    checks = compare_train_step(d, run_train_step(d))
    for c in checks:
        print(f"{'ok  ' if c.ok else 'FAIL'} {'train/' + c.name:42s} {c.diff:.2e}  ({c.how})")
    return sum(c.ok for c in checks), len(checks)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--vectors", type=Path, default=ROOT / "tests" / "data" / "vectors")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    vec = args.vectors
    missing = [f for f in ("pem_small.pt", "pem_ops.pt", "ism_scores.pt") if not (vec / f).exists()]
    if missing or not (vec.parent / "keys" / "pem_state_dict.tsv").exists():
        print(f"parity: golden files missing in {vec} ({', '.join(missing) or 'keys/pem_state_dict.tsv'})")
        return 2
    keys = check_keys(vec.parent)
    rep = Report()
    load = lambda f: torch.load(vec / f, weights_only=True)  # noqa: E731
    check_ops(rep, load("pem_ops.pt"))
    check_pem_small(rep, load("pem_small.pt"))
    check_ism(rep, load("ism_scores.pt"))
    train_ok, train_n = check_train(vec)
    n_ok = sum(ok for _, ok, _ in rep.rows)
    diffs = [d for _, _, d in rep.rows if d == d]  # entry-wise stages (not the checksums)
    print(
        f"parity: keys={keys}/462 stages_ok={n_ok}/{len(rep.rows)} max_abs_diff={max(diffs):.1e} "
        f"train_ok={train_ok}/{train_n}"
    )
    return 0 if keys == 462 and n_ok == len(rep.rows) and train_ok == train_n else 1


if __name__ == "__main__":
    sys.exit(main())
