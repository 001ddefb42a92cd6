"""Numeric precision of the network backends: one set of names, one autocast rule.

Every network stage (SAM, FastSAM, DINOv2, the PEM) takes ``precision`` as one of
`PRECISIONS`; float32 runs as is, the others under `torch.autocast` on the module's device.
"auto" is bfloat16 where the device computes it natively (CUDA with bf16 support; a CPU with
AVX512-BF16 or AMX), else float32: emulated bf16 on an AVX2-only CPU is about 10x slower than
float32, so asking for bfloat16 there warns once and names what to use.
"""

from __future__ import annotations

import contextlib
import functools
import warnings
from pathlib import Path

from .errors import InputError

PRECISIONS = ("float32", "bfloat16", "float16", "auto")
_BF16_CPU_FLAGS = ("avx512_bf16", "amx_bf16")  # x86 /proc/cpuinfo flags of native bf16 matmuls
_warned_slow_bf16 = False


@functools.cache
def _cpuinfo_flags() -> frozenset[str]:
    """The CPU feature flags of /proc/cpuinfo ("flags" on x86, "Features" on arm64); empty if unreadable."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return frozenset(value.split())
    return frozenset()


def cpu_has_native_bf16() -> bool:
    """True when this CPU computes bfloat16 matmuls natively (AVX512-BF16, AMX-BF16 or arm64 BF16).

    Asks PyTorch first (its own CPUID probes), then /proc/cpuinfo.
    """
    import torch

    cpu = getattr(torch, "cpu", None)
    for probe in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"):
        fn = getattr(cpu, probe, None)
        if fn is not None and fn():
            return True
    flags = _cpuinfo_flags()
    return any(f in flags for f in _BF16_CPU_FLAGS) or "bf16" in flags


def native_bf16(device_type: str) -> bool:
    """Whether bfloat16 is native on ``device_type`` ("cpu", "cuda", ...)."""
    import torch

    if device_type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device_type == "cpu":
        return cpu_has_native_bf16()
    return False


def resolve_precision(precision: str, device_type: str = "cpu") -> str:
    """A concrete precision: "auto" -> bfloat16 where native on ``device_type``, else float32."""
    if check_precision(precision) != "auto":
        return precision
    return "bfloat16" if native_bf16(str(device_type).split(":")[0]) else "float32"


def slow_bf16_message(device_type: str = "cpu") -> str | None:
    """The warning for bfloat16 on a CPU without native bf16, or None where bf16 is fine."""
    if str(device_type).split(":")[0] != "cpu" or cpu_has_native_bf16():
        return None
    import torch

    return (
        f"bfloat16 is emulated on this CPU (kernels {torch.backends.cpu.get_cpu_capability()}, no "
        "AVX512-BF16/AMX) and runs about 10x slower than float32; use --precision float32 (or auto)"
    )


def warn_if_slow_bf16(precision: str, device_type: str = "cpu") -> None:
    """Warn once per process when bfloat16 is asked for on a CPU without native bf16."""
    global _warned_slow_bf16
    if precision != "bfloat16" or _warned_slow_bf16:
        return
    msg = slow_bf16_message(device_type)
    if msg is not None:
        _warned_slow_bf16 = True
        warnings.warn(msg, RuntimeWarning, stacklevel=3)


def check_precision(precision: str, owner: str = "precision") -> str:
    """`precision` if it is one of `PRECISIONS`, else an InputError naming `owner` and the choices."""
    if precision not in PRECISIONS:
        raise InputError(f"unknown {owner} '{precision}'; use one of {', '.join(PRECISIONS)}")
    return precision


def torch_dtype(precision: str, device_type: str = "cpu"):
    """The torch dtype of a precision name ("auto" resolved for ``device_type``)."""
    import torch

    precision = resolve_precision(precision, device_type)
    return {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}[precision]


def autocast(device_type: str, precision: str):
    """Context manager: nothing for float32, else `torch.autocast(device_type, dtype)` ("auto" resolved
    for ``device_type``; bfloat16 on a CPU without native bf16 warns once)."""
    import torch

    precision = resolve_precision(precision, device_type)
    if precision == "float32":
        return contextlib.nullcontext()
    warn_if_slow_bf16(precision, device_type)
    return torch.autocast(device_type, dtype=torch_dtype(precision))
