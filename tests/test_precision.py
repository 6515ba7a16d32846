"""The bf16 choice: "auto" is bf16 on CUDA and on CPUs with bf16 matmul instructions, else fp32."""

import pytest
import torch

from lerobot_arvrm import precision


@pytest.mark.parametrize(
    ("flags", "expected"),
    [("fpu avx512f amx_bf16 amx_tile", True), ("fpu avx512f avx512_bf16", True), ("fpu avx2 avx512f", False)],
)
def test_cpu_bf16_is_read_from_the_cpuinfo_flags(tmp_path, flags, expected):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(f"processor\t: 0\nflags\t\t: {flags}\n")
    assert precision.cpu_has_bf16(str(cpuinfo)) is expected


def test_no_cpuinfo_means_no_bf16(tmp_path):
    assert precision.cpu_has_bf16(str(tmp_path / "missing")) is False


@pytest.mark.parametrize("has_bf16", [False, True])
def test_auto_follows_the_hardware_and_explicit_settings_do_not(monkeypatch, has_bf16):
    monkeypatch.setattr(precision, "cpu_has_bf16", lambda: has_bf16)
    assert precision.resolve_precision("auto", "cpu") == (torch.bfloat16 if has_bf16 else torch.float32)
    assert precision.resolve_precision("bf16", "cpu") == torch.bfloat16
    assert precision.resolve_precision("fp32", "cpu") == torch.float32


def test_unknown_precision_names_the_choices():
    with pytest.raises(ValueError, match="auto"):
        precision.resolve_precision("fp16", "cpu")
