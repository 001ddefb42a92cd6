"""sam6d: SAM-6D zero-shot 6D object pose estimation in pure PyTorch.

``import sam6d`` stays light: heavy modules load on first use.
"""

from __future__ import annotations

from importlib import import_module

__version__ = "0.1.0"

_LAZY = {
    "SAM6D": "sam6d.pipeline",
    "ObjectModel": "sam6d.types",
    "Observation": "sam6d.types",
    "ObjectTemplates": "sam6d.types",
    "Proposals": "sam6d.types",
    "Detections": "sam6d.types",
    "PoseEstimates": "sam6d.types",
    "Descriptors": "sam6d.types",
}

__all__ = list(_LAZY) + ["__version__"]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'sam6d' has no attribute {name!r}")
