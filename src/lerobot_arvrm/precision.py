"""Where bf16 pays off: the hardware test behind ``ARVRMConfig.frozen_encoder_precision`` and the
bf16 text scan of exact retrieval.

bf16 matmuls are fast on CUDA and on CPUs with AMX or AVX-512-BF16 (oneDNN uses them); elsewhere
PyTorch emulates bf16 on the CPU, which is slower than fp32, so "auto" keeps fp32 there.
"""

from __future__ import annotations

import functools
from pathlib import Path

import torch

PRECISIONS = ("auto", "bf16", "fp32")
# /proc/cpuinfo flags of the x86 instructions oneDNN runs bf16 matmuls on.
CPU_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


@functools.cache
def cpu_has_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether this CPU has bf16 matmul instructions (AMX-BF16 or AVX-512-BF16)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:  # not Linux: no flags to read, keep fp32
        return False
    flags = next((line.split(":", 1)[1].split() for line in text.splitlines() if line.startswith("flags")), [])
    return any(flag in flags for flag in CPU_BF16_FLAGS)


def bf16_is_fast(device: torch.device | str) -> bool:
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return device.type == "cpu" and cpu_has_bf16()


def resolve_precision(setting: str, device: torch.device | str) -> torch.dtype:
    """``"auto"`` | ``"bf16"`` | ``"fp32"`` -> the dtype the frozen encoders compute in on ``device``."""
    if setting not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {setting!r}")
    if setting == "auto":
        return torch.bfloat16 if bf16_is_fast(device) else torch.float32
    return torch.bfloat16 if setting == "bf16" else torch.float32
