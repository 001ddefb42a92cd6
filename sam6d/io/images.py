"""Reading and writing RGB and depth images.

RGB comes back as (H, W, 3) uint8 in RGB order. Depth comes back as (H, W) float32 metres with
0 = missing. A 16-bit depth PNG holds BOP units: ``depth_mm = value * depth_scale``.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import atomic_save_png, atomic_write_bytes, encode_image

__all__ = ["read_rgb", "read_depth", "write_rgb", "write_depth_png", "as_rgb_uint8", "decode_image"]

_EXR_HINT = "install an EXR reader with `pip install sam6d[exr]`, or save the depth as .npy (metres)"


def _readable(path: str | Path, what: str) -> Path:
    """``path`` as a Path; InputError if it is not an existing, readable file."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} file not found: '{p}'; check the path")
    if not os.access(p, os.R_OK):
        raise InputError(f"cannot read {what} file '{p}' (permission denied); check its permissions")
    return p


def _read_file(path: str | Path, what: str) -> bytes:
    p = _readable(path, what)
    try:
        return p.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read {what} file '{p}' ({e}); check its permissions") from e


_PNG_SIGNATURE, _PNG_END = b"\x89PNG\r\n\x1a\n", b"IEND\xaeB`\x82"


def _check_complete(data: bytes, path: str | Path, what: str) -> None:
    """InputError naming the file when a PNG or JPEG ends early (checked before decoding, so the
    decoder prints nothing of its own)."""
    end = None
    if data.startswith(_PNG_SIGNATURE) and not data.rstrip(b"\0")[-8:] == _PNG_END:
        end = "PNG: no IEND chunk"
    elif data.startswith(b"\xff\xd8") and b"\xff\xd9" not in data[-4096:]:
        end = "JPEG: no end-of-image marker"
    if end:
        raise InputError(
            f"{what} file '{path}' is truncated or corrupt ({end}, {len(data)} bytes); copy or export it again"
        )


def decode_image(path: str | Path, what: str) -> np.ndarray:
    """Decode an image file with OpenCV, unchanged (bit depth and channels kept), BGR order."""
    import cv2

    data = _read_file(path, what)
    _check_complete(data, path, what)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if img is None and (data.startswith(_PNG_SIGNATURE) or data.startswith(b"\xff\xd8")):
        raise InputError(f"{what} file '{path}' is corrupt (the decoder rejected its data); copy or export it again")
    if img is None:
        raise InputError(f"cannot decode {what} file '{path}'; it is not a readable image (use .png or .jpg)")
    return img


def as_rgb_uint8(img: np.ndarray, name: str = "image") -> np.ndarray:
    """RGB-ordered array of any common layout -> (H, W, 3) uint8.

    Grey (H, W)/(H, W, 1) is repeated, alpha is dropped, uint16 is scaled by 255/65535,
    float is taken as [0, 1].
    """
    img = np.asarray(img)
    if img.ndim == 3 and img.shape[2] in (1, 2):  # grey or grey+alpha
        img = img[:, :, 0]
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise InputError(f"{name} has shape {img.shape}; expected (H, W), (H, W, 3) or (H, W, 4)")
    img = img[:, :, :3]
    if img.dtype == np.uint16:
        img = np.round(img.astype(np.float32) * (255.0 / 65535.0))
    elif img.dtype.kind == "f":
        img = np.clip(np.nan_to_num(img.astype(np.float32)), 0.0, 1.0) * 255.0 + 0.5
    elif img.dtype != np.uint8:
        raise InputError(f"{name} has dtype {img.dtype}; expected uint8, uint16 or float in [0, 1]")
    return np.ascontiguousarray(img.astype(np.uint8))


def read_rgb(path: str | Path) -> np.ndarray:
    """Read a colour image (png/jpg/...) as (H, W, 3) uint8 RGB; grey -> 3 channels, alpha dropped."""
    img = decode_image(path, "RGB image")
    if img.dtype == np.uint16 and (img.ndim == 2 or img.shape[2] == 1):
        import warnings

        warnings.warn(
            f"RGB image '{path}' is a one-channel 16-bit image, which looks like a depth map; "
            "pass the colour image as the RGB input (and this file as depth)",
            UserWarning,
            stacklevel=2,
        )
    if img.ndim == 3 and img.shape[2] == 3:
        img = img[:, :, ::-1]
    elif img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, [2, 1, 0, 3]]
    return as_rgb_uint8(img, name=f"RGB image '{path}'")


def _check_scale(depth_scale: float) -> float:
    s = float(depth_scale)
    if not np.isfinite(s) or s <= 0:
        raise InputError(
            f"depth_scale must be a positive number (mm per depth unit), got {depth_scale}; "
            "use 1.0 for depth PNGs in millimetres"
        )
    return s


