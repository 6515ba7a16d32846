"""Checks of a checkpoint's files before they are used: named errors instead of NaN weights,
raw JSON errors or a policy that silently skips its normalisation."""

from __future__ import annotations

import json
from pathlib import Path

import safetensors
from torch import Tensor

from .configuration_arvrm import ARVRMConfig
from .processor_arvrm import check_stats


def refuse_non_finite(state: dict[str, Tensor], source: str) -> None:
    """A named error for weights with NaN or inf (a diverged run's checkpoint)."""
    bad = [name for name, tensor in state.items() if tensor.is_floating_point() and not tensor.isfinite().all()]
    if bad:
        raise ValueError(
            f"{source}: {len(bad)} of {len(state)} weight tensors hold NaN or inf ({bad[:4]}{'...' if len(bad) > 4 else ''}); "
            "the run that saved it diverged. Use an earlier checkpoint of that run, or train again."
        )


def check_checkpoint_files(directory: Path) -> None:
    """Named errors for a local checkpoint whose config.json or normaliser statistics are unusable."""
    config_file = directory / "config.json"
    if not config_file.is_file():
        return  # a hub id, or no checkpoint: LeRobot's loading says what is missing
    try:
        json.loads(config_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(
            f"{config_file} is not valid JSON ({err}); the file is truncated or was edited. Copy it again from "
            "the training run's checkpoint (checkpoints/<step>/pretrained_model/config.json)."
        ) from None
    stats_files = sorted(directory.glob("policy_preprocessor_step_*_normalizer_processor.safetensors"))
    if stats_files:
        config = ARVRMConfig.from_pretrained(directory)
        for stats_file in stats_files:
            with safetensors.safe_open(str(stats_file), "pt") as stats:
                check_stats(config, stats.keys(), str(stats_file))
