"""The trainer's default precision follows the hardware (buol.precision)."""

from __future__ import annotations

from omegaconf import OmegaConf

import buol  # noqa: F401  (registers ${buol.precision:})
from buol import precision


def test_native_bf16_is_read_from_the_cpu_flags():
    assert precision.native_bf16_cpu("flags\t: fpu sse avx512f amx_bf16 amx_tile\n")
    assert precision.native_bf16_cpu("flags\t: fpu avx512f avx512_bf16\n")
    # AVX-512 alone: oneDNN emulates bfloat16 (2.46x slower than float32, measured)
    assert not precision.native_bf16_cpu("flags\t: fpu avx2 avx512f avx512bw avx512vl\n")
    assert not precision.native_bf16_cpu("")


def test_default_precision_on_the_cpu(monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(precision, "native_bf16_cpu", lambda: True)
    assert OmegaConf.create({"p": "${buol.precision:}"}).p == "bf16-mixed"
    monkeypatch.setattr(precision, "native_bf16_cpu", lambda: False)
    assert OmegaConf.create({"p": "${buol.precision:}"}).p == "32-true"


def test_default_precision_on_a_gpu(monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: False)
    assert precision.default_precision() == "16-mixed"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: True)
    assert precision.default_precision() == "bf16-mixed"
