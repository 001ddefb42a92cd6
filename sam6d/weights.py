"""Every checkpoint sam6d knows: where it lives, where it is published, how to fetch and check it.

sam6d never downloads weights behind the user's back. A preset that needs a checkpoint looks for
it in the weights directory: the ``weights_dir`` argument, else ``$SAM6D_WEIGHTS``, else
``~/.cache/sam6d/weights``. A missing file raises :class:`WeightsMissing`, whose message names the
file, the folder searched and where the file is published.

Fetching is explicit: :func:`download` (``sam6d weights download NAME``) streams a file into
``<file>.part``, resumes an interrupted ``.part`` with an HTTP Range request, checks the size and
the sha256 (or the md5 prefix SAM's file names carry) where they are known, and only then renames
it to its final name, so a truncated or corrupted transfer never sits under the final name.
:func:`verify` (``sam6d weights verify``) checks files already in the folder.

Sizes and checksums are recorded only where they are known: the SAM, DINOv2 (s/b/l) and FastSAM-x
values are the Git-LFS pointers (size + sha256) of the byte-identical copies that many independent
Hugging Face repositories hold of the files the authors publish; the SAM md5 prefixes are part of
the official file names. Where nothing is published the fields are ``None`` and ``list`` says
"not published"; such files can be fetched but not verified.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import cast

from .errors import InputError


class WeightsMissing(InputError):
    """A checkpoint a preset needs is not in the weights directory."""


class WeightsDownloadError(InputError):
    """A transfer failed, was cut short or returned the wrong number of bytes."""


class WeightsChecksumError(WeightsDownloadError):
    """A downloaded file's checksum differs from the published one."""


class WeightsNotDownloadable(InputError):
    """The file has no direct URL (e.g. a Google Drive file): it must be fetched by hand."""


@dataclass(frozen=True)
class WeightsFile:
    name: str  # registry key
    filename: str  # file name inside the weights directory
    description: str
    source: str  # where the file is published (human readable)
    url: str | None = None  # direct HTTP(S) URL; None = not downloadable by URL
    size: int | None = None  # bytes, only where known
    sha256: str | None = None  # full hex digest, only where known
    md5_prefix: str | None = None  # leading hex digits of the md5 (SAM file names carry them)
    manual: str | None = None  # how to get the file by hand when url is None


_SAM = "https://dl.fbaipublicfiles.com/segment_anything/"
_SAM_SRC = "github.com/facebookresearch/segment-anything (Model Checkpoints)"
_DINO = "https://dl.fbaipublicfiles.com/dinov2/"
_DINO_SRC = "github.com/facebookresearch/dinov2 (Pretrained models)"
# The FastSAM authors' Hugging Face Space (linked from github.com/CASIA-IVA-Lab/FastSAM), pinned to a
# commit; its checkpoints/FastSAM.pt has the sha256 of FastSAM-x.pt.
_FASTSAM_X = (
    "https://huggingface.co/spaces/An-619/FastSAM/resolve/4d2656676ef9167f99978ef5a2c9f23b80c68146/"
    "checkpoints/FastSAM.pt"
)
_FASTSAM_SRC = "github.com/CASIA-IVA-Lab/FastSAM (Model Checkpoints: Google Drive / Baidu)"


def _entries(*files: WeightsFile) -> dict[str, WeightsFile]:
    return {f.name: f for f in files}


