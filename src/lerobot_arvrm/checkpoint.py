"""Checks of a checkpoint's files before they are used: named errors instead of NaN weights,
raw JSON or safetensors errors, or a policy that silently skips its normalisation."""

from __future__ import annotations

import json
from pathlib import Path

import safetensors
import safetensors.torch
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


class DamagedCheckpointError(ValueError):
    """A checkpoint file (``path``) that is truncated or otherwise not a readable safetensors file."""

    def __init__(self, message: str, path: Path | str):
        super().__init__(message)
        self.path = Path(path)


def _damaged(path: Path | str, err: Exception) -> DamagedCheckpointError:
    return DamagedCheckpointError(
        f"{path} cannot be read ({type(err).__name__}: {err}): the file is truncated or damaged, so this "
        "checkpoint is damaged. Copy the file again from the training run that saved it "
        "(outputs/<run>/checkpoints/<step>/pretrained_model), or use another checkpoint of that run.",
        path,
    )


def safetensors_keys(path: Path | str) -> list[str]:
    """The tensor names of a safetensors file, after checking that its header covers the whole
    file (a truncated file is a :class:`DamagedCheckpointError` naming it). Reads no tensor."""
    try:
        with safetensors.safe_open(str(path), "pt") as f:
            return list(f.keys())
    except (safetensors.SafetensorError, OSError) as err:
        raise _damaged(path, err) from None


def load_safetensors(path: Path | str) -> dict[str, Tensor]:
    """``safetensors.torch.load_file``, with a truncated or damaged file named (:class:`DamagedCheckpointError`)."""
    try:
        return safetensors.torch.load_file(str(path))
    except (safetensors.SafetensorError, OSError) as err:
        raise _damaged(path, err) from None


def check_state_files(directory: Path) -> None:
    """Every ``*.safetensors`` of a checkpoint directory (the weights and the processors' statistics)
    has a header covering its whole file; else :class:`DamagedCheckpointError` naming the first that does not."""
    for state_file in sorted(Path(directory).glob("*.safetensors")):
        safetensors_keys(state_file)


def check_checkpoint_files(directory: Path) -> None:
    """Named errors for a local checkpoint whose config.json, weights or normaliser statistics are
    unusable, before anything is built from it."""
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
    check_state_files(directory)
    stats_files = sorted(directory.glob("policy_preprocessor_step_*_normalizer_processor.safetensors"))
    if stats_files:
        config = ARVRMConfig.from_pretrained(directory)
        for stats_file in stats_files:
            check_stats(config, safetensors_keys(stats_file), str(stats_file))
