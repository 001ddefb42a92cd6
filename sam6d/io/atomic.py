"""Atomic file writes: data goes to a temporary file in the target's directory, then ``os.replace``.

A reader never sees a partial file under the final name, even if the writer crashes. Parent
directories are created. New files get the usual permissions (0o666 minus the umask); an existing
file keeps its mode.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "atomic_save_png",
    "atomic_save_npz",
    "encode_image",
    "to_jsonable",
    "clean_stale_tmp",
]

STALE_TMP_S = 600.0  # a temporary file untouched this long belongs to a killed writer


def _default_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


_DEFAULT_MODE = _default_mode()


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = path.stat().st_mode & 0o777 if path.exists() else _DEFAULT_MODE
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def clean_stale_tmp(folder: str | Path, max_age_s: float = STALE_TMP_S) -> list[Path]:
    """Remove the ``.NAME.*.tmp`` files that killed atomic writes left in ``folder`` (older than
    ``max_age_s``, so a write in progress in another process is left alone); returns those removed."""
    import time

    removed: list[Path] = []
    folder, now = Path(folder), time.time()
    if not folder.is_dir():
        return removed
    for p in folder.glob(".*.tmp"):
        try:
            if p.is_file() and now - p.stat().st_mtime > max_age_s:
                p.unlink()
                removed.append(p)
        except FileNotFoundError:  # another process cleaned it first
            pass
    return removed


def atomic_write_text(path: str | Path, text: str, encoding: str = "utf-8") -> Path:
    """Write a text file atomically."""
    return atomic_write_bytes(path, text.encode(encoding))


def to_jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays (and tuples, Paths) inside ``obj`` to plain JSON types."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def atomic_write_json(path: str | Path, obj: Any, indent: int | None = None) -> Path:
    """Write ``obj`` as JSON atomically (numpy values converted); ``.json.gz`` is gzipped."""
    text = json.dumps(to_jsonable(obj), indent=indent)
    if str(path).endswith(".gz"):
        import gzip

        return atomic_write_bytes(path, gzip.compress(text.encode("utf-8"), mtime=0))
    return atomic_write_text(path, text)


def encode_image(image: np.ndarray, ext: str = ".png") -> bytes:
    """Encode an RGB(A) or grey image to file bytes. uint8 (H,W)/(H,W,3)/(H,W,4); uint16 (H,W) for PNG."""
    import cv2

    from ..errors import InputError

    img = np.asarray(image)
    if img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"cannot save a {img.dtype} image; convert it to uint8 (or uint16 for depth PNG)")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 3 and img.shape[2] == 3:
        img = img[:, :, ::-1]
    elif img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, [2, 1, 0, 3]]
    elif img.ndim != 2:
        raise InputError(f"cannot save an image of shape {img.shape}; expected (H, W), (H, W, 3) or (H, W, 4)")
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(img))
    if not ok:
        raise InputError(f"could not encode a {img.dtype} {img.shape} image as {ext}; use .png")
    return buf.tobytes()


def atomic_save_png(path: str | Path, image: np.ndarray) -> Path:
    """Save a uint8 grey/RGB/RGBA or uint16 grey image as PNG atomically (RGB order in, RGB in the file)."""
    return atomic_write_bytes(path, encode_image(image, ".png"))


def atomic_save_npz(path: str | Path, compressed: bool = True, **arrays: np.ndarray) -> Path:
    """``np.savez(_compressed)`` to ``path`` atomically (the name is used as given)."""
    buf = io.BytesIO()
    # numpy's stub: mypy cannot tell that no key of **arrays is savez's allow_pickle: bool
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)  # type: ignore[arg-type]
    return atomic_write_bytes(path, buf.getvalue())