REGISTRY: dict[str, WeightsFile] = _entries(
    # --- segmentation (ISM proposals) ---
    WeightsFile(
        "sam-vit-h",
        "sam_vit_h_4b8939.pth",
        "Segment Anything ViT-H (default SAM model)",
        _SAM + "sam_vit_h_4b8939.pth",
        url=_SAM + "sam_vit_h_4b8939.pth",
        size=2564550879,
        sha256="a7bf3b02f3ebf1267aba913ff637d9a2d5c33d3173bb679e46d9f338c26f262e",
        md5_prefix="4b8939",
    ),
    WeightsFile(
        "sam-vit-l",
        "sam_vit_l_0b3195.pth",
        "Segment Anything ViT-L",
        _SAM + "sam_vit_l_0b3195.pth",
        url=_SAM + "sam_vit_l_0b3195.pth",
        size=1249524607,
        sha256="3adcc4315b642a4d2101128f611684e8734c41232a17c648ed1693702a49a622",
        md5_prefix="0b3195",
    ),
    WeightsFile(
        "sam-vit-b",
        "sam_vit_b_01ec64.pth",
        "Segment Anything ViT-B",
        _SAM + "sam_vit_b_01ec64.pth",
        url=_SAM + "sam_vit_b_01ec64.pth",
        size=375042383,
        sha256="ec2df62732614e57411cdcf32a23ffdf28910380d03139ee0f4fcbe91eb8c912",
        md5_prefix="01ec64",
    ),
    WeightsFile(
        "fastsam-x",
        "FastSAM-x.pt",
        "FastSAM-x (YOLOv8x-seg, the default FastSAM model)",
        f"{_FASTSAM_SRC}; direct copy: Hugging Face Space An-619/FastSAM",
        url=_FASTSAM_X,
        size=144943063,
        sha256="c0be4e7ddbe4c15333d15a859c676d053c486d0a746a3be6a7a9790d52a9b6d7",
    ),
    WeightsFile(
        "fastsam-s",
        "FastSAM-s.pt",
        "FastSAM-s (YOLOv8s-seg, small FastSAM model)",
        _FASTSAM_SRC,
        manual="open github.com/CASIA-IVA-Lab/FastSAM, section Model Checkpoints, download FastSAM-s "
        "from its Google Drive link",
    ),
    # --- descriptors (ISM matching) ---
    WeightsFile(
        "dinov2-vits14",
        "dinov2_vits14_pretrain.pth",
        "DINOv2 ViT-S/14 backbone",
        _DINO + "dinov2_vits14/dinov2_vits14_pretrain.pth",
        url=_DINO + "dinov2_vits14/dinov2_vits14_pretrain.pth",
        size=88283115,
        sha256="b938bf1bc15cd2ec0feacfe3a1bb553fe8ea9ca46a7e1d8d00217f29aef60cd9",
    ),
    WeightsFile(
        "dinov2-vitb14",
        "dinov2_vitb14_pretrain.pth",
        "DINOv2 ViT-B/14 backbone",
        _DINO + "dinov2_vitb14/dinov2_vitb14_pretrain.pth",
        url=_DINO + "dinov2_vitb14/dinov2_vitb14_pretrain.pth",
        size=346378731,
        sha256="0b8b82f85de91b424aded121c7e1dcc2b7bc6d0adeea651bf73a13307fad8c73",
    ),
    WeightsFile(
        "dinov2-vitl14",
        "dinov2_vitl14_pretrain.pth",
        "DINOv2 ViT-L/14 backbone (SAM-6D's descriptor)",
        _DINO + "dinov2_vitl14/dinov2_vitl14_pretrain.pth",
        url=_DINO + "dinov2_vitl14/dinov2_vitl14_pretrain.pth",
        size=1217586395,
        sha256="d5383ea8f4877b2472eb973e0fd72d557c7da5d3611bd527ceeb1d7162cbf428",
    ),
    WeightsFile(
        "dinov2-vitg14",
        "dinov2_vitg14_pretrain.pth",
        "DINOv2 ViT-g/14 backbone",
        _DINO + "dinov2_vitg14/dinov2_vitg14_pretrain.pth",
        url=_DINO + "dinov2_vitg14/dinov2_vitg14_pretrain.pth",
    ),
    # --- pose estimation model ---
    WeightsFile(
        "sam6d-pem",
        "sam-6d-pem-base.pth",
        "SAM-6D pose estimation model (ViT-B backbone, 462 tensors, 108M parameters)",
        "Google Drive file id 1joW9IvwsaRJYxoUmGo68dBVg-HcFNyI7, linked from github.com/JiehongLin/SAM-6D "
        "(Pose_Estimation_Model/download_sam6d-pem.py fetches it with gdown)",
        manual="open https://drive.google.com/file/d/1joW9IvwsaRJYxoUmGo68dBVg-HcFNyI7 in a browser "
        "(or run `gdown 1joW9IvwsaRJYxoUmGo68dBVg-HcFNyI7`) and save it as sam-6d-pem-base.pth",
    ),
    WeightsFile(
        "mae-vit-base",
        "mae_pretrain_vit_base.pth",
        "MAE ViT-B/16 pre-training weights (initialisation for training the PEM only)",
        "https://dl.fbaipublicfiles.com/mae/pretrain/mae_pretrain_vit_base.pth",
        url="https://dl.fbaipublicfiles.com/mae/pretrain/mae_pretrain_vit_base.pth",
    ),
)

_CHUNK = 1 << 20


def weights_dir(path: str | Path | None = None) -> Path:
    """The weights directory: ``path``, else ``$SAM6D_WEIGHTS``, else ``~/.cache/sam6d/weights``."""
    if path is not None:
        return Path(path).expanduser()
    env = os.environ.get("SAM6D_WEIGHTS")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "sam6d" / "weights"


def _lookup(name: str, registry: Mapping[str, WeightsFile] | None) -> WeightsFile:
    reg = REGISTRY if registry is None else registry
    if name not in reg:
        raise InputError(f"unknown weights '{name}'; known: {', '.join(sorted(reg))} (see `sam6d weights list`)")
    return reg[name]


def weights_path(
    name: str, directory: str | Path | None = None, *, registry: Mapping[str, WeightsFile] | None = None
) -> Path:
    """Path of registered weights ``name``; raises :class:`WeightsMissing` if the file is not there."""
    entry = _lookup(name, registry)
    folder = weights_dir(directory)
    path = folder / entry.filename
    if not path.is_file():
        how = (
            f"run `sam6d weights download {entry.name}`, or download it from {entry.source}"
            if entry.url
            else f"download it from {entry.source}"
        )
        raise WeightsMissing(
            f"{entry.description}: file '{entry.filename}' not found in {folder}. To get it, {how} and put it "
            f"there (or pass weights_dir=..., --weights-dir, or set SAM6D_WEIGHTS)."
        )
    return path


