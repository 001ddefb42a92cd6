"""Where model weights live, and which files the presets that need them expect.

sam6d never downloads weights behind the user's back. A preset that needs a checkpoint looks for
it in the weights directory: the ``weights_dir`` argument, else ``$SAM6D_WEIGHTS``, else
``~/.cache/sam6d/weights``. A missing file raises :class:`WeightsMissing`, whose message names the
file, the folder searched and where the file is published.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from .errors import InputError


class WeightsMissing(InputError):
    """A checkpoint a preset needs is not in the weights directory."""


@dataclass(frozen=True)
class WeightsFile:
    name: str           # registry key
    filename: str       # file name inside the weights directory
    description: str
    source: str         # where the file is published


REGISTRY: dict[str, WeightsFile] = {
    "sam6d-pem": WeightsFile(
        "sam6d-pem", "sam-6d-pem-base.pth",
        "SAM-6D pose estimation model (ViT-B backbone, 462 tensors, 108M parameters)",
        "Google Drive file id 1joW9IvwsaRJYxoUmGo68dBVg-HcFNyI7, linked from github.com/JiehongLin/SAM-6D "
        "(Pose_Estimation_Model/download_sam6d-pem.py fetches it with gdown)"),
    "mae-vit-base": WeightsFile(
        "mae-vit-base", "mae_pretrain_vit_base.pth",
        "MAE ViT-B/16 pre-training weights (initialisation for training the PEM only)",
        "https://dl.fbaipublicfiles.com/mae/pretrain/mae_pretrain_vit_base.pth"),
}


def weights_dir(path: str | Path | None = None) -> Path:
    """The weights directory: ``path``, else ``$SAM6D_WEIGHTS``, else ``~/.cache/sam6d/weights``."""
    if path is not None:
        return Path(path).expanduser()
    env = os.environ.get("SAM6D_WEIGHTS")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "sam6d" / "weights"


def weights_path(name: str, directory: str | Path | None = None) -> Path:
    """Path of registered weights ``name``; raises :class:`WeightsMissing` if the file is not there."""
    if name not in REGISTRY:
        raise InputError(f"unknown weights '{name}'; known: {', '.join(sorted(REGISTRY))}")
    entry = REGISTRY[name]
    folder = weights_dir(directory)
    path = folder / entry.filename
    if not path.is_file():
        raise WeightsMissing(
            f"{entry.description}: file '{entry.filename}' not found in {folder}. Download it from "
            f"{entry.source} and put it there (or pass weights_dir=..., --weights-dir, or set SAM6D_WEIGHTS).")
    return path
