"""Architecture and inference constants of the PEM (Official: PEM/config/base.yaml, plus constants
in the code of PEM/model/ and PEM/utils/model_utils.py)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from ...errors import InputError
from .feature_extraction import level_indices

_VIT_TYPES = {"vit_base": (12, 12), "vit_large": (24, 16)}  # depth, heads


@dataclass(frozen=True)
class PemConfig:
    """Architecture and inference constants; defaults = the released `sam-6d-pem-base`."""

    coarse_npoint: int = 196
    fine_npoint: int = 2048
    vit_depth: int = 12
    vit_heads: int = 12
    vit_embed_dim: int = 768
    patch_size: int = 16
    img_size: int = 224
    use_pyramid_feat: bool = True
    feat_dim: int = 256  # ViT output = in_proj input
    hidden_dim: int = 256  # transformers and geometric embedding
    out_dim: int = 256  # out_proj (matching features)
    num_heads: int = 4
    sigma_d: float = 0.2
    sigma_a: float = 15.0
    angle_k: int = 3
    reduction_a: str = "max"
    coarse_nblock: int = 3
    coarse_temp: float = 0.1
    n_proposal1: int = 6000
    n_proposal2: int = 300
    fine_nblock: int = 3
    fine_temp: float = 0.1
    pe_radius1: float = 0.1
    pe_radius2: float = 0.2
    pe_nsample1: int = 32
    pe_nsample2: int = 64
    focusing_factor: float = 3
    fine_dist_thresh: float = 0.15
    bg_point: float = 100.0
    # reproduce the released SDPT gather off-by-one (Official: PEM/model/transformer.py:SparseToDenseTransformer)
    official_sparse_offset: bool = True

    @classmethod
    def from_official(cls, cfg: Mapping[str, Any], **overrides: Any) -> PemConfig:
        """From the official `config` layout: {'model': base.yaml:model, 'vit_overrides': {...}} or the model dict."""
        m = cfg.get("model", cfg)
        vo = cfg.get("vit_overrides", {}) or {}
        try:
            fe, ge = m["feature_extraction"], m["geo_embedding"]
            cp, fp = m["coarse_point_matching"], m["fine_point_matching"]
        except KeyError as exc:
            raise InputError(f"official PEM config lacks section {exc}; pass config['model'] of base.yaml") from exc
        vit_type = fe.get("vit_type", "vit_base")
        if vit_type not in _VIT_TYPES:
            raise InputError(f"unknown vit_type {vit_type!r}; use one of {', '.join(_VIT_TYPES)}")
        for sec, name in ((cp, "coarse"), (fp, "fine")):
            if sec.get("sim_type", "cosine") != "cosine" or not sec.get("normalize_feat", True):
                raise InputError(f"{name}_point_matching: only sim_type 'cosine' with normalize_feat is supported")
        if fe.get("up_type", "linear") != "linear":
            raise InputError(f"feature_extraction.up_type {fe.get('up_type')!r} is not supported; use 'linear'")
        dims = {
            "feat_dim": {fe["out_dim"], cp["input_dim"], fp["input_dim"]},
            "hidden_dim": {ge["hidden_dim"], cp["hidden_dim"], fp["hidden_dim"]},
            "out_dim": {cp["out_dim"], fp["out_dim"]},
        }
        for name, vals in dims.items():
            if len(vals) != 1:
                raise InputError(f"official config has inconsistent {name} values {sorted(vals)}; they must agree")
        depth, heads = _VIT_TYPES[vit_type]
        depth, heads = vo.get("depth", depth), vo.get("num_heads", heads)
        if "collected_block_indices" in vo and list(vo["collected_block_indices"]) != level_indices(depth):
            raise InputError(
                f"vit_overrides.collected_block_indices {vo['collected_block_indices']} differ from "
                f"the official level rule {level_indices(depth)}"
            )
        kw = dict(
            coarse_npoint=m.get("coarse_npoint", 196),
            fine_npoint=m.get("fine_npoint", 2048),
            vit_depth=depth,
            vit_heads=heads,
            vit_embed_dim=vo.get("embed_dim", fe["embed_dim"]),
            patch_size=vo.get("patch_size", 16),
            img_size=vo.get("img_size", 224),
            use_pyramid_feat=fe.get("use_pyramid_feat", True),
            feat_dim=fe["out_dim"],
            hidden_dim=ge["hidden_dim"],
            out_dim=cp["out_dim"],
            sigma_d=ge["sigma_d"],
            sigma_a=ge["sigma_a"],
            angle_k=ge["angle_k"],
            reduction_a=ge.get("reduction_a", "max"),
            coarse_nblock=cp["nblock"],
            coarse_temp=cp["temp"],
            n_proposal1=cp.get("nproposal1", 6000),
            n_proposal2=cp.get("nproposal2", 300),
            fine_nblock=fp["nblock"],
            fine_temp=fp["temp"],
            pe_radius1=fp["pe_radius1"],
            pe_radius2=fp["pe_radius2"],
            focusing_factor=fp["focusing_factor"],
        )
        consts = cfg.get("fixed_code_constants", {}) or {}
        for src, dst in (
            ("attention_heads_coarse_fine", "num_heads"),
            ("pe_nsample1", "pe_nsample1"),
            ("pe_nsample2", "pe_nsample2"),
            ("fine_score_dis_thres", "fine_dist_thresh"),
        ):
            if src in consts:
                kw[dst] = consts[src]
        if "bg_point" in consts:
            kw["bg_point"] = float(consts["bg_point"][0])
        kw.update(overrides)
        bad = set(kw) - {f.name for f in fields(cls)}
        if bad:
            raise InputError(f"unknown PemConfig fields {sorted(bad)}")
        return cls(**kw)


# Architecture presets (PemConfig overrides): "base" is the released model; "small" is the golden-vector
# config (a 4-block ViT of width 48, 32-d matching, 2+2 blocks); "tiny" is "small" on fewer points (tests,
# smoke runs). `sam6d train pem --model NAME` trains one; load_pem_checkpoint builds the one a checkpoint records.
_SMALL: dict[str, Any] = dict(
    vit_depth=4, vit_heads=3, vit_embed_dim=48, feat_dim=32, hidden_dim=32, out_dim=32, coarse_nblock=2, fine_nblock=2
)
PEM_PRESETS: dict[str, dict[str, Any]] = {
    "base": {},
    "small": _SMALL,
    "tiny": {**_SMALL, "coarse_npoint": 64, "fine_npoint": 256},
}
