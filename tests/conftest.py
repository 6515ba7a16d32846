"""Shared fixtures: tiny frozen encoders built by the tests themselves and small policy configs."""

import os

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402

from lerobot_arvrm import ARVRMConfig, ARVRMPolicy  # noqa: E402

IMAGE_SIZE = 32


@pytest.fixture(scope="session")
def tiny_vit_dir(tmp_path_factory) -> str:
    """A randomly initialised ViT-MAE saved with save_pretrained: exercises the real loading path."""
    from transformers import ViTMAEConfig, ViTMAEModel

    torch.manual_seed(0)
    config = ViTMAEConfig(
        image_size=IMAGE_SIZE,
        patch_size=8,
        hidden_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=64,
        mask_ratio=0.0,
    )
    path = tmp_path_factory.mktemp("tiny_vit_mae")
    ViTMAEModel(config).save_pretrained(path)
    return str(path)


def small_config(image_encoder: str, cameras=("observation.images.front",), **overrides) -> ARVRMConfig:
    """A 2-layer, 32-wide ARVRM over 4-d state/action and 32x32 cameras."""
    fields = dict(
        text_encoder="offline:minilm",
        image_encoder=image_encoder,
        image_encoder_size=IMAGE_SIZE,
        dim_model=32,
        n_layers=2,
        n_heads=2,
        history_length=4,
        resampler_depth=1,
        resampler_heads=2,
        resampler_dim_head=8,
        resampler_num_latents=3,
        dropout=0.0,
        random_shift_ratio=0.0,
        device="cpu",
        push_to_hub=False,
    )
    fields.update(overrides)
    config = ARVRMConfig(**fields)
    config.input_features = {"observation.state": PolicyFeature(FeatureType.STATE, (4,))}
    for key in cameras:
        config.input_features[key] = PolicyFeature(FeatureType.VISUAL, (3, IMAGE_SIZE, IMAGE_SIZE))
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    return config


@pytest.fixture
def make_policy(tiny_vit_dir):
    def build(**kwargs) -> ARVRMPolicy:
        torch.manual_seed(0)
        return ARVRMPolicy(small_config(tiny_vit_dir, **kwargs))

    return build


def random_batch(config: ARVRMConfig, batch_size: int = 2, time: int | None = None, seed: int = 0) -> dict:
    """A training-style batch with a time axis (or a single step when ``time`` is 0)."""
    g = torch.Generator().manual_seed(seed)
    t = config.history_length if time is None else time
    lead = (batch_size, t) if t else (batch_size,)
    batch = {
        "observation.state": torch.randn(*lead, 4, generator=g),
        "action": torch.randn(*lead, 4, generator=g),
        "task": ["pick up the red block", "open the drawer"][:batch_size] * (batch_size // 2 or 1),
    }
    batch["task"] = (batch["task"] * batch_size)[:batch_size]
    for key in config.image_features:
        batch[key] = torch.rand(*lead, 3, IMAGE_SIZE, IMAGE_SIZE, generator=g)
    if t:
        batch["observation.state_is_pad"] = torch.zeros(batch_size, t, dtype=torch.bool)
        batch["action_is_pad"] = torch.zeros(batch_size, t, dtype=torch.bool)
    return batch
