"""The trainer's default numeric precision for the machine at hand: ``${buol.precision:}``.

bfloat16 autocast pays off only where the hardware computes bfloat16 natively. Measured with
``benchmarks/model2d.py`` (2D training step, batch 8, one thread): on a Xeon with AMX, bf16-mixed
took ~35 % less CPU time than 32-true; on a Xeon with AVX-512 but neither AVX512-BF16 nor AMX
(oneDNN then emulates bfloat16) it took 2.46× as long (4.61 s against 1.88 s per step), on an
AVX2-only AMD EPYC (Zen 3) 11.1× (29.5 s against 2.66 s, ``--compare precision``).
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import OmegaConf

NATIVE_BF16_FLAGS = ("avx512_bf16", "amx_bf16")


def native_bf16_cpu(cpuinfo: str | None = None) -> bool:
    """Whether the CPU computes bfloat16 natively (an AVX512-BF16 or AMX flag in
    ``/proc/cpuinfo``; False where that file does not exist, e.g. macOS)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return False
    return bool(set(cpuinfo.split()) & set(NATIVE_BF16_FLAGS))


def default_precision() -> str:
    """``bf16-mixed`` on a CUDA GPU with bfloat16 or a CPU with native bfloat16, ``16-mixed``
    on an older GPU, else ``32-true``."""
    import torch

    if torch.cuda.is_available():
        return "bf16-mixed" if torch.cuda.is_bf16_supported() else "16-mixed"
    return "bf16-mixed" if native_bf16_cpu() else "32-true"


OmegaConf.register_new_resolver("buol.precision", default_precision, replace=True)
