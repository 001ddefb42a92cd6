"""Numeric precision of the network backends: one set of names, one autocast rule.

Every network stage (SAM, FastSAM, DINOv2, the PEM) takes ``precision`` as one of
`PRECISIONS`; float32 runs as is, the others under `torch.autocast` on the module's device.
"""
from __future__ import annotations

import contextlib

from .errors import InputError

PRECISIONS = ("float32", "bfloat16", "float16")


def check_precision(precision: str, owner: str = "precision") -> str:
    """`precision` if it is one of `PRECISIONS`, else an InputError naming `owner` and the choices."""
    if precision not in PRECISIONS:
        raise InputError(f"unknown {owner} '{precision}'; use one of {', '.join(PRECISIONS)}")
    return precision


def torch_dtype(precision: str):
    """The torch dtype of a precision name."""
    import torch
    return {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}[check_precision(precision)]


def autocast(device_type: str, precision: str):
    """Context manager: nothing for float32, else `torch.autocast(device_type, dtype)`."""
    import torch
    if check_precision(precision) == "float32":
        return contextlib.nullcontext()
    return torch.autocast(device_type, dtype=torch_dtype(precision))
