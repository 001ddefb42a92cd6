"""COCO run-length encoding of binary masks.

Uncompressed RLE: ``{"counts": [n0, n1, ...], "size": [H, W]}`` with runs over the mask in
column-major (Fortran) order, alternating 0-runs and 1-runs and starting with a 0-run (possibly of
length 0); this is what SAM-6D writes. Compressed RLE has ``counts`` as a pycocotools string.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

__all__ = ["mask_to_rle", "rle_to_mask", "mask_to_compressed_rle", "rle_area"]


def _as_mask(mask) -> np.ndarray:
    m = np.asarray(mask)
    if m.ndim != 2:
        raise InputError(f"mask has shape {m.shape}; expected (H, W)")
    return m > 0 if m.dtype != bool else m


def mask_to_rle(mask: np.ndarray) -> dict:
    """(H, W) bool -> uncompressed column-major COCO RLE (vectorised)."""
    m = _as_mask(mask)
    h, w = m.shape
    flat = m.T.ravel()
    if flat.size == 0:
        return {"counts": [0], "size": [h, w]}
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    if flat[0]:
        runs = [0] + runs
    return {"counts": [int(r) for r in runs], "size": [int(h), int(w)]}


def _size(rle: dict) -> tuple[int, int]:
    try:
        h, w = (int(x) for x in rle["size"])
    except (KeyError, TypeError, ValueError) as e:
        got = list(rle) if isinstance(rle, dict) else repr(rle)
        raise InputError(f"RLE needs 'size': [H, W] and 'counts' (got {got})") from e
    return h, w


def rle_to_mask(rle: dict) -> np.ndarray:
    """Uncompressed (list counts) or compressed (string counts) COCO RLE -> (H, W) bool."""
    h, w = _size(rle)
    counts = rle.get("counts")
    if isinstance(counts, (str, bytes)):
        from pycocotools import mask as mask_utils

        enc = {"size": [h, w], "counts": counts.encode("ascii") if isinstance(counts, str) else counts}
        try:
            return mask_utils.decode(enc).astype(bool)
        except Exception as e:
            raise InputError(f"cannot decode compressed RLE of size {h}x{w} ({e}); the counts string is corrupt") from e
    c = np.asarray(counts, dtype=np.int64)
    if c.ndim != 1 or (c < 0).any() or int(c.sum()) != h * w:
        raise InputError(
            f"RLE counts sum to {int(c.sum()) if c.ndim == 1 else '?'} but size {h}x{w} needs "
            f"{h * w}; the segmentation does not match the image size"
        )
    values = (np.arange(c.size) % 2).astype(bool)
    return np.repeat(values, c).reshape(w, h).T.copy()


def mask_to_compressed_rle(mask: np.ndarray) -> dict:
    """(H, W) bool -> compressed COCO RLE with ``counts`` as a str (JSON-ready)."""
    from pycocotools import mask as mask_utils

    m = _as_mask(mask)
    enc = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
    return {"counts": enc["counts"].decode("ascii"), "size": [int(x) for x in enc["size"]]}


def rle_area(rle: dict) -> int:
    """Number of foreground pixels of an RLE (either form)."""
    counts = rle.get("counts")
    if isinstance(counts, (str, bytes)):
        return int(rle_to_mask(rle).sum())
    return int(np.asarray(counts, np.int64)[1::2].sum())
