"""Loading the released PEM checkpoint (`sam-6d-pem-base.pth`) and MAE ViT-B init weights.

Official: PEM/run_inference_custom.py (`gorilla.solver.load_checkpoint`, strict); written by
PEM/utils/solver.py:Solver.solve (`gorilla.solver.save_checkpoint`); MAE init in
PEM/model/feature_extraction.py:ViT_AE.__init__.

The official file is a gorilla training checkpoint `{'meta', 'model', 'optimizer', 'scheduler'}`;
older or re-saved copies may be `{'state_dict': ...}`, a raw state_dict, or carry DataParallel's
`module.` prefix. All of them are accepted. Keys must match the model 1:1 except the unused
`…rgb_net.vit.head.*` and BatchNorm `num_batches_tracked` counters.
"""

from __future__ import annotations

import math
import os
import pickle
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from torch import nn

from ...errors import InputError
from ...state_dict import StateDictReport, compare_state_dict

if TYPE_CHECKING:
    from .model import PemConfig, PoseEstimationModel

PEM_CHECKPOINT_SOURCE = (
    "sam-6d-pem-base.pth is published on Google Drive, id 1joW9IvwsaRJYxoUmGo68dBVg-HcFNyI7 "
    "(`gdown 1joW9IvwsaRJYxoUmGo68dBVg-HcFNyI7`, or the official SAM-6D repository's "
    "Pose_Estimation_Model/download_sam6d-pem.py)"
)
MAE_URL = "https://dl.fbaipublicfiles.com/mae/pretrain/mae_pretrain_vit_base.pth"
_HEAD_KEYS = ("rgb_net.vit.head.weight", "rgb_net.vit.head.bias")


def _is_tolerated(key: str) -> bool:
    """The unused classifier head and BatchNorm step counters may be absent or differ."""
    return key.endswith("num_batches_tracked") or any(key == h or key.endswith("." + h) for h in _HEAD_KEYS)


def official_state_dict(obj: Any) -> dict[str, torch.Tensor]:
    """The state_dict inside a checkpoint: `obj['model']`, else `obj['state_dict']`, else `obj`;
    a leading `module.` (DataParallel) is removed from every key."""
    if isinstance(obj, Mapping):
        for name in ("model", "state_dict"):
            if name in obj and isinstance(obj[name], (Mapping, nn.Module)):
                obj = obj[name]
                break
    if isinstance(obj, nn.Module):
        obj = obj.state_dict()
    if not isinstance(obj, Mapping):
        raise InputError(f"expected a checkpoint dict or state_dict, got {type(obj).__name__}")
    return {(k[len("module.") :] if k.startswith("module.") else k): v for k, v in obj.items()}


def check_state_dict(model: nn.Module, state: Mapping[str, Any]) -> StateDictReport:
    """Compare `state` with `model.state_dict()` key by key (names and shapes); head and step counters tolerated."""
    return compare_state_dict(model.state_dict(), state, _is_tolerated)


def _load_matching(model: nn.Module, state: Mapping[str, Any]) -> None:
    """Copy every key of `state` whose name and shape match the model (others were checked before)."""
    own = model.state_dict()
    use = {
        k: v
        for k, v in state.items()
        if k in own and isinstance(v, torch.Tensor) and tuple(v.shape) == tuple(own[k].shape)
    }
    model.load_state_dict(use, strict=False)


