"""Errors raised for bad input. Every message names the problem and the fix."""

from __future__ import annotations


class Sam6dError(Exception):
    """Base class of sam6d's own errors."""


class InputError(Sam6dError, ValueError):
    """An input file or array is unusable (wrong units, sizes, missing intrinsics, ...)."""


class MeshError(InputError):
    """A mesh cannot be used (empty, no faces, unreadable)."""


class RendererUnavailable(Sam6dError, RuntimeError):
    """The requested rendering backend cannot start on this machine."""


def name_list(names, limit: int = 8) -> str:
    """ "a, b, c, ... (N more)": the first ``limit`` names, for messages that list bad keys or files."""
    names = [str(n) for n in names]
    more = f", ... ({len(names) - limit} more)" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more