def _read_exr(path: Path) -> np.ndarray:
    """Single-channel float depth from an OpenEXR file (metres)."""
    try:
        import OpenEXR
    except ImportError as e:
        raise InputError(f"cannot read EXR depth '{path}': no EXR reader is installed; {_EXR_HINT}") from e
    _readable(path, "depth")
    names = ("Z", "depth", "Depth", "Y", "R", "V")
    if hasattr(OpenEXR, "File"):  # OpenEXR >= 3.3
        with OpenEXR.File(str(path)) as f:
            channels = f.channels()
            key = next((n for n in names if n in channels), next(iter(channels)))
            arr = np.asarray(channels[key].pixels)
            if arr.ndim == 3:  # packed "RGB"/"RGBA" channel
                arr = arr[:, :, 0]
            return arr.astype(np.float32)
    import Imath  # legacy OpenEXR bindings

    f = OpenEXR.InputFile(str(path))
    header = f.header()
    win = header["dataWindow"]
    w, h = win.max.x - win.min.x + 1, win.max.y - win.min.y + 1
    key = next((n for n in names if n in header["channels"]), next(iter(header["channels"])))
    raw = f.channel(key, Imath.PixelType(Imath.PixelType.FLOAT))
    return np.frombuffer(raw, np.float32).reshape(h, w).copy()


def _single_channel(img: np.ndarray, path: Path) -> np.ndarray:
    if img.ndim == 3:
        if img.shape[2] == 1 or all(np.array_equal(img[:, :, 0], img[:, :, c]) for c in range(1, img.shape[2])):
            return img[:, :, 0]
        raise InputError(
            f"depth '{path}' has {img.shape[2]} different channels; depth must be a "
            "single-channel 16-bit PNG (BOP units) or a float .npy in metres"
        )
    return img


def read_depth(path: str | Path, depth_scale: float = 1.0) -> np.ndarray:
    """Read depth as (H, W) float32 metres (0 = missing).

    16-bit PNG/TIFF: BOP units, metres = value * depth_scale / 1000. Float .npy/.exr/.tiff: metres
    (depth_scale is ignored). 8-bit images are rejected: they cannot hold metric depth.
    """
    p = Path(path)
    scale = _check_scale(depth_scale)
    suffix = p.suffix.lower()
    if suffix == ".npy":
        data = _read_file(p, "depth")
        try:
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        except Exception as e:
            raise InputError(f"cannot read depth '{p}' as a numpy .npy file ({e}); save it with np.save") from e
        if arr.dtype.kind != "f":
            raise InputError(
                f"depth '{p}' is a {arr.dtype} .npy; a .npy depth must hold float metres: "
                "save depth_mm.astype(np.float32) / 1000, or write a 16-bit PNG with write_depth_png"
            )
    elif suffix == ".exr":
        arr = _read_exr(p)
    else:
        arr = _single_channel(decode_image(p, "depth"), p)
        if arr.dtype == np.uint8:
            raise InputError(
                f"depth '{p}' is an 8-bit image; depth must be a 16-bit PNG in BOP units "
                "(value * depth_scale = millimetres) or a float .npy in metres. 8-bit depth "
                "(e.g. a visualisation) has lost the metric values; export the raw depth"
            )
        if arr.dtype == np.uint16 or arr.dtype.kind in "iu":
            arr = arr.astype(np.float32) * np.float32(scale / 1000.0)
    arr = np.asarray(arr)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2:
        raise InputError(f"depth '{p}' has shape {arr.shape}; expected a single-channel (H, W) image")
    arr = arr.astype(np.float32)
    arr[~np.isfinite(arr)] = 0.0
    return arr


def write_rgb(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an (H, W, 3) uint8 RGB image (.png, .jpg, ...) atomically."""
    rgb = as_rgb_uint8(rgb, name="rgb")
    return atomic_write_bytes(path, encode_image(rgb, Path(path).suffix.lower() or ".png"))


def write_depth_png(path: str | Path, depth_m: np.ndarray, depth_scale: float = 1.0) -> Path:
    """Write (H, W) metres as a 16-bit PNG in BOP units: value = round(depth_mm / depth_scale).

    Missing (0 or non-finite) stays 0. Raises InputError if a value does not fit in uint16.
    """
    scale = _check_scale(depth_scale)
    d = np.asarray(depth_m, dtype=np.float64)
    if d.ndim != 2:
        raise InputError(f"depth has shape {d.shape}; expected (H, W) metres")
    d = np.where(np.isfinite(d), d, 0.0)
    if (d < 0).any():
        raise InputError("depth has negative values; depth must be z in metres (0 = missing)")
    v = np.round(d * 1000.0 / scale)
    if v.max(initial=0) > 65535:
        need = float(d.max()) * 1000.0 / 65535.0
        step = 10.0 ** (np.floor(np.log10(need)) - 3)
        need = float(np.ceil(need / step) * step)  # 4 significant digits, rounded up
        raise InputError(
            f"depth up to {d.max():.3f} m does not fit a 16-bit PNG at depth_scale={scale}; "
            f"use depth_scale >= {need:.4g} (coarser steps) or save a float .npy in metres"
        )
    return atomic_save_png(path, v.astype(np.uint16))
