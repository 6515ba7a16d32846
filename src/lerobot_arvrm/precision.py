"""Where bf16 pays off: the hardware test behind ``ARVRMConfig.frozen_encoder_precision`` and
``inference_precision`` and the bf16 text scan of exact retrieval; and the bf16 weight copy both
precision settings run (:class:`Bf16MatmulCopy`).

bf16 matmuls are fast on CUDA and on CPUs with AMX or AVX-512-BF16 (oneDNN uses them); elsewhere
PyTorch emulates bf16 on the CPU, which is slower than fp32, so "auto" keeps fp32 there.
"""

from __future__ import annotations

import contextlib
import copy
import functools
from pathlib import Path

import torch
from torch import nn

PRECISIONS = ("auto", "bf16", "fp32")
# /proc/cpuinfo flags of the x86 instructions oneDNN runs bf16 matmuls on.
CPU_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_name(cpuinfo: str = "/proc/cpuinfo") -> str:
    """The CPU's model name, as ``/proc/cpuinfo`` gives it ("?" where it does not)."""
    try:
        with open(cpuinfo) as f:
            return next((line.split(":", 1)[1].strip() for line in f if "model name" in line), "?")
    except OSError:
        return "?"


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
    """``"auto"`` | ``"bf16"`` | ``"fp32"`` -> the dtype to compute in on ``device``."""
    if setting not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {setting!r}")
    if setting == "auto":
        return torch.bfloat16 if bf16_is_fast(device) else torch.float32
    return torch.bfloat16 if setting == "bf16" else torch.float32


_MATMUL_MODULES = (nn.Linear, nn.Conv1d, nn.Conv2d)


class Bf16MatmulCopy:
    """A module's copy whose Linear and Conv weights and biases are stored in bf16, for running
    it under bf16 autocast without casting the weights at every call.

    Autocast casts a weight to bf16 every time it is used, unless the weight requires grad (then
    it caches the cast, but only until the autocast region ends): for a frozen encoder, or a
    policy called once per control step, every call paid for casting all its weights (a quarter of
    a ViT-B/16's time on two frames). Those layers cast their inputs to bf16 under autocast anyway,
    so the copy's outputs equal the fp32 module's under autocast, bit for bit. The fp32 module
    stays the source of truth: "fp32" keeps running it unrounded, and the copy is made again when
    any of its parameters changed (a PyTorch optimizer's step, ``load_state_dict``, a move to
    another device: their version counters and storage tell). Changes that bypass the version
    counter are not seen: writes through ``param.data`` and fused optimizer kernels
    (``torch.optim.AdamW(fused=True)``; LeRobot's presets do not use them). The copy follows the
    module's train/eval mode. One copy is kept. It is a plain attribute of its owner, not a
    submodule: not in the state dict, not moved by ``.to``.
    """

    def __init__(self):
        self._copy: tuple[tuple, nn.Module] | None = None

    @staticmethod
    def _stamp(module: nn.Module) -> tuple:
        return tuple((p.device, p.data_ptr(), p._version) for p in module.parameters())

    def get(self, module: nn.Module, without: tuple = ()) -> nn.Module:
        """The bf16 copy of ``module`` as it is now; the objects in ``without`` (caches the
        copy's caller never reads) are not copied: the copy holds None in their place."""
        stamp = self._stamp(module)
        if self._copy is None or self._copy[0] != stamp:
            self._copy = None  # free the old copy before making the new one
            bf16 = copy.deepcopy(module, memo={id(obj): None for obj in without})
            for layer in bf16.modules():
                if isinstance(layer, _MATMUL_MODULES):
                    layer.to(torch.bfloat16)
            self._copy = (stamp, bf16.requires_grad_(False))
        return self._copy[1].train(module.training)

    @contextlib.contextmanager
    def running(self, module: nn.Module, precision: str, without: tuple = ()):
        """The module to run in ``precision`` ("auto" | "bf16" | "fp32") on the device ``module``
        is on: in fp32 ``module`` itself, with autocast off; in bf16 its copy (:meth:`get`),
        under autocast, so outputs are bf16: callers convert what they keep with ``.float()``."""
        device = next(module.parameters()).device
        bf16 = resolve_precision(precision, device) == torch.bfloat16
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            yield self.get(module, without) if bf16 else module
