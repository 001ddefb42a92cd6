"""Headless rendering of ObjectModels, used by onboarding, verification, synthesis, the demo and
evaluation: the backend-independent contract in ``base.py``, one file per backend."""

from __future__ import annotations

import logging

from ..errors import InputError, RendererUnavailable
from .base import MeshArrays, Renderer, RenderOutput, mesh_arrays, render_views

log = logging.getLogger(__name__)

__all__ = ["RenderOutput", "Renderer", "MeshArrays", "make_renderer", "render_views", "mesh_arrays"]

_LOGGED: set[str] = set()


def make_renderer(backend: str = "auto") -> Renderer:
    """A renderer: "moderngl" (EGL, context created on first render), "torch", or "auto" (moderngl
    if its context starts here, else torch; the choice is logged once)."""
    if backend == "moderngl":
        from .moderngl_backend import ModernGLRenderer

        return ModernGLRenderer()
    if backend == "torch":
        from .torch_backend import TorchRenderer

        return TorchRenderer()
    if backend != "auto":
        raise InputError(f"unknown renderer backend {backend!r}; use 'auto', 'moderngl' or 'torch'")
    from .moderngl_backend import ModernGLRenderer

    r = ModernGLRenderer()
    try:
        r._context()
        chosen: Renderer = r
    except RendererUnavailable as e:
        from .torch_backend import TorchRenderer

        chosen = TorchRenderer()
        if chosen.name not in _LOGGED:
            log.warning("renderer: moderngl unavailable (%s); using the PyTorch rasteriser", e)
    if chosen.name not in _LOGGED:
        _LOGGED.add(chosen.name)
        log.info("renderer: using the %s backend", chosen.name)
    return chosen
