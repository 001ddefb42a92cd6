"""Precision names: "auto" picks bfloat16 only where it is native, bfloat16 on a CPU without it warns."""

from __future__ import annotations

import contextlib
import warnings

import pytest
import torch

from sam6d import precision as P
from sam6d.errors import InputError


@pytest.fixture
def fresh_warning(monkeypatch):
    monkeypatch.setattr(P, "_warned_slow_bf16", False)


def test_auto_is_float32_without_native_bf16_and_bfloat16_with_it(monkeypatch):
    monkeypatch.setattr(P, "cpu_has_native_bf16", lambda: False)
    assert P.resolve_precision("auto", "cpu") == "float32" and P.torch_dtype("auto") is torch.float32
    assert isinstance(P.autocast("cpu", "auto"), contextlib.nullcontext)
    monkeypatch.setattr(P, "cpu_has_native_bf16", lambda: True)
    assert P.resolve_precision("auto", "cpu") == "bfloat16" and P.torch_dtype("auto", "cpu") is torch.bfloat16
    with P.autocast("cpu", "auto"):
        assert torch.nn.functional.linear(torch.ones(2, 3), torch.ones(4, 3)).dtype is torch.bfloat16
    assert P.resolve_precision("float16", "cpu") == "float16"  # explicit names pass through
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert P.resolve_precision("auto", "cuda:0") == "float32"  # no GPU: nothing native there
    with pytest.raises(InputError, match="unknown precision 'fp8'; use one of float32, bfloat16, float16, auto"):
        P.resolve_precision("fp8")


def test_native_bf16_detection_reads_cpuinfo_flags(monkeypatch, tmp_path):
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
    for flags, native in (
        ("fpu avx avx2 fma", False),
        ("fpu avx2 avx512f avx512_bf16", True),
        ("fpu avx2 amx_tile amx_bf16", True),
    ):
        monkeypatch.setattr(P, "_cpuinfo_flags", lambda f=flags: frozenset(f.split()))
        assert P.cpu_has_native_bf16() is native, flags
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: True, raising=False)
    assert P.cpu_has_native_bf16()  # torch's own probe wins


def test_cpuinfo_parser_finds_the_flag_line():
    flags = P._cpuinfo_flags()
    if flags:  # Linux: the real CPU's flags
        assert "fpu" in flags or "fp" in flags


def test_bfloat16_on_a_cpu_without_native_support_warns_once_naming_the_fix(monkeypatch, fresh_warning):
    monkeypatch.setattr(P, "cpu_has_native_bf16", lambda: False)
    with pytest.warns(RuntimeWarning, match=r"bfloat16 is emulated on this CPU .* use --precision float32 \(or auto\)"):
        with P.autocast("cpu", "bfloat16"):
            pass
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with P.autocast("cpu", "bfloat16"):  # once per process
            pass
        P.warn_if_slow_bf16("bfloat16", "cuda")


def test_no_warning_where_bfloat16_is_native(monkeypatch, fresh_warning):
    monkeypatch.setattr(P, "cpu_has_native_bf16", lambda: True)
    assert P.slow_bf16_message("cpu") is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with P.autocast("cpu", "bfloat16"):
            pass
    monkeypatch.setattr(P, "cpu_has_native_bf16", lambda: False)
    assert P.slow_bf16_message("cuda") is None and "10x slower" in P.slow_bf16_message("cpu")


def test_cli_resolves_auto_and_warns_in_one_line(monkeypatch, fresh_warning, capsys):
    from argparse import Namespace

    from sam6d.cli.common import _precision

    monkeypatch.setattr(P, "cpu_has_native_bf16", lambda: False)
    assert _precision(Namespace(precision="auto", device="cpu", command="run")) == "float32"
    assert capsys.readouterr().err == ""
    assert _precision(Namespace(precision="bfloat16", device="cpu", command="run")) == "bfloat16"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sam6d run: warning: bfloat16 is emulated on this CPU")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with P.autocast("cpu", "bfloat16"):  # the CLI's line was the one warning
            pass
    monkeypatch.setattr(P, "cpu_has_native_bf16", lambda: True)
    assert _precision(Namespace(precision="auto", device="cpu", command="onboard")) == "bfloat16"
