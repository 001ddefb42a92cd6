"""Checkpoint contents shared by the weights loaders: reading, comparing with a model, hashing.

Every loader (PEM, SAM, DINOv2, MAE) checks a file the same way before loading it: missing,
unexpected and mis-shaped keys are collected into one report whose summary goes into the
loader's error message, next to its own hint about what the file looks like. torch is imported
only inside the functions that need it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from .errors import InputError, name_list

_LIST_LIMIT = 10


@dataclass
class StateDictReport:
    """How a state dict matches a model. Keys are as in the model's own `state_dict()`."""

    missing: list[str] = field(default_factory=list)  # in the model, not in the state
    unexpected: list[str] = field(default_factory=list)  # in the state, not in the model
    mismatched: list[tuple[str, tuple, Any]] = field(default_factory=list)  # (key, expected shape, got)
    tolerated: list[str] = field(default_factory=list)  # allowed to be absent or to differ, ignored
    matched: int = 0  # keys with the right shape

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def summary(self, limit: int = _LIST_LIMIT) -> str:
        """One paragraph listing the first `limit` bad keys of each kind with their counts."""

        def block(name: str, items: list[str]) -> str:
            return f"{len(items)} {name}: " + name_list(items, limit)

        parts = [f"{self.matched} keys match"]
        if self.missing:
            parts.append(block("missing", self.missing))
        if self.unexpected:
            parts.append(block("unexpected", self.unexpected))
        if self.mismatched:
            parts.append(block("mis-shaped", [f"{k} (model {tuple(e)}, file {g})" for k, e, g in self.mismatched]))
        if self.tolerated:
            parts.append(block("ignored", self.tolerated))
        return "; ".join(parts)


def compare_state_dict(
    expected: Mapping[str, Any], state: Mapping[str, Any], tolerated: Callable[[str], bool] = lambda key: False
) -> StateDictReport:
    """Compare `state` with `expected` (key -> tensor or shape, e.g. `model.state_dict()`).

    A value without a shape (not a tensor) counts as mis-shaped, reported by its type name.
    Keys for which `tolerated(key)` is true never make the report fail.
    """
    report = StateDictReport()
    for key, ref in expected.items():
        want = tuple(getattr(ref, "shape", ref))
        if key not in state:
            (report.tolerated if tolerated(key) else report.missing).append(key)
            continue
        val = state[key]
        got = tuple(val.shape) if hasattr(val, "shape") else type(val).__name__
        if got == want:
            report.matched += 1
        elif tolerated(key):
            report.tolerated.append(key)
        else:
            report.mismatched.append((key, want, got))
    for key in state:
        if key not in expected:
            (report.tolerated if tolerated(key) else report.unexpected).append(key)
    return report


def state_hash(weights) -> str:
    """Short content hash of a module's state_dict or of a state_dict (names and bytes), for cache keys
    of weights that come from memory rather than from a file."""
    import hashlib

    import torch

    h = hashlib.sha1()
    state = weights.state_dict() if hasattr(weights, "state_dict") else weights
    for key, value in state.items():
        h.update(key.encode())
        h.update(value.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]


def read_checkpoint(path, what: str):
    """``torch.load`` of a weights file on the CPU, memory-mapped where the format allows
    (legacy non-zip files are read whole), ``weights_only``. Any failure raises InputError
    "cannot read {what} checkpoint '{path}': ..." with a hint to re-download it."""
    import torch

    try:
        try:
            return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError as e:  # legacy (non-zip) serialisation cannot be memory-mapped
            if "mmap" not in str(e):
                raise
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - truncated download, wrong file, pickled objects
        raise InputError(
            f"cannot read {what} checkpoint '{path}': the file is damaged or incomplete "
            f"({_first_line(e)}); {_redownload_hint(path)}"
        ) from None


def _first_line(exc: BaseException) -> str:
    """The first line of an exception's text (torch's advice on weights_only and filing issues dropped)."""
    text = str(exc).strip().splitlines()
    first = text[0].split(". ")[0].rstrip(".") if text else ""
    return f"{type(exc).__name__}: {first}".rstrip(": ")


def _redownload_hint(path) -> str:
    """How to get a checkpoint again: `sam6d weights download NAME` when the file name is a known one."""
    from pathlib import Path

    from .weights import REGISTRY

    names = [n for n, f in REGISTRY.items() if f.filename == Path(path).name]
    if names:
        return f"get it again with `sam6d weights download {names[0]}` (`sam6d weights verify` checks it)"
    return "download it again (`sam6d weights list` shows the official files and their sources)"