def resolve_weights(name: str, explicit: str | Path | None = None, directory: str | Path | None = None) -> Path:
    """The checkpoint a backend loads: ``explicit`` when given, else the registered file ``name``.

    Raises :class:`WeightsMissing` naming the file and where it is published when it is not there.
    """
    if explicit is None:
        return weights_path(name, directory)
    path = Path(explicit).expanduser()
    if not path.is_file():
        entry = _lookup(name, None)
        raise WeightsMissing(
            f"{entry.description}: checkpoint '{path}' not found; pass an existing file, or none "
            f"to use '{entry.filename}' from the weights directory (`sam6d weights download "
            f"{entry.name}`; published at {entry.source})"
        )
    return path


def file_key(path: str | Path) -> str:
    """Cache-key part for a weights file: resolved path, size and modification time."""
    path = Path(path)
    st = path.stat()
    return f"{path.resolve()}:{st.st_size}:{int(st.st_mtime)}"


# ----------------------------------------------------------------------------------------- checking
@dataclass(frozen=True)
class WeightsStatus:
    name: str
    path: Path
    status: str  # "ok" | "missing" | "size mismatch" | "checksum mismatch" | "unverifiable"
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.status in ("ok", "unverifiable")


def _digests(path: Path, md5: bool) -> tuple[str, str | None]:
    h, m = hashlib.sha256(), (hashlib.md5(usedforsecurity=False) if md5 else None)
    with open(path, "rb") as f:
        while block := f.read(_CHUNK):
            h.update(block)
            if m is not None:
                m.update(block)
    return h.hexdigest(), (m.hexdigest() if m is not None else None)


def _check(entry: WeightsFile, path: Path, expected_size: int | None = None) -> WeightsStatus:
    """Status of ``path`` against ``entry`` (``expected_size`` stands in for an unknown entry size)."""
    if not path.is_file():
        return WeightsStatus(entry.name, path, "missing", f"{path.name} not in {path.parent}")
    size = entry.size if entry.size is not None else expected_size
    got = path.stat().st_size
    if size is not None and got != size:
        return WeightsStatus(entry.name, path, "size mismatch", f"expected {size} bytes, got {got}")
    if entry.sha256 is None and entry.md5_prefix is None:
        if entry.size is not None:
            return WeightsStatus(entry.name, path, "ok", f"{got} bytes (size only: no checksum published)")
        return WeightsStatus(entry.name, path, "unverifiable", f"{got} bytes; size and checksum not published")
    sha, md5 = _digests(path, entry.md5_prefix is not None)
    if entry.sha256 is not None and sha != entry.sha256.lower():
        return WeightsStatus(entry.name, path, "checksum mismatch", f"expected sha256 {entry.sha256}, got {sha}")
    # md5 is computed whenever md5_prefix is set
    if entry.md5_prefix is not None and not cast(str, md5).startswith(entry.md5_prefix.lower()):
        return WeightsStatus(
            entry.name, path, "checksum mismatch", f"expected md5 starting {entry.md5_prefix}, got {md5}"
        )
    what = "sha256" if entry.sha256 is not None else f"md5 prefix {entry.md5_prefix} (partial check)"
    return WeightsStatus(entry.name, path, "ok", f"{got} bytes, {what} matches")


def verify(
    names: Iterable[str] | None = None,
    directory: str | Path | None = None,
    *,
    registry: Mapping[str, WeightsFile] | None = None,
) -> dict[str, WeightsStatus]:
    """Per-file status of ``names`` (default: every registered file) in the weights directory."""
    reg = REGISTRY if registry is None else registry
    folder = weights_dir(directory)
    out = {}
    for name in list(names) if names else list(reg):
        entry = _lookup(name, reg)
        out[name] = _check(entry, folder / entry.filename)
    return out


# ------------------------------------------------------------------------------------------- listing
def _human(n: float | None) -> str:
    if n is None:
        return "not published"
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return ""  # pragma: no cover


def describe(directory: str | Path | None = None, *, registry: Mapping[str, WeightsFile] | None = None) -> list[str]:
    """Lines of ``sam6d weights list``: every registered file, its size, checksum, source and presence."""
    reg = REGISTRY if registry is None else registry
    folder = weights_dir(directory)
    lines = [f"weights directory: {folder}"]
    for e in reg.values():
        present = "present" if (folder / e.filename).is_file() else "not downloaded"
        size = "size not published" if e.size is None else f"{e.size} bytes ({_human(e.size)})"
        if e.sha256:
            check = f"sha256 {e.sha256}"
        elif e.md5_prefix:
            check = f"md5 prefix {e.md5_prefix} (sha256 not published)"
        else:
            check = "sha256 not published"
        where = e.url if e.url else f"manual download: {e.manual or e.source}"
        lines.append(f"{e.name:<14} {e.filename:<28} [{present}]  {e.description}")
        lines.append(f"{'':<14} {size}; {check}")
        lines.append(f"{'':<14} {where}")
    return lines


def __getattr__(name: str):
    """``download`` lives in ``sam6d.weights_fetch`` (the network side); it stays reachable from here."""
    if name == "download":
        from .weights_fetch import download

        return download
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
