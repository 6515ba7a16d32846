"""Stage 1 -> stage 2: initialise a robot policy from a keypoint-pretrained checkpoint (docs/design.md, "Module groups").

Loaded: the shared modules (language projection, patch projection and resampler, the camera-0
projections, which the egocentric camera trained, timestep embedding, transformer) and, when
stage 2 uses human clips, the keypoint modules (HandFormer encoder, keypoint query, keypoint
head). The action query starts as a copy of the keypoint query (of the frame query, for a
GR-1-style checkpoint pretrained on frames, whose frame head is left behind). New: the state encoder, the
projections of further cameras, the state head and the analogical map.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from .checkpoint import check_checkpoint_files, load_safetensors, refuse_non_finite
from .configuration_arvrm import ARVRMConfig
from .model.arvrm import ARVRM

# Fields that must agree between the two stages for the weights (or the frozen features they
# were trained on) to mean the same thing.
MATCHING_FIELDS = (
    "text_encoder",
    "image_encoder",
    "image_encoder_size",
    "history_length",
    "dim_model",
    "n_layers",
    "n_heads",
    "feedforward_mult",
    "resampler_width",
    "resampler_depth",
    "resampler_heads",
    "resampler_dim_head",
    "resampler_num_latents",
    "resampler_ff_mult",
    "keypoint_window",
    "keypoint_encoder_channels",
    "keypoint_encoder_blocks",
    "num_keypoint_nodes",
)


def _checkpoint_files(path: str) -> tuple[Path, Path]:
    """config.json and model.safetensors of a local `pretrained_model` directory or a hub repo."""
    local = Path(path)
    if local.is_dir():
        files = (local / "config.json", local / "model.safetensors")
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            raise FileNotFoundError(
                f"--policy.stage1_checkpoint={path}: missing {missing}; point it at the `pretrained_model` "
                "directory of a stage-1 run (outputs/<run>/checkpoints/<step>/pretrained_model)."
            )
        return files
    from huggingface_hub import hf_hub_download

    try:
        return Path(hf_hub_download(path, "config.json")), Path(hf_hub_download(path, "model.safetensors"))
    except Exception as err:  # noqa: BLE001 - any hub failure means the same thing to the user
        raise FileNotFoundError(
            f"--policy.stage1_checkpoint={path!r} is neither a local directory nor a reachable hub repo "
            f"({type(err).__name__}). Pass the local `pretrained_model` directory of a stage-1 run."
        ) from None


def _comparable(value):
    # JSON gives lists where the dataclass default is a tuple.
    return tuple(value) if isinstance(value, list) else value


def load_stage1_weights(model: ARVRM, config: ARVRMConfig) -> dict[str, list[str]]:
    """Copy the stage-1 weights named above into ``model``; returns the loaded/new parameter names."""
    config_file, weights_file = _checkpoint_files(config.stage1_checkpoint)
    check_checkpoint_files(config_file.parent)
    stage1 = ARVRMConfig.from_pretrained(config_file.parent)
    if stage1.stage != "pretrain":
        raise ValueError(
            f"{config_file}: stage={stage1.stage!r}; --policy.stage1_checkpoint needs a pretraining "
            "(stage 'pretrain') checkpoint. To continue a fine-tuned policy use --policy.path instead."
        )
    mismatched = [
        f"{name}: {getattr(stage1, name)!r} in the checkpoint, {getattr(config, name)!r} here"
        for name in MATCHING_FIELDS
        if _comparable(getattr(stage1, name)) != _comparable(getattr(config, name))
    ]
    if mismatched:
        raise ValueError(
            f"{config_file} does not fit this policy: " + "; ".join(mismatched)
            + ". Pass the checkpoint's values (e.g. --policy.<field>=<value>) so the weights can be reused."
        )
    if stage1.pretrain_target == "frames" and config.has_keypoint_modules:
        raise ValueError(
            f"{config_file}: pretrained on frames (GR-1-style), so it has no keypoint modules for "
            f"human_branch={config.human_branch!r} to read the human windows with: use --policy.human_branch=none "
            "with it, or a keypoint-pretrained (pretrain_target 'keypoints') checkpoint."
        )
    # The policy saves its core under `model.`; the frozen encoders are not in the file.
    state = {k.removeprefix("model."): v for k, v in load_safetensors(weights_file).items()}
    refuse_non_finite(state, f"--policy.stage1_checkpoint={config.stage1_checkpoint} ({weights_file})")
    wanted_groups = {"shared", "keypoint"} if config.has_keypoint_modules else {"shared"}
    own = dict(model.named_parameters())
    loaded = []
    with torch.no_grad():
        for name, param in own.items():
            if model.parameter_group(name) not in wanted_groups:
                continue
            if name not in state:
                raise ValueError(f"{weights_file}: has no `{name}`; was it saved by a different lerobot-arvrm version?")
            if state[name].shape != param.shape:
                raise ValueError(f"{weights_file}: `{name}` is {tuple(state[name].shape)}, expected {tuple(param.shape)}")
            param.copy_(state[name])
            loaded.append(name)
        for name, buffer in model.named_buffers():
            if model.parameter_group(name) in wanted_groups and name in state:
                buffer.copy_(state[name])  # HandFormer's BatchNorm statistics
        # The action query starts as stage 1's query (the keypoint query, or the frame query).
        model.action_query.copy_(state["frame_query" if stage1.pretrain_target == "frames" else "keypoint_query"])
    new = [n for n in own if n not in loaded]
    logging.info(
        "Stage-1 weights from %s: loaded %d tensors (%s); new: %s",
        weights_file, len(loaded), ", ".join(sorted(wanted_groups)), ", ".join(sorted({n.split(".")[0] for n in new})),
    )
    return {"loaded": loaded, "new": new}