def _torch_load(path: Path) -> Any:
    """torch.load on CPU, safe mode first; pickled gorilla metadata falls back to full unpickling."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        warnings.warn(
            f"{path} holds pickled non-tensor objects (e.g. gorilla training metadata), so "
            "torch.load(weights_only=True) refused it; loading it with weights_only=False, which "
            "runs arbitrary pickled code. Only do this for files from a trusted source; "
            "re-save just the state_dict to avoid it.",
            UserWarning,
            stacklevel=4,
        )
    except Exception as exc:  # corrupt / truncated file
        raise InputError(f"cannot read checkpoint {path}: {exc}") from exc
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise InputError(f"cannot read checkpoint {path}: {exc}") from exc


def _resolve(path_or_state: Any, what: str, where: str) -> tuple[Any, str]:
    """(loaded object, description of its source) for a path or an in-memory checkpoint."""
    if isinstance(path_or_state, (str, os.PathLike)):
        path = Path(path_or_state).expanduser()
        if not path.is_file():
            raise InputError(f"{what} not found at {path}; {where}. Download it to that path.")
        return _torch_load(path), str(path)
    return path_or_state, f"the in-memory {what}"


def _recorded_config(obj: Any) -> PemConfig:
    """The architecture a `sam6d train pem` checkpoint records (its TrainConfig's `model` preset),
    else the released one."""
    from .config import PEM_PRESETS, PemConfig

    recorded = obj.get("config") if isinstance(obj, Mapping) else None
    name = recorded.get("model", "base") if isinstance(recorded, Mapping) else "base"
    if not isinstance(name, str):  # e.g. an official config's `model` section: the released model
        name = "base"
    if name not in PEM_PRESETS:
        raise InputError(f"the checkpoint was trained with model preset {name!r}, unknown here ({sorted(PEM_PRESETS)})")
    return PemConfig(**PEM_PRESETS[name])


def load_pem_checkpoint(
    path_or_state: str | os.PathLike | Mapping[str, Any],
    model: PoseEstimationModel | None = None,
    config: PemConfig | Mapping[str, Any] | None = None,
) -> PoseEstimationModel:
    """Load the official PEM weights into `model` (built from `config`, default: the released model).

    path_or_state: a `.pth` path or an already loaded checkpoint / state_dict. `config` is a
    `PemConfig` or an official config dict (`PemConfig.from_official`); without one, a `sam6d train
    pem` checkpoint builds the architecture preset it records (`config["model"]`, a `PEM_PRESETS`
    key), any other the released model. A model built here is
    created without random init (every tensor comes from the checkpoint; a missing unused head is
    zero) and returned in eval mode. Raises InputError naming the file and the bad keys on any mismatch.
    """
    obj, source = _resolve(path_or_state, "PEM checkpoint", PEM_CHECKPOINT_SOURCE)
    state = official_state_dict(obj)
    built = model is None
    if built:
        from .model import PemConfig, build_pem

        if config is None:
            config = _recorded_config(obj)
        elif isinstance(config, Mapping):
            config = PemConfig.from_official(config)
        with torch.device("meta"):  # skip the random init of 108M parameters
            model = build_pem(config)
    assert model is not None
    report = check_state_dict(model, state)
    if not report.ok:
        raise InputError(
            f"{source} does not match the PEM model: {report.summary()}. Use the released "
            "sam-6d-pem-base.pth with the default config, or pass the config it was trained with."
        )
    if not built:
        _load_matching(model, state)
        return model
    _assign_all(model, state, copy=not isinstance(path_or_state, (str, os.PathLike)))
    return model.eval()


def _assign_all(model: nn.Module, state: Mapping[str, Any], copy: bool) -> None:
    """Give a meta-device model the checkpoint's tensors (copies when the caller still owns `state`)."""
    full = {}
    for key, ref in model.state_dict().items():
        val = state.get(key)
        if isinstance(val, torch.Tensor) and tuple(val.shape) == tuple(ref.shape):
            full[key] = val.to(ref.dtype, copy=copy)
        else:  # tolerated: unused classifier head / BatchNorm step counter
            full[key] = torch.zeros(ref.shape, dtype=ref.dtype)
    model.load_state_dict(full, strict=True, assign=True)


def _find_vit(encoder: nn.Module) -> nn.Module:
    for path in ("rgb_net.vit", "vit"):
        mod: Any = encoder
        for name in path.split("."):
            mod = getattr(mod, name, None)
        if isinstance(mod, nn.Module):
            return mod
    return encoder  # a bare VisionTransformer


def resize_pos_embed(pos_embed: torch.Tensor, grid: tuple[int, int], n_prefix: int = 1) -> torch.Tensor:
    """(1, n_prefix + g², C) learned position embedding -> (1, n_prefix + gh·gw, C), bicubic on the grid."""
    prefix, tokens = pos_embed[:, :n_prefix], pos_embed[:, n_prefix:]
    old = int(round(math.sqrt(tokens.shape[1])))
    if old * old != tokens.shape[1]:
        raise InputError(f"pos_embed has {tokens.shape[1]} grid tokens, not a square grid")
    C = tokens.shape[-1]
    tokens = tokens.reshape(1, old, old, C).permute(0, 3, 1, 2).float()
    tokens = F.interpolate(tokens, size=grid, mode="bicubic", align_corners=False)
    tokens = tokens.permute(0, 2, 3, 1).reshape(1, grid[0] * grid[1], C).to(pos_embed.dtype)
    return torch.cat([prefix, tokens], dim=1)


def load_mae_weights(encoder: nn.Module, path: Any) -> StateDictReport:
    """Initialise the encoder's ViT from an MAE checkpoint (official `pretrained: True`; training only).

    `path`: `mae_pretrain_vit_base.pth` or its loaded dict (`['model']` holds timm-style ViT keys).
    The head is dropped when its shape differs, `pos_embed` is resized bicubically when the patch
    grid differs, and the rest loads non-strictly. Returns the report (keys relative to the ViT);
    raises InputError when other shapes differ or nothing matches.
    """
    obj, source = _resolve(path, "MAE checkpoint", f"download it from {MAE_URL}")
    state = official_state_dict(obj)
    vit: Any = _find_vit(encoder)  # a timm VisionTransformer
    own = vit.state_dict()
    for key in ("head.weight", "head.bias"):
        if key in state and key in own and tuple(state[key].shape) != tuple(own[key].shape):
            del state[key]
    pe = state.get("pos_embed")
    if isinstance(pe, torch.Tensor) and "pos_embed" in own and pe.shape != own["pos_embed"].shape:
        state["pos_embed"] = resize_pos_embed(pe, tuple(vit.patch_embed.grid_size), vit.num_prefix_tokens)
    report = check_state_dict(vit, state)
    if report.mismatched or report.matched == 0:
        raise InputError(
            f"{source} does not fit the PEM ViT: {report.summary()}. Expected MAE ViT-B/16 weights ({MAE_URL})."
        )
    _load_matching(vit, state)
    return report
